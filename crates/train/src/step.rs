//! One training step: both encoders, the configured loss, backward, and an AdamW update
//! per parameter group.

use burn::optim::{GradientsParams, Optimizer};
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData};
use liploc_model::{loss, range_prediction, LipLoc, LossKind, ModelConfig};

use crate::data::Batch;
use crate::parallel::Peer;
use crate::schedule::Optimizers;

pub(crate) fn to_tensor<B: Backend>(
    data: Vec<f32>,
    n: usize,
    size: [usize; 2],
    device: &B::Device,
) -> Tensor<B, 4> {
    Tensor::from_data(TensorData::new(data, [n, 3, size[0], size[1]]), device)
}

pub(crate) fn to_vec<B: Backend, const D: usize>(t: Tensor<B, D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .to_vec::<f32>()
        .expect("float data")
}

/// A batch's loss in its two kinds of terms: those over the whole batch's pairs (the
/// contrastive losses) and the means over samples (triplet, range prediction).
pub struct LossParts<B: Backend> {
    pub pairs: Option<Tensor<B, 1>>,
    pub samples: Option<Tensor<B, 1>>,
    pub camera: Tensor<B, 2>,
    pub lidar: Tensor<B, 2>,
}

impl<B: Backend> LossParts<B> {
    pub fn total(&self) -> Tensor<B, 1> {
        match (&self.pairs, &self.samples) {
            (Some(p), Some(s)) => p.clone() + s.clone(),
            (Some(t), None) | (None, Some(t)) => t.clone(),
            (None, None) => unreachable!("every loss has a term"),
        }
    }
}

/// Loss of one batch under the configured loss (plus the range prediction objective when
/// configured), with the camera and LiDAR embeddings.
pub fn batch_loss<B: Backend>(
    model: &LipLoc<B>,
    cfg: &ModelConfig,
    b: &Batch,
    device: &B::Device,
) -> (Tensor<B, 1>, Tensor<B, 2>, Tensor<B, 2>) {
    let parts = loss_parts(model, cfg, b, device, &|t| Ok(t)).expect("no collective");
    (parts.total(), parts.camera, parts.lidar)
}

/// [`LossParts`] of a batch, the pair terms over `gather`'s rows: this replica's
/// embeddings as they are on one device, every replica's in data-parallel training (see
/// [`crate::parallel`]). The positives' mask, when there is one, is the gathered batch's.
pub fn loss_parts<B: Backend>(
    model: &LipLoc<B>,
    cfg: &ModelConfig,
    b: &Batch,
    device: &B::Device,
    gather: &dyn Fn(Tensor<B, 2>) -> liploc_core::Result<Tensor<B, 2>>,
) -> liploc_core::Result<LossParts<B>> {
    let camera = |data: &[f32]| {
        model.embed_camera(
            to_tensor(data.to_vec(), b.n, cfg.camera_input, device),
            cfg.normalize,
        )
    };
    let lidar = |data: &[f32]| {
        model.embed_lidar(
            to_tensor(data.to_vec(), b.n, cfg.lidar_input, device),
            cfg.normalize,
        )
    };
    let lidar_x = to_tensor(b.lidar.clone(), b.n, cfg.lidar_input, device);
    let (cam, predicted_range) = model.embed_camera_predicting_range(
        to_tensor(b.camera.clone(), b.n, cfg.camera_input, device),
        cfg.normalize,
    );
    let lid = model.embed_lidar(lidar_x.clone(), cfg.normalize);
    let scale = model.logit_multiplier(&cfg.temperature);
    let (pairs, samples) = match cfg.loss {
        LossKind::Infonce | LossKind::SoftClip => {
            let (all_lid, all_cam) = (gather(lid.clone())?, gather(cam.clone())?);
            let l = match (cfg.loss, &b.positives) {
                (LossKind::Infonce, Some(mask)) => {
                    let n = all_lid.dims()[0];
                    let mask = Tensor::from_data(TensorData::new(mask.clone(), [n, n]), device);
                    loss::infonce_multi_positive(all_lid, all_cam, scale, mask)
                }
                (LossKind::Infonce, None) => loss::infonce(all_lid, all_cam, scale),
                _ => loss::soft_clip(all_lid, all_cam, scale),
            };
            (Some(l), None)
        }
        LossKind::Triplet => {
            // The batch builder adds negatives whenever the loss is triplet.
            let nc = camera(b.negative_camera.as_deref().expect("negatives"));
            let nl = lidar(b.negative_lidar.as_deref().expect("negatives"));
            let l = loss::triplet(lid.clone(), cam.clone(), nl, nc, cfg.triplet_margin);
            (None, Some(l))
        }
    };
    let samples = match (predicted_range, cfg.range_prediction) {
        (Some(predicted), Some(r)) => {
            let target = range_prediction::target(lidar_x, r.cell);
            let term = range_prediction::loss(predicted, target) * r.weight;
            Some(match samples {
                Some(s) => s + term,
                None => term,
            })
        }
        _ => samples,
    };
    Ok(LossParts {
        pairs,
        samples,
        camera: cam,
        lidar: lid,
    })
}

