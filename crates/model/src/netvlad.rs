//! NetVLAD pooling (Arandjelović et al., CVPR 2016): a ResNet's last feature map of N
//! local descriptors x_i (C wide) becomes K residual sums, one per learned cluster centre
//! c_k, each descriptor weighted by its soft assignment a_ik = softmax_k(w_k . x_i + b_k):
//!
//!   V_k = sum_i a_ik (x_i - c_k),
//!
//! each V_k L2-normalised ("intra-normalisation"), the K of them concatenated and the
//! whole L2-normalised again: a K * C vector per image. Unlike an average it keeps which
//! kind of local structure sits in the image, which place recognition needs.

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::softmax;
use burn::tensor::backend::Backend;
use burn::tensor::{Distribution, Tensor};
use liploc_kernels::linear;

/// Intra-normalisation's floor on a norm (an all-zero residual stays zero), as
/// [`crate::pool::l2_normalize`]'s.
const NORM_EPS: f32 = 1e-12;

#[derive(Module, Debug)]
pub struct NetVlad<B: Backend> {
    /// Soft assignment: C -> K logits per descriptor.
    pub assign: Linear<B>,
    /// Cluster centres, [K, C].
    pub centroids: Param<Tensor<B, 2>>,
}

impl<B: Backend> NetVlad<B> {
    pub fn new(channels: usize, clusters: usize, device: &B::Device) -> Self {
        NetVlad {
            assign: LinearConfig::new(channels, clusters).init(device),
            // Small centres: at the start every residual is close to the descriptor.
            centroids: Param::from_tensor(Tensor::random(
                [clusters, channels],
                Distribution::Normal(0.0, 0.1),
                device,
            )),
        }
    }

    /// `[B, C, H, W]` -> `[B, K * C]`.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 2> {
        let [b, c, h, w] = x.dims();
        let n = h * w;
        let k = self.centroids.dims()[0];
        // Descriptors as rows: [B, N, C].
        let x = x.reshape([b, c, n]).swap_dims(1, 2);
        let logits = linear(&self.assign, x.clone().reshape([b * n, c])).reshape([b, n, k]);
        let a = softmax(logits, 2);
        // sum_i a_ik x_i - c_k sum_i a_ik: [B, K, C].
        let weighted = a.clone().swap_dims(1, 2).matmul(x);
        let mass = a.sum_dim(1).reshape([b, k, 1]);
        let centres = self.centroids.val().reshape([1, k, c]);
        let v = weighted - centres * mass;
        crate::pool::l2_normalize(normalize_last(v).reshape([b, k * c]))
    }
}

fn normalize_last<B: Backend>(v: Tensor<B, 3>) -> Tensor<B, 3> {
    let norm = v
        .clone()
        .powf_scalar(2.0)
        .sum_dim(2)
        .sqrt()
        .clamp_min(NORM_EPS);
    v / norm
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CpuBackend;
    use burn::tensor::TensorData;

    /// NetVLAD in f64 loops, straight from the formula.
    fn reference(
        x: &[f32],
        [b, c, n]: [usize; 3],
        w: &[f32],
        bias: &[f32],
        cent: &[f32],
    ) -> Vec<f64> {
        let k = bias.len();
        let mut out = Vec::new();
        for bi in 0..b {
            let desc = |i: usize, ch: usize| x[(bi * c + ch) * n + i] as f64;
            let mut v = vec![0f64; k * c];
            for i in 0..n {
                // burn's Linear weight is [in, out].
                let logits: Vec<f64> = (0..k)
                    .map(|kk| {
                        bias[kk] as f64
                            + (0..c)
                                .map(|ch| desc(i, ch) * w[ch * k + kk] as f64)
                                .sum::<f64>()
                    })
                    .collect();
                let max = logits.iter().cloned().fold(f64::MIN, f64::max);
                let z: f64 = logits.iter().map(|l| (l - max).exp()).sum();
                for kk in 0..k {
                    let a = (logits[kk] - max).exp() / z;
                    for ch in 0..c {
                        v[kk * c + ch] += a * (desc(i, ch) - cent[kk * c + ch] as f64);
                    }
                }
            }
            for row in v.chunks_mut(c) {
                let norm = row.iter().map(|e| e * e).sum::<f64>().sqrt();
                row.iter_mut().for_each(|e| *e /= norm);
            }
            let norm = v.iter().map(|e| e * e).sum::<f64>().sqrt();
            out.extend(v.iter().map(|e| e / norm));
        }
        out
    }

    #[test]
    fn netvlad_matches_the_formula_in_f64() {
        let device = Default::default();
        let (b, c, h, w, k) = (2, 3, 2, 3, 4);
        let x: Vec<f32> = (0..b * c * h * w)
            .map(|i| ((i * 37) % 17) as f32 / 8.0)
            .collect();
        let mut vlad = NetVlad::<CpuBackend>::new(c, k, &device);
        let weight: Vec<f32> = (0..c * k)
            .map(|i| ((i * 5) % 7) as f32 / 7.0 - 0.4)
            .collect();
        let bias: Vec<f32> = (0..k).map(|i| i as f32 * 0.1 - 0.2).collect();
        let cent: Vec<f32> = (0..k * c).map(|i| ((i * 3) % 5) as f32 / 5.0).collect();
        vlad.assign.weight = Param::from_tensor(Tensor::from_data(
            TensorData::new(weight.clone(), [c, k]),
            &device,
        ));
        vlad.assign.bias = Some(Param::from_tensor(Tensor::from_data(
            TensorData::new(bias.clone(), [k]),
            &device,
        )));
        vlad.centroids = Param::from_tensor(Tensor::from_data(
            TensorData::new(cent.clone(), [k, c]),
            &device,
        ));
        let input =
            Tensor::<CpuBackend, 4>::from_data(TensorData::new(x.clone(), [b, c, h, w]), &device);
        let got: Vec<f32> = vlad.forward(input).into_data().to_vec().unwrap();
        let want = reference(&x, [b, c, h * w], &weight, &bias, &cent);
        assert_eq!(got.len(), b * k * c);
        for (i, (g, r)) in got.iter().zip(&want).enumerate() {
            assert!((*g as f64 - r).abs() < 1e-5, "{i}: {g} against {r}");
        }
    }
}
