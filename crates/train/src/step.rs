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
    /// The whole batch's (LiDAR, camera) embeddings the pair terms compared.
    pub paired: Option<(Tensor<B, 2>, Tensor<B, 2>)>,
}

/// Embeddings of the epoch's earlier batches, extra negatives of the InfoNCE loss (a
/// cross-batch memory, `negative_memory`): the newest `capacity` rows of each modality,
/// newest first, constants to the gradient, with their places on the ground. A remembered
/// row within [`NegativeMemory::SAME_PLACE_M`] of an anchor is no negative of it: it is
/// the same place, often the other drive of the same street. Each epoch starts with an
/// empty memory, so a run resumed after an epoch repeats an uninterrupted one.
pub struct NegativeMemory<B: AutodiffBackend> {
    capacity: usize,
    /// (LiDAR, camera).
    rows: Option<(Tensor<B::InnerBackend, 2>, Tensor<B::InnerBackend, 2>)>,
    ground: Vec<Option<[f64; 2]>>,
}

impl<B: AutodiffBackend> NegativeMemory<B> {
    /// A memory of `capacity` rows a modality (none: it holds nothing).
    pub fn new(capacity: Option<usize>) -> Self {
        NegativeMemory {
            capacity: capacity.unwrap_or(0),
            rows: None,
            ground: Vec::new(),
        }
    }

    /// A remembered place this close to an anchor (m, ground plane) is the anchor's place:
    /// the evaluation's radius of a correct match.
    pub const SAME_PLACE_M: f64 = 20.0;

    /// The additive mask of the remembered rows for anchors at `ground` ([anchors, rows]:
    /// 0, or -1e4 where a row is the anchor's place, which removes it from the softmax).
    pub fn same_place_mask(&self, ground: &[Option<[f64; 2]>], device: &B::Device) -> Tensor<B, 2> {
        let mut mask = vec![0f32; ground.len() * self.ground.len()];
        for (i, p) in ground.iter().enumerate() {
            for (j, q) in self.ground.iter().enumerate() {
                if let (Some(p), Some(q)) = (p, q) {
                    if (p[0] - q[0]).hypot(p[1] - q[1]) < Self::SAME_PLACE_M {
                        mask[i * self.ground.len() + j] = -1e4;
                    }
                }
            }
        }
        Tensor::from_data(
            TensorData::new(mask, [ground.len(), self.ground.len()]),
            device,
        )
    }

