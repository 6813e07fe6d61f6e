//! The three losses over a batch of N (camera, LiDAR) pairs. Row i of both embedding
//! matrices is the same place.
//!
//! - InfoNCE (paper): logits = s * L C^T; mean of the row-wise and column-wise cross
//!   entropy with the diagonal as target.
//! - Multi-positive InfoNCE: the same, but every pair marked positive (frames of one
//!   drive within a radius of each other, which are near duplicates of one place) shares
//!   the target of its row: row i's target is uniform over its positives, so consecutive
//!   frames are not pushed apart as negatives. With only the diagonal marked, InfoNCE.
//! - Soft CLIP (release): the same logits (s = 1 / T), targets
//!   softmax((C C^T + L L^T) / 2 * T) row-wise, cross entropy in both directions against
//!   them. The release divides the logits by T and multiplies the targets' similarities
//!   by it, so the two use the temperature in opposite ways.
//! - Triplet (baseline): max(d(a, p) - d(a, n) + margin, 0) with Euclidean distance,
//!   LiDAR->camera and camera->LiDAR averaged, one negative per anchor.

use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

fn soft_cross_entropy<B: Backend>(logits: Tensor<B, 2>, targets: Tensor<B, 2>) -> Tensor<B, 1> {
    (targets.neg() * log_softmax(logits, 1))
        .sum_dim(1)
        .squeeze_dim(1)
}

fn eye<B: Backend>(n: usize, device: &B::Device) -> Tensor<B, 2> {
    Tensor::eye(n, device)
}

/// `lidar`, `camera`: [N, D]; `scale`: [1]. Returns a scalar [1].
pub fn infonce<B: Backend>(
    lidar: Tensor<B, 2>,
    camera: Tensor<B, 2>,
    scale: Tensor<B, 1>,
) -> Tensor<B, 1> {
    let n = lidar.dims()[0];
    let logits = lidar.matmul(camera.transpose()) * scale.unsqueeze_dim(1);
    let target = eye::<B>(n, &logits.device());
    let l = soft_cross_entropy(logits.clone(), target.clone()).mean();
    let c = soft_cross_entropy(logits.transpose(), target).mean();
    (l + c).div_scalar(2.0)
}

/// [`infonce`] with several positives per row: `positives` is a symmetric [N, N] 0/1
/// matrix with ones on the diagonal; each row's (and column's) target is its positives,
/// each weighted 1 / (their count).
pub fn infonce_multi_positive<B: Backend>(
    lidar: Tensor<B, 2>,
    camera: Tensor<B, 2>,
    scale: Tensor<B, 1>,
    positives: Tensor<B, 2>,
) -> Tensor<B, 1> {
    let logits = lidar.matmul(camera.transpose()) * scale.unsqueeze_dim(1);
    let target = positives.clone() / positives.sum_dim(1);
    let l = soft_cross_entropy(logits.clone(), target.clone()).mean();
    // The mask is symmetric, so the columns' targets are the rows' transposed.
    let c = soft_cross_entropy(logits.transpose(), target).mean();
    (l + c).div_scalar(2.0)
}

pub fn soft_clip<B: Backend>(
    lidar: Tensor<B, 2>,
    camera: Tensor<B, 2>,
    scale: Tensor<B, 1>,
) -> Tensor<B, 1> {
    let s = scale.unsqueeze_dim::<2>(1);
    let logits = lidar.clone().matmul(camera.clone().transpose()) * s.clone();
    let cam_sim = camera.clone().matmul(camera.transpose());
    let lid_sim = lidar.clone().matmul(lidar.transpose());
    // The release multiplies by the temperature T = 1 / s here (it divides the logits by it).
    let targets = softmax((cam_sim + lid_sim).div_scalar(2.0) / s, 1);
    let l = soft_cross_entropy(logits.clone(), targets.clone());
    let c = soft_cross_entropy(logits.transpose(), targets.transpose());
    (l + c).div_scalar(2.0).mean()
}

fn distance<B: Backend>(a: Tensor<B, 2>, b: Tensor<B, 2>) -> Tensor<B, 1> {
    // PyTorch's pairwise_distance adds eps = 1e-6 to the difference.
    (a - b)
        .add_scalar(1e-6)
        .powf_scalar(2.0)
        .sum_dim(1)
        .sqrt()
        .squeeze_dim(1)
}

/// `negatives_*[i]` is the embedding of a different place than row i, from the extra
/// forward pass the triplet baseline needs.
pub fn triplet<B: Backend>(
    lidar: Tensor<B, 2>,
    camera: Tensor<B, 2>,
    negative_lidar: Tensor<B, 2>,
    negative_camera: Tensor<B, 2>,
    margin: f32,
) -> Tensor<B, 1> {
    let hinge = |anchor: Tensor<B, 2>, positive: Tensor<B, 2>, negative: Tensor<B, 2>| {
        (distance(anchor.clone(), positive) - distance(anchor, negative))
            .add_scalar(margin)
            .clamp_min(0.0)
            .mean()
    };
    let l2c = hinge(lidar.clone(), camera.clone(), negative_camera);
    let c2l = hinge(camera, lidar, negative_lidar);
    (l2c + c2l).div_scalar(2.0)
}
