//! `liploc-train`'s flags. What they mean for a run is in [`request`] (flags over the
//! defaults of a [`recipe`]); the data-parallel ones are in [`replicas`].

use clap::builder::PossibleValuesParser;
use clap::Parser;

use liploc_checkpoint::LrSchedule;
use liploc_cli::{one_of, Device, ImageSize, QuietArg};
use liploc_model::transforms::{CameraAugment, CameraNormalise, LidarAugment};
use liploc_model::{Backbone, LossKind};
use recipe::Recipe;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-train",
    version,
    about = "Train the camera and LiDAR encoders of LIP-Loc on frames MCAP files",
    after_help = "Examples:\n  \
liploc-train --frames frames/kitti-03.mcap frames/kitti-04.mcap --out runs/exp_large\n  \
liploc-train --frames f.mcap --out runs/demo --model resnet_micro --camera-input-size 160x64 --lidar-input-size 160x32 --epochs 8\n  \
liploc-train --resume runs/exp_large           # continue after the last completed epoch\n  \
liploc-train --from runs/exp_large --frames frames/map-drive.mcap --out runs/exp_large-here   # adapt to the mapped area\n\n\
--recipe liploc (default): InfoNCE, L2-normalised, learnable temperature, strong camera augmentation.\n\
--recipe release: the authors' soft targets, temperature 1, unnormalised, coarse dropout only.\n\
--recipe unseen: liploc's loss and model for places never trained on: no camera augmentation, weights\n  \
averaged from epoch E - E/4 on, and with --shared-world a quarter of the pairs across drives of one place.\n\
Image sizes are WxH on every flag of every liploc stage."
)]
pub struct Args {
    /// Training frames files (liploc.frames MCAP).
    #[arg(long, num_args = 1.., value_name = "FILE")]
    frames: Vec<PathBuf>,
    /// A JSON list of frames files (e.g. written from a data manifest), added to --frames.
    #[arg(long, value_name = "FILE")]
    frames_list: Option<PathBuf>,
    /// Held-out validation frames (default: a random 20 % of the training frames, seed 42).
    #[arg(long, num_args = 1.., value_name = "FILE")]
    val_frames: Vec<PathBuf>,
    /// Run directory to write (liploc.checkpoint/1).
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Continue the run in this directory (its config.json gives every setting; only
    /// --epochs may differ, and its frames files must be unchanged).
    #[arg(long, value_name = "DIR")]
    resume: Option<PathBuf>,
    /// Adapt this trained run to the place of --frames (the drive that made the map, its
    /// camera and LiDAR pairs; poses are not needed): the run's model, input sizes, loss,
    /// temperature and transforms, its best weights as the start, and a short schedule
    /// unless flags say otherwise: 30 epochs averaged over the last third, its learning
    /// rates but the camera encoder's at a hundredth (docs/results/adaptation.md).
    #[arg(long, value_name = "RUN", conflicts_with_all = ["resume", "config", "recipe", "model"])]
    from: Option<PathBuf>,
    /// Start over in --out even if it holds an earlier run (its files are removed).
    #[arg(long, conflicts_with = "resume")]
    force: bool,
    /// A training config JSON (as in a run's config.json "train"); flags override it.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Encoder architecture of both modalities [default: vit_small_patch16_224].
    #[arg(long, value_parser = PossibleValuesParser::new(Backbone::NAMES))]
    model: Option<String>,
    /// Loss, normalisation, temperature and augmentation defaults [default: liploc].
    #[arg(long, value_parser = one_of::<Recipe>())]
    recipe: Option<Recipe>,
    /// Loss (overrides the recipe's).
    #[arg(long, value_parser = one_of::<LossKind>())]
    loss: Option<LossKind>,
    /// Epochs to train (with --resume: the new total).
    #[arg(long)]
    epochs: Option<usize>,
    /// Pairs per batch (the contrastive loss compares all N x N pairs).
    #[arg(long)]
    batch: Option<usize>,
    /// Model input of the camera encoder, WxH.
    #[arg(long, value_name = "WxH")]
    camera_input_size: Option<ImageSize>,
    /// Model input of the LiDAR encoder, WxH.
    #[arg(long, value_name = "WxH")]
    lidar_input_size: Option<ImageSize>,
    /// Deprecated: --camera-input-size WxH (this old flag reads HxW).
    #[arg(long, hide = true, value_parser = ImageSize::parse_height_first, conflicts_with = "camera_input_size")]
    camera_input: Option<ImageSize>,
    /// Deprecated: --lidar-input-size WxH (this old flag reads HxW).
    #[arg(long, hide = true, value_parser = ImageSize::parse_height_first, conflicts_with = "lidar_input_size")]
    lidar_input: Option<ImageSize>,
    /// Learning rate of the camera encoder (release: 1e-5).
    #[arg(long)]
    lr_camera: Option<f64>,
    /// Learning rate of the LiDAR encoder (release: 1e-4).
    #[arg(long)]
    lr_lidar: Option<f64>,
    /// Learning rate of the projection heads (release: 1e-3).
    #[arg(long)]
    lr_head: Option<f64>,
    /// Learning-rate schedule: plateau (the release's ReduceLROnPlateau on the validation
    /// loss) or cosine (half a cosine from the rates given to 0 over --epochs, per epoch).
    #[arg(long, value_parser = one_of::<LrSchedule>())]
    lr_schedule: Option<LrSchedule>,
    /// AdamW weight decay of the two encoders, e.g. 0.05 (release: none; the heads keep
    /// the release's 1e-3).
    #[arg(long, value_name = "W")]
    weight_decay: Option<f64>,
    /// Dropout in the projection heads' second layer (the release: 0.1).
    #[arg(long, value_name = "P", value_parser = probability)]
    head_dropout: Option<f32>,
    /// Fixed temperature (> 0) instead of a learnable one.
    #[arg(long, value_parser = positive)]
    temperature: Option<f32>,
    /// Augmentation set (overrides the recipe's).
    #[arg(long, value_parser = one_of::<Augment>())]
    augment: Option<Augment>,
    /// Camera augmentation: brightness/contrast/saturation jitter, hue shift (turns, up to
    /// 0.5), gamma (>= 1), greyscale probability, affine scale and shift; replaces the
    /// --augment set's camera part [strong: 0.5,0.05,1.5,0.2,0.08,0.06].
    #[arg(long, value_name = "JITTER,HUE,GAMMA,GREY,SCALE,SHIFT")]
    camera_augment: Option<String>,
    /// LiDAR augmentation: azimuth roll (px), range jitter, point dropout, e.g. 8,0.01,0.05
    #[arg(long, value_name = "ROLL,JITTER,DROPOUT")]
    lidar_augment: Option<String>,
    /// Mirror this fraction of training pairs left to right, camera and range image
    /// together (a mirrored place; the range crop is centred on the camera's axis).
    #[arg(long, value_name = "P", value_parser = probability)]
    mirror: Option<f32>,
    /// Give this fraction of training camera images a cast shadow: a band of the image
    /// below a slanted edge darkened to 35-75 % (low sun, buildings, trees).
    #[arg(long, value_name = "P", value_parser = probability)]
    camera_shadows: Option<f32>,
    /// Normalisation of camera values for the encoder: imagenet (ImageNet's mean and
    /// std, the release's) or per-image (each image's own per channel: the same input
    /// under a brighter or dimmer, warmer or colder light) [default: imagenet].
    #[arg(long, value_parser = one_of::<CameraNormalise>())]
    camera_normalise: Option<CameraNormalise>,
    /// Pooling of ResNet features: average (timm, the release), gem (generalised mean,
    /// exponent --gem-p) or netvlad (--vlad-clusters learned clusters; a head the
    /// release's class cannot load) [default: average].
    #[arg(long, value_parser = one_of::<PoolingArg>())]
    pooling: Option<PoolingArg>,
    /// Weight averaging: from the end of epoch N (1-based) on, model.safetensors is the
    /// mean of the weights after each epoch since, e.g. --epochs 20 --average-from 15.
    #[arg(long, value_name = "N")]
    average_from: Option<usize>,
    /// Weight of the range prediction objective: the camera encoder's feature also predicts
    /// the LiDAR input averaged over 8 x 8-pixel cells (mean squared error), e.g. 1.
    #[arg(long, value_name = "WEIGHT", value_parser = positive)]
    range_prediction: Option<f32>,
    /// GeM's exponent (>= 1) with --pooling gem.
    #[arg(long, default_value_t = 3.0, requires = "pooling")]
    gem_p: f32,
    /// NetVLAD's number of clusters with --pooling netvlad.
    #[arg(long, default_value_t = 8, requires = "pooling")]
    vlad_clusters: usize,
    /// Multi-positive InfoNCE: frames of one frames file within this many metres of each
    /// other in a batch are positives of each other rather than negatives (near duplicates
    /// of one place); needs poses and the infonce loss.
    #[arg(long, value_name = "METRES")]
    positive_radius: Option<f64>,
    /// Batch composition: each batch holds batch/K frames of each of K frames files (hard
    /// negatives from other places of one drive) [default: a random draw over all files].
    #[arg(long, value_name = "K")]
    batch_drives: Option<usize>,
    /// Cross-drive pairs: this share of training pairs takes its LiDAR scan from another
    /// drive of the same place (another lane, other parked cars: a map made on another
    /// day), a frame within 3 m heading the same way; needs --shared-world.
    #[arg(long, value_name = "P", value_parser = probability, requires = "shared_world")]
    cross_drive: Option<f32>,
    /// Sequences whose poses share one world frame, the drives of one town, named as
    /// liploc-preprocess --sequence takes them (10 or 2013_05_28_drive_0010_sync), e.g.
    /// --shared-world 10,20 --shared-world 11,21; repeat per town.
    /// Needs --cross-drive or --recipe unseen.
    #[arg(long, value_name = "SEQ,SEQ,...")]
    shared_world: Vec<String>,
    /// Initial weights of the camera encoder (timm checkpoint, .safetensors or .pth).
    #[arg(long, value_name = "FILE")]
    init_camera: Option<PathBuf>,
    /// Initial weights of the LiDAR encoder (timm checkpoint, .safetensors or .pth).
    #[arg(long, value_name = "FILE")]
    init_lidar: Option<PathBuf>,
    /// A full model checkpoint under release key names (the release's best.pth, or .safetensors).
    #[arg(long, value_name = "FILE")]
    init_release: Option<PathBuf>,
    /// Seed of initialisation, shuffling and augmentation.
    #[arg(long)]
    seed: Option<u64>,
    /// Fraction of the training frames held out for validation, in (0, 1) (release: 0.2).
    #[arg(long, value_parser = fraction)]
    val_fraction: Option<f64>,
    /// Stop each epoch after this many steps (smoke runs).
    #[arg(long)]
    max_steps: Option<usize>,
    /// Data loader threads.
    #[arg(long)]
    workers: Option<usize>,
    /// Decoded-frame cache in MiB.
    #[arg(long)]
    cache_mb: Option<usize>,
    /// Where the model runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu", value_name = "DEVICE")]
    pub device: Device,
    #[command(flatten)]
    pub replicas: ReplicaArgs,
    #[command(flatten)]
    pub quiet: QuietArg,
}

/// `--pooling`: the kinds of [`Pooling`], whose parameters come from their own flags.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PoolingArg {
    Average,
    Gem,
    Netvlad,
}

