//! `liploc-import`: published weights (the authors' release `best.pth` of their ViT or
//! ResNet model classes, or any `.pth` / `.safetensors` under the release's keys) as a
//! run directory that `liploc-embed`, `liploc-embed map` and `liploc-localize` use as
//! they use a trained one, no training needed.
//!
//! The run records what the weights expect of their input: the release's model (soft
//! CLIP targets, temperature 1, unnormalised embeddings) at the given input sizes, its
//! input transforms (ImageNet normalisation, the release's range rendering), and the
//! preprocessing of the frames (camera size and resize rule, the HDL-64E projection and
//! crop), so that frames made another way are refused by name of the differing setting.

use anyhow::Context;
use clap::Parser;
use liploc_checkpoint::{
    model_bytes, CheckpointConfig, TrainConfig, BEST_WEIGHTS, CHECKPOINT_FORMAT, LAST_WEIGHTS,
};
use liploc_cli::{one_of, usage, ImageSize};
use liploc_core::names::Named;
use liploc_core::provenance::{hash_bytes, InputHash};
use liploc_core::Error;
use liploc_datasets::preprocessing::PreprocessParams;
use liploc_datasets::CameraInput;
use liploc_lidar::ProjectionParams;
use liploc_model::transforms::InputConfig;
use liploc_model::weights::{load_from, TensorSource};
use liploc_model::{CpuBackend, LipLoc, ModelConfig};
use liploc_resize::CameraResize;
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "liploc-import",
    version,
    about = "Make a run directory from published weights (the release's best.pth), for liploc-embed and liploc-localize",
    after_help = "Examples:\n  \
liploc-import best.pth --arch vit_small_patch16_224 --out runs/release-vit\n  \
liploc-import resnet_best.pth --arch resnet50 --out runs/release-resnet\n\n\
The frames to embed with the run must be made as the weights expect: by default \
liploc-preprocess's defaults (224x224 camera images by the release's resize, KITTI's \
HDL-64E range image, perspective camera). liploc-embed refuses other frames, naming the \
setting that differs."
)]
struct Args {
    /// The weights: a .pth (torch.save of the release model's state_dict) or .safetensors
    /// under the release's keys.
    #[arg(value_name = "WEIGHTS")]
    weights: PathBuf,
    /// The release model class's backbone (timm name): vit_small_patch16_224, resnet50, ...
    #[arg(long)]
    arch: String,
    /// Output run directory (must not exist).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// The camera encoder's input size the weights were trained at, WxH.
    #[arg(long, value_name = "WxH", default_value = "224x224")]
    camera_input_size: ImageSize,
    /// The LiDAR encoder's input size the weights were trained at, WxH.
    #[arg(long, value_name = "WxH", default_value = "224x224")]
    lidar_input_size: ImageSize,
    /// The frames' camera image size the weights expect (liploc-preprocess --camera-size).
    #[arg(long, value_name = "WxH", default_value = "224x224")]
    camera_size: ImageSize,
    /// The frames' camera resize rule (liploc-preprocess --camera-resize).
    #[arg(long, default_value = "release", value_parser = one_of::<CameraResize>())]
    camera_resize: CameraResize,
    /// The frames' camera (liploc-preprocess --camera): the release trains on KITTI's
    /// perspective camera, or on KITTI-360's fisheye pair as fisheye-release.
    #[arg(long, default_value = "perspective", value_parser = one_of::<CameraInput>())]
    camera: CameraInput,
}

fn run(a: Args) -> anyhow::Result<()> {
    if a.out.exists() {
        return Err(usage(format!(
            "{} exists: liploc-import writes a new run directory",
            a.out.display()
        )));
    }
    let mut model = ModelConfig::release(&a.arch).ok_or_else(|| {
        usage(format!(
            "unknown --arch {}: a timm backbone name such as vit_small_patch16_224 or resnet50",
            a.arch
        ))
    })?;
    let hw = |s: ImageSize| [s.height, s.width];
    model.camera_input = hw(a.camera_input_size);
    model.lidar_input = hw(a.lidar_input_size);
    model.validate().map_err(usage)?;
    let bytes = liploc_io::error::read_file(&a.weights)?;
    let source = TensorSource::from_bytes(&bytes).map_err(|e| Error::invalid(&a.weights, e))?;
    let device = Default::default();
    let (loaded, report) = load_from(LipLoc::<CpuBackend>::new(&model, &device), &source, "", "");
    // The release has no logit_scale (its temperature is fixed): nothing else may lack.
    if !report.fits_release() {
        return Err(Error::invalid(
            &a.weights,
            format!(
                "does not fit the release's {} model at camera input {} and LiDAR input {}: {}",
                a.arch,
                a.camera_input_size,
                a.lidar_input_size,
                report.problems()
            ),
        )
        .into());
    }
    let preprocessing = PreprocessParams {
        projection: ProjectionParams::default(),
        camera_width: a.camera_size.width as u32,
        camera_height: a.camera_size.height as u32,
        camera_resize: a.camera_resize,
        camera: a.camera,
    }
    .to_json();
    let weights = model_bytes(&loaded, &model);
    let mut train = TrainConfig::new(model, InputConfig::release());
    train.epochs = 0;
    let config = CheckpointConfig {
        format: CHECKPOINT_FORMAT.to_string(),
        tool_version: format!("liploc-import {}", env!("CARGO_PKG_VERSION")),
        train,
        preprocessing,
        // KITTI's camera frame, as the release's poses are; the frames' own axes are
        // what evaluation and maps use.
        ground_axes: [0, 2],
        inputs: vec![InputHash {
            path: a.weights.display().to_string(),
            blake3: hash_bytes(&bytes),
        }],
        train_files: vec![],
        val_files: vec![],
        epoch: 0,
        best_metric: 0.0,
        best_metric_name: "imported: not trained by liploc".into(),
        best_epoch: 0,
        model_blake3: hash_bytes(&weights),
        data_parallel: None,
        base_run: None,
    };
    liploc_io::atomic::write_dir(&a.out, |dir| -> liploc_core::Result<()> {
        liploc_io::atomic::write_atomic(&dir.join(BEST_WEIGHTS), &weights)?;
        liploc_io::atomic::write_atomic(&dir.join(LAST_WEIGHTS), &weights)?;
        config.write(dir)
    })
    .with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!(
        "liploc-import: {} ({}: {} tensors loaded{}; frames expected: {}x{} camera by the {} resize, {} camera, the HDL-64E range image)",
        a.out.display(),
        a.arch,
        report.loaded,
        if report.unused.is_empty() {
            String::new()
        } else {
            format!(", {} keys of the file unused", report.unused.len())
        },
        a.camera_size.width,
        a.camera_size.height,
        a.camera_resize.name(),
        a.camera.name()
    );
    Ok(())
}

liploc_cli::stage_main!("liploc-import", Args, run);
