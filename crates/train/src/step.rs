//! One training step: both encoders, the configured loss, backward, and an AdamW update
//! per parameter group.

use burn::optim::{GradientsParams, Optimizer};
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{Tensor, TensorData};
use liploc_model::{loss, range_prediction, LipLoc, LossKind, ModelConfig};

use crate::data::Batch;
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

/// Loss of one batch under the configured loss (plus the range prediction objective when
/// configured), with the camera and LiDAR embeddings.
pub fn batch_loss<B: Backend>(
    model: &LipLoc<B>,
    cfg: &ModelConfig,
    b: &Batch,
    device: &B::Device,
) -> (Tensor<B, 1>, Tensor<B, 2>, Tensor<B, 2>) {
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
    let l = match cfg.loss {
        LossKind::Infonce => match &b.positives {
            Some(mask) => {
                let data = TensorData::new(mask.clone(), [b.n, b.n]);
                let mask = Tensor::from_data(data, device);
                loss::infonce_multi_positive(lid.clone(), cam.clone(), scale, mask)
            }
            None => loss::infonce(lid.clone(), cam.clone(), scale),
        },
        LossKind::SoftClip => loss::soft_clip(lid.clone(), cam.clone(), scale),
        LossKind::Triplet => {
            // The batch builder adds negatives whenever the loss is triplet.
            let nc = camera(b.negative_camera.as_deref().expect("negatives"));
            let nl = lidar(b.negative_lidar.as_deref().expect("negatives"));
            loss::triplet(lid.clone(), cam.clone(), nl, nc, cfg.triplet_margin)
        }
    };
    let l = match (predicted_range, cfg.range_prediction) {
        (Some(predicted), Some(r)) => {
            let target = range_prediction::target(lidar_x, r.cell);
            l + range_prediction::loss(predicted, target) * r.weight
        }
        _ => l,
    };
    (l, cam, lid)
}

/// One optimisation step: forward both encoders, loss, backward, AdamW per group
/// (camera encoder, LiDAR encoder, heads). Returns the updated model and the loss.
pub fn step<B: AutodiffBackend>(
    model: LipLoc<B>,
    opt: &mut Optimizers<B>,
    cfg: &ModelConfig,
    batch: &Batch,
    lrs: [f64; 3],
    device: &B::Device,
) -> (LipLoc<B>, f64) {
    let (l, _, _) = batch_loss(&model, cfg, batch, device);
    let value = to_vec(l.clone())[0] as f64;
    let mut grads = l.backward();
    let g_camera = GradientsParams::from_module(&mut grads, &model.encoder_camera);
    let g_lidar = GradientsParams::from_module(&mut grads, &model.encoder_lidar);
    let g_heads = GradientsParams::from_grads(grads, &model);
    let model = opt.camera.step(lrs[0], model, g_camera);
    let model = opt.lidar.step(lrs[1], model, g_lidar);
    let model = opt.heads.step(lrs[2], model, g_heads);
    (model, value)
}