    pub fn len(&self) -> usize {
        self.rows.as_ref().map_or(0, |(l, _)| l.dims()[0])
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The remembered (LiDAR, camera) rows, untracked, and their mask for anchors at
    /// `ground` ([`NegativeMemory::same_place_mask`]).
    pub fn negatives(
        &self,
        ground: &[Option<[f64; 2]>],
        device: &B::Device,
    ) -> Option<Negatives<B>> {
        let (l, c) = self.rows.as_ref()?;
        Some(Negatives {
            lidar: Tensor::from_inner(l.clone()),
            camera: Tensor::from_inner(c.clone()),
            mask: self.same_place_mask(ground, device),
        })
    }

    /// Keeps a batch's rows (at `ground`) in front of the older ones, up to the capacity.
    pub fn remember(
        &mut self,
        lidar: Tensor<B, 2>,
        camera: Tensor<B, 2>,
        ground: &[Option<[f64; 2]>],
    ) {
        if self.capacity == 0 {
            return;
        }
        let capacity = self.capacity;
        self.ground.splice(0..0, ground.iter().copied());
        self.ground.truncate(capacity);
        let keep = |new: Tensor<B, 2>, old: Option<Tensor<B::InnerBackend, 2>>| {
            let new = new.inner();
            let all = match old {
                Some(old) => Tensor::cat(vec![new, old], 0),
                None => new,
            };
            let [n, d] = all.dims();
            all.slice([0..n.min(capacity), 0..d])
        };
        let (old_l, old_c) = self.rows.take().unzip();
        self.rows = Some((keep(lidar, old_l), keep(camera, old_c)));
    }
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
    let parts = loss_parts(model, cfg, b, device, &|t| Ok(t), None).expect("no collective");
    (parts.total(), parts.camera, parts.lidar)
}

/// Extra negatives of InfoNCE: rows of each modality, and the additive [anchors, rows]
/// mask of those that are no negatives.
pub struct Negatives<B: Backend> {
    pub lidar: Tensor<B, 2>,
    pub camera: Tensor<B, 2>,
    pub mask: Tensor<B, 2>,
}

/// [`LossParts`] of a batch, the pair terms over `gather`'s rows: this replica's
/// embeddings as they are on one device, every replica's in data-parallel training (see
/// [`crate::parallel`]). The positives' mask, when there is one, is the gathered batch's;
/// `negatives` (LiDAR, camera) are InfoNCE's extra ones.
pub fn loss_parts<B: Backend>(
    model: &LipLoc<B>,
    cfg: &ModelConfig,
    b: &Batch,
    device: &B::Device,
    gather: &dyn Fn(Tensor<B, 2>) -> liploc_core::Result<Tensor<B, 2>>,
    negatives: Option<Negatives<B>>,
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
    let mut paired = None;
    let (pairs, samples) = match cfg.loss {
        LossKind::Infonce | LossKind::SoftClip => {
            let (all_lid, all_cam) = (gather(lid.clone())?, gather(cam.clone())?);
            paired = Some((all_lid.clone(), all_cam.clone()));
            let l = match (cfg.loss, &b.positives, negatives) {
                (LossKind::Infonce, Some(mask), _) => {
                    let n = all_lid.dims()[0];
                    let mask = Tensor::from_data(TensorData::new(mask.clone(), [n, n]), device);
                    loss::infonce_multi_positive(all_lid, all_cam, scale, mask)
                }
                (LossKind::Infonce, None, Some(n)) => {
                    loss::infonce_with_negatives(all_lid, all_cam, scale, n.lidar, n.camera, n.mask)
                }
                (LossKind::Infonce, None, None) => loss::infonce(all_lid, all_cam, scale),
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
        paired,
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
/// heads). The batch's embeddings join `memory`'s extra negatives for the next steps.
/// Returns the updated model and the whole batch's loss.
#[allow(clippy::too_many_arguments)]
pub fn step<B: AutodiffBackend>(
    model: LipLoc<B>,
    opt: &mut Optimizers<B>,
    cfg: &ModelConfig,
    batch: &Batch,
    lrs: [f64; 3],
    device: &B::Device,
    peer: &Peer,
    memory: &mut NegativeMemory<B>,
) -> liploc_core::Result<(LipLoc<B>, f64)> {
    let gather = |t| peer.gather(t);
    let negatives = memory.negatives(&batch.ground, device);
    let parts = loss_parts(&model, cfg, batch, device, &gather, negatives)?;
    if let Some((lidar, camera)) = &parts.paired {
        memory.remember(lidar.clone(), camera.clone(), &batch.ground);
    }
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

#[cfg(test)]
mod tests {
    use super::NegativeMemory;
    use burn::tensor::{Tensor, TensorData};
    use liploc_model::CpuTrainBackend as B;

    fn rows(first: f32, n: usize) -> Tensor<B, 2> {
        let values: Vec<f32> = (0..n * 2).map(|i| first + i as f32).collect();
        Tensor::from_data(TensorData::new(values, [n, 2]), &Default::default())
    }

    fn values(t: Tensor<B, 2>) -> Vec<f32> {
        super::to_vec(t)
    }

    #[test]
    fn the_memory_keeps_the_newest_rows_first_up_to_its_capacity() {
        let dev = Default::default();
        let at = |x: f64| Some([x, 0.0]);
        let mut m = NegativeMemory::<B>::new(Some(5));
        assert!(m.negatives(&[], &dev).is_none());
        m.remember(rows(0.0, 3), rows(100.0, 3), &[at(0.0), at(100.0), None]);
        assert_eq!(m.len(), 3);
        m.remember(
            rows(10.0, 3),
            rows(110.0, 3),
            &[at(200.0), at(300.0), at(400.0)],
        );
        assert_eq!(m.len(), 5);
        // An anchor at x = 105 has the row at 100 as its own place, none of the others;
        // one without a pose keeps every row.
        let n = m.negatives(&[at(105.0), None], &dev).unwrap();
        let mask = super::to_vec(n.mask);
        assert_eq!(mask, [0.0, 0.0, 0.0, 0.0, -1e4, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let (l, c) = (n.lidar, n.camera);
        // The second batch's three rows, then the first batch's first two.
        let want: Vec<f32> = [10.0, 11.0, 12.0, 13.0, 14.0, 15.0, 0.0, 1.0, 2.0, 3.0].to_vec();
        assert_eq!(values(l), want);
        assert_eq!(
            values(c),
            want.iter().map(|v| v + 100.0).collect::<Vec<_>>()
        );
        let mut none = NegativeMemory::<B>::new(None);
        none.remember(rows(0.0, 3), rows(0.0, 3), &[None, None, None]);
        assert!(none.is_empty() && none.negatives(&[], &dev).is_none());
    }
}
