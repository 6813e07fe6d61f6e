//! Validation after each epoch: loss, in-batch top-1, collapse measure, and recall@1 at
//! 20 m through the one recall implementation ([`liploc_metrics::recall`]).

use burn::tensor::backend::Backend;
use liploc_checkpoint::TrainConfig;
use liploc_core::Result;
use liploc_metrics::recall::{recall_at_k, Distance};
use liploc_model::{LipLoc, LossKind};
use std::sync::Arc;

use crate::data::{make_batch, BatchSpec, FrameSet};
use crate::step::{batch_loss, to_vec};

pub struct Validation {
    pub loss: f64,
    pub mean_cosine_camera: f64,
    pub mean_cosine_lidar: f64,
    pub top1_l2c: f64,
    pub top1_c2l: f64,
    pub recall1: Option<f64>,
}

impl Validation {
    /// Near-identical embeddings for every input.
    pub fn collapsed(&self) -> bool {
        self.mean_cosine_camera > 0.95 || self.mean_cosine_lidar > 0.95
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn mean_pairwise_cosine(e: &[f32], dim: usize) -> f64 {
    let rows: Vec<Vec<f64>> = e
        .chunks_exact(dim)
        .map(|r| {
            let n = r
                .iter()
                .map(|v| (*v as f64).powi(2))
                .sum::<f64>()
                .sqrt()
                .max(1e-12);
            r.iter().map(|v| *v as f64 / n).collect()
        })
        .collect();
    let n = rows.len();
    if n < 2 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            s += rows[i]
                .iter()
                .zip(&rows[j])
                .map(|(a, b)| a * b)
                .sum::<f64>();
        }
    }
    s / (n * (n - 1) / 2) as f64
}

/// Fraction of rows `i` of `a` whose most similar row of `b` is row `i`.
fn top1(a: &[f32], b: &[f32], dim: usize) -> f64 {
    let n = a.len() / dim;
    let hits = (0..n)
        .filter(|&i| {
            let q = &a[i * dim..(i + 1) * dim];
            let scores: Vec<f32> = b.chunks_exact(dim).map(|r| dot(q, r)).collect();
            let best = (0..n).fold(0, |best, j| if scores[j] > scores[best] { j } else { best });
            best == i
        })
        .count();
    hits as f64 / n as f64
}

/// Recall@1 at `threshold_m` on the ground plane (axes of the frames file), camera queries
/// against the LiDAR embeddings of the same frames; `None` with fewer than two poses.
pub fn recall_at_1(
    cam: &[f32],
    lid: &[f32],
    dim: usize,
    positions: &[Option<[f64; 3]>],
    axes: [usize; 2],
    threshold_m: f64,
) -> Option<f64> {
    let posed: Vec<usize> = (0..positions.len())
        .filter(|&i| positions[i].is_some())
        .collect();
    if posed.len() < 2 {
        return None;
    }
    // Highest dot product among posed frames; ties go to the lower frame.
    let nearest: Vec<Vec<i64>> = posed
        .iter()
        .map(|&q| {
            let qv = &cam[q * dim..(q + 1) * dim];
            let score = |j: usize| dot(qv, &lid[j * dim..(j + 1) * dim]);
            let best = posed
                .iter()
                .copied()
                .max_by(|&a, &b| score(a).total_cmp(&score(b)).then(b.cmp(&a)))
                .expect("two or more posed frames");
            vec![best as i64]
        })
        .collect();
    let all: Vec<[f64; 3]> = positions
        .iter()
        .map(|p| p.unwrap_or([f64::NAN; 3]))
        .collect();
    let queries: Vec<[f64; 3]> = posed.iter().map(|&q| all[q]).collect();
    let r = recall_at_k(
        &queries,
        &all,
        &nearest,
        1,
        threshold_m,
        Distance::Ground,
        axes,
    );
    Some(r.recall[0])
}

/// Validate `model` on `set` in fixed, unshuffled batches (the tail that does not fill a
/// batch is embedded for recall, not scored for loss).
pub fn validate<B: Backend>(
    model: &LipLoc<B>,
    cfg: &TrainConfig,
    set: &Arc<FrameSet>,
    axes: [usize; 2],
    device: &B::Device,
) -> Result<Validation> {
    let m = &cfg.model;
    let spec = BatchSpec {
        camera_size: m.camera_input,
        lidar_size: m.lidar_input,
        input: cfg.input,
        augment: false,
        negatives: m.loss == LossKind::Triplet,
        positive_radius_m: cfg.positive_radius_m,
        cross_drive_share: 0.0,
        seed: cfg.val_seed,
        epoch: 0,
    };
    let dim = m.projection_dim;
    let order: Vec<usize> = (0..set.len()).collect();
    let bs = cfg.batch_size.min(set.len()).max(2);
    let (mut loss_sum, mut loss_n, mut t_l2c, mut t_c2l) = (0.0, 0usize, 0.0, 0.0);
    let (mut cams, mut lids, mut positions) = (Vec::new(), Vec::new(), Vec::new());
    for chunk in order.chunks(bs) {
        let b = make_batch(set, chunk, &spec, 0)?;
        let (l, cam, lid) = batch_loss(model, m, &b, device);
        let (cam, lid) = (to_vec(cam), to_vec(lid));
        if chunk.len() == bs {
            loss_sum += to_vec(l)[0] as f64;
            loss_n += 1;
            t_l2c += top1(&lid, &cam, dim);
            t_c2l += top1(&cam, &lid, dim);
        }
        cams.extend(cam);
        lids.extend(lid);
        positions.extend(b.positions);
    }
    let nb = loss_n.max(1) as f64;
    Ok(Validation {
        loss: loss_sum / nb,
        mean_cosine_camera: mean_pairwise_cosine(&cams, dim),
        mean_cosine_lidar: mean_pairwise_cosine(&lids, dim),
        top1_l2c: t_l2c / nb,
        top1_c2l: t_c2l / nb,
        recall1: recall_at_1(&cams, &lids, dim, &positions, axes, 20.0),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recall_at_1_by_hand() {
        // Three frames 0, 10, 40 m along z; 2-d embeddings. Camera 0 matches LiDAR 1 (10 m:
        // hit), camera 1 matches LiDAR 2 (30 m: miss), camera 2 matches LiDAR 2 (hit);
        // frame 3 has no pose and is neither query nor candidate.
        let cam = [1.0, 0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0];
        let lid = [0.0, 0.1, 0.9, 0.1, 0.1, 0.9, 5.0, 5.0];
        let pos = [
            Some([0.0, 0.0, 0.0]),
            Some([0.0, 0.0, 10.0]),
            Some([0.0, 0.0, 40.0]),
            None,
        ];
        let r = recall_at_1(&cam, &lid, 2, &pos, [0, 2], 20.0).unwrap();
        assert!((r - 2.0 / 3.0).abs() < 1e-12, "{r}");
        assert_eq!(recall_at_1(&cam, &lid, 2, &pos[..1], [0, 2], 20.0), None);
    }

    #[test]
    fn top1_and_cosine_by_hand() {
        let a = [1.0, 0.0, 0.0, 1.0];
        assert_eq!(top1(&a, &a, 2), 1.0);
        assert_eq!(top1(&a, &[0.0, 1.0, 1.0, 0.0], 2), 0.0);
        assert!((mean_pairwise_cosine(&a, 2)).abs() < 1e-12);
        assert!((mean_pairwise_cosine(&[1.0, 1.0, 2.0, 2.0], 2) - 1.0).abs() < 1e-12);
    }
}