/// Backward of `loss`, its gradients parted into the three AdamW groups: camera encoder,
/// LiDAR encoder, heads.
fn gradient_groups<B: AutodiffBackend>(
    loss: Tensor<B, 1>,
    model: &LipLoc<B>,
) -> [GradientsParams; 3] {
    let mut grads = loss.backward();
    let camera = GradientsParams::from_module(&mut grads, &model.encoder_camera);
    let lidar = GradientsParams::from_module(&mut grads, &model.encoder_lidar);
    [camera, lidar, GradientsParams::from_grads(grads, model)]
}

/// Each group's AdamW step at its learning rate.
fn update<B: AutodiffBackend>(
    model: LipLoc<B>,
    opt: &mut Optimizers<B>,
    lrs: [f64; 3],
    [camera, lidar, heads]: [GradientsParams; 3],
) -> LipLoc<B> {
    let model = opt.camera.step(lrs[0], model, camera);
    let model = opt.lidar.step(lrs[1], model, lidar);
    opt.heads.step(lrs[2], model, heads)
}

/// One optimisation step of one replica on its shard of the batch (the whole batch in a
/// world of one): forward both encoders; the pair terms of the loss over every replica's
/// embeddings, the sample terms over its own weighted by its share; backward; the
/// gradients summed over the replicas (the temperature's excepted: the pair terms give it
/// the whole batch's on every replica); AdamW per group (camera encoder, LiDAR encoder,
/// heads). Returns the updated model and the whole batch's loss.
pub fn step<B: AutodiffBackend>(
    model: LipLoc<B>,
    opt: &mut Optimizers<B>,
    cfg: &ModelConfig,
    batch: &Batch,
    lrs: [f64; 3],
    device: &B::Device,
    peer: &Peer,
) -> liploc_core::Result<(LipLoc<B>, f64)> {
    let parts = loss_parts(&model, cfg, batch, device, &|t| peer.gather(t))?;
    let samples = parts.samples.map(|s| s.div_scalar(peer.world as f32));
    let value = |t: &Option<Tensor<B, 1>>| t.clone().map_or(0.0, |t| to_vec(t)[0]);
    let (pairs_value, share) = (value(&parts.pairs), value(&samples));
    let l = LossParts {
        pairs: parts.pairs,
        samples,
        ..parts
    }
    .total();
    let [g_camera, g_lidar, mut g_heads] = gradient_groups(l, &model);
    let scale_id = model.logit_scale.id;
    let g_scale = g_heads.remove::<B::InnerBackend, 1>(scale_id);
    let g_camera = peer.sum_gradients(&model.encoder_camera, g_camera)?;
    let g_lidar = peer.sum_gradients(&model.encoder_lidar, g_lidar)?;
    let mut g_heads = peer.sum_gradients(&model, g_heads)?;
    if let Some(g) = g_scale {
        g_heads.register::<B::InnerBackend, 1>(scale_id, g);
    }
    let model = update(model, opt, lrs, [g_camera, g_lidar, g_heads]);
    let shares = peer.agree::<B>(&[share], device)?;
    Ok((model, (pairs_value + shares[0]) as f64))
}
