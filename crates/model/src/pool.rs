//! Global pooling of a ResNet's last feature map into one vector per image: the average
//! (timm's and the release's), or generalised mean (GeM) pooling, the p-th root of the
//! mean of x^p per channel, which weighs the strongest activations more as p grows (p = 1
//! is the average, p -> infinity the maximum). Retrieval models commonly use p = 3.

use crate::config::Pooling;
use burn::tensor::backend::Backend;
use burn::tensor::Tensor;

/// GeM's floor on the activations before the power (they are ReLU outputs, >= 0; zeros
/// would give an infinite gradient of x^(1/p) at 0).
pub const GEM_EPS: f32 = 1e-6;

/// `[B, C, H, W]` -> `[B, C]`.
pub fn global_pool<B: Backend>(x: Tensor<B, 4>, pooling: Pooling) -> Tensor<B, 2> {
    let [b, c, h, w] = x.dims();
    let x = x.reshape([b, c, h * w]);
    match pooling {
        Pooling::Average => x.mean_dim(2).reshape([b, c]),
        Pooling::Gem { p } => x
            .clamp_min(GEM_EPS)
            .powf_scalar(p)
            .mean_dim(2)
            .powf_scalar(1.0 / p)
            .reshape([b, c]),
        Pooling::Netvlad { .. } => unreachable!("NetVLAD pools through its module"),
    }
}

/// Each row scaled to unit length (a zero row stays zero).
pub fn l2_normalize<B: Backend>(x: Tensor<B, 2>) -> Tensor<B, 2> {
    let norm = x
        .clone()
        .powf_scalar(2.0)
        .sum_dim(1)
        .sqrt()
        .clamp_min(1e-12);
    x / norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CpuBackend;
    use burn::tensor::TensorData;

    fn pooled(values: Vec<f32>, [b, c, h, w]: [usize; 4], pooling: Pooling) -> Vec<f32> {
        let x = Tensor::<CpuBackend, 4>::from_data(
            TensorData::new(values, [b, c, h, w]),
            &Default::default(),
        );
        global_pool(x, pooling).into_data().to_vec().unwrap()
    }

    #[test]
    fn gem_is_the_p_th_root_of_the_mean_of_powers() {
        // Channel 0: 1, 2, 3, 4 -> (100 / 4)^(1/3) = 25^(1/3); channel 1: 0, 0, 0, 2 ->
        // ((3 eps^3 + 8) / 4)^(1/3) = 2^(1/3) to f32 precision.
        let v = vec![1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 2.0];
        let gem = pooled(v.clone(), [1, 2, 2, 2], Pooling::Gem { p: 3.0 });
        let want = [25f64.powf(1.0 / 3.0), 2f64.powf(1.0 / 3.0)];
        for (g, w) in gem.iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-5, "{gem:?} against {want:?}");
        }
        // p = 1 is the average; the average pool is the plain mean.
        let one = pooled(v.clone(), [1, 2, 2, 2], Pooling::Gem { p: 1.0 });
        let avg = pooled(v, [1, 2, 2, 2], Pooling::Average);
        for (a, b) in one.iter().zip(&avg) {
            assert!((a - b).abs() < 1e-6);
        }
        assert_eq!(avg, vec![2.5, 0.5]);
    }

    #[test]
    fn gem_lies_between_the_mean_and_the_maximum() {
        let v: Vec<f32> = (0..2 * 3 * 5)
            .map(|i| ((i * 7) % 11) as f32 / 3.0)
            .collect();
        let gem = pooled(v.clone(), [2, 3, 1, 5], Pooling::Gem { p: 3.0 });
        for (k, row) in v.chunks(5).enumerate() {
            let mean = row.iter().sum::<f32>() / 5.0;
            let max = row.iter().cloned().fold(0f32, f32::max);
            assert!(
                gem[k] >= mean - 1e-5 && gem[k] <= max + 1e-5,
                "{k}: {}",
                gem[k]
            );
        }
    }
}