liploc_core::named!(
    PoolingArg,
    "pooling",
    Average => "average": "global average pool",
    Gem => "gem": "generalised mean (GeM) with exponent --gem-p",
    Netvlad => "netvlad": "NetVLAD with --vlad-clusters clusters",
);

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Augment {
    None,
    Dropout,
    Strong,
    Camera,
}

liploc_core::named!(
    Augment,
    "augmentation set",
    None => "none": "no augmentation",
    Dropout => "dropout": "the release's coarse dropout on both modalities",
    Strong => "strong": "coarse dropout and the strong camera set",
    Camera => "camera": "the strong camera set only",
);

pub(crate) fn parse_camera_augment(s: &str) -> Option<CameraAugment> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse().ok())
        .collect::<Option<_>>()?;
    let [jitter, hue, gamma, greyscale_p, scale, shift] = v[..] else {
        return None;
    };
    let a = CameraAugment {
        jitter,
        hue,
        gamma,
        greyscale_p,
        scale,
        shift,
    };
    let in_range = v.iter().all(|x| x.is_finite() && *x >= 0.0)
        && gamma >= 1.0
        && greyscale_p <= 1.0
        && hue <= 0.5;
    in_range.then_some(a)
}

pub(crate) fn parse_lidar_augment(s: &str) -> Option<LidarAugment> {
    let v: Vec<&str> = s.split(',').collect();
    let [roll, jitter, dropout] = v[..] else {
        return None;
    };
    Some(LidarAugment {
        roll_px: roll.trim().parse().ok()?,
        range_jitter: jitter.trim().parse().ok()?,
        point_dropout: dropout.trim().parse().ok()?,
    })
}

fn positive(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v > 0.0 && v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{v} must be positive"))
    }
}

fn probability(s: &str) -> Result<f32, String> {
    let v: f32 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if (0.0..=1.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v} is not a probability in [0, 1]"))
    }
}

fn fraction(s: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v > 0.0 && v < 1.0 {
        Ok(v)
    } else {
        Err(format!("{v} is not between 0 and 1 (exclusive)"))
    }
}

pub mod recipe;
mod replicas;
pub mod request;
pub use replicas::{coordinator_port, ReplicaArgs};
pub use request::{request, Request};

#[cfg(test)]
mod tests;
