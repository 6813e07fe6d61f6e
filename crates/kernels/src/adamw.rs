//! AdamW with the update done in one pass per parameter on the CPU backend.
//!
//! burn's `AdamW` runs the update as about a dozen element-wise tensor operations per
//! parameter, each a pass over memory and most a fresh buffer, a large share of a small
//! model's step (docs/results/train-speed.md). [`FusedAdamW`] computes the same numbers (the same
//! f32 operations in the same order, so bit for bit the same parameters and moments) in
//! one pass, in place where the buffers are not shared, and keeps burn's state record, so
//! saved optimiser states load either way. Other backends get burn's `AdamW` itself.

use crate::cpu::{downcast, overwritable, same, values_mut};
use crate::CpuBackend;
use burn::backend::flex::FlexTensor;
use burn::optim::{
    AdamW, AdamWConfig, AdamWState, AdaptiveMomentumState, LearningRate, SimpleOptimizer,
};
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorPrimitive};
use rayon::prelude::*;

/// AdamW (PyTorch's decoupled weight decay; no AMSGrad, no cautious decay).
#[derive(Clone)]
pub struct FusedAdamW {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    weight_decay: f32,
    /// burn's optimiser with the same settings, for the other backends.
    reference: AdamW,
}

impl FusedAdamW {
    pub fn new(beta_1: f32, beta_2: f32, epsilon: f32, weight_decay: f32) -> Self {
        let reference = AdamWConfig::new()
            .with_beta_1(beta_1)
            .with_beta_2(beta_2)
            .with_epsilon(epsilon)
            .with_weight_decay(weight_decay)
            .build();
        FusedAdamW {
            beta_1,
            beta_2,
            epsilon,
            weight_decay,
            reference,
        }
    }
}

/// The scalars of one update, rounded to f32 as burn's scalar operations round them.
#[derive(Debug, Clone, Copy)]
struct Coefficients {
    beta_1: f32,
    beta_2: f32,
    /// `1 - beta`, computed in f32.
    factor_1: f32,
    factor_2: f32,
    /// Bias corrections `1 - beta^t`.
    correction_1: f32,
    correction_2: f32,
    epsilon: f32,
    /// `1 - lr * weight_decay` (in f64, then f32), or `None` without decay.
    decay: Option<f32>,
    lr: f32,
}

/// One parameter's update in place: the moments from the gradient (`first`: no moments
/// yet), then the parameter. Each line is one of burn's AdamW operations.
fn update(c: Coefficients, first: bool, p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32]) {
    const CHUNK: usize = 1 << 14;
    let chunks = p
        .par_chunks_mut(CHUNK)
        .zip(g.par_chunks(CHUNK))
        .zip(m.par_chunks_mut(CHUNK))
        .zip(v.par_chunks_mut(CHUNK));
    chunks.for_each(move |(((p, g), m), v)| {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") {
            // SAFETY: this CPU has AVX, just checked.
            return unsafe { update_chunk_avx(c, first, p, g, m, v) };
        }
        update_chunk(c, first, p, g, m, v)
    });
}

/// [`update_chunk`] with 8-lane vectors (the default target has 4): the same operations
/// lane by lane, so the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
fn update_chunk_avx(
    c: Coefficients,
    first: bool,
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    update_chunk(c, first, p, g, m, v)
}

// Slices of one length (no bounds checks), the scalars in locals and the branch outside
// the loops, so that they vectorise; without decay the factor 1 leaves p exactly as it
// is.
#[inline(always)]
fn update_chunk(
    c: Coefficients,
    first: bool,
    p: &mut [f32],
    g: &[f32],
    m: &mut [f32],
    v: &mut [f32],
) {
    let Coefficients {
        beta_1,
        beta_2,
        factor_1,
        factor_2,
        correction_1,
        correction_2,
        epsilon,
        decay,
        lr,
    } = c;
    let decay = decay.unwrap_or(1.0);
    let n = p.len();
    let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
    if first {
        for i in 0..n {
            m[i] = g[i] * factor_1;
            v[i] = (g[i] * g[i]) * factor_2;
        }
    } else {
        for i in 0..n {
            m[i] = m[i] * beta_1 + g[i] * factor_1;
            v[i] = v[i] * beta_2 + (g[i] * g[i]) * factor_2;
        }
    }
    for i in 0..n {
        let delta = (m[i] / correction_1) / ((v[i] / correction_2).sqrt() + epsilon);
        p[i] = p[i] * decay - delta * lr;
    }
}

/// The tensor's buffer, for this update to write.
fn writable<const D: usize>(t: Tensor<CpuBackend, D>) -> FlexTensor {
    overwritable(t.into_primitive().tensor())
}

fn zeros_like(t: &FlexTensor) -> FlexTensor {
    FlexTensor::zeros(t.layout().shape().clone(), t.dtype())
}

fn from_flex<const D: usize>(t: FlexTensor) -> Tensor<CpuBackend, D> {
    Tensor::from_primitive(TensorPrimitive::Float(t))
}

impl<B: Backend> SimpleOptimizer<B> for FusedAdamW {
    type State<const D: usize> = AdamWState<B, D>;

    fn step<const D: usize>(
        &self,
        lr: LearningRate,
        tensor: Tensor<B, D>,
        grad: Tensor<B, D>,
        state: Option<Self::State<D>>,
    ) -> (Tensor<B, D>, Option<Self::State<D>>) {
        let cpu = |t: Tensor<B, D>| downcast::<_, Tensor<CpuBackend, D>>(t);
        let back = |t: Tensor<CpuBackend, D>| same::<_, Tensor<B, D>>(t);
        let (tensor, grad) = match (cpu(tensor), cpu(grad)) {
            (Ok(t), Ok(g)) if t.dtype() == burn::tensor::DType::F32 => (t, g),
            (t, g) => {
                let t = t.map_or_else(|e| e, back);
                let g = g.map_or_else(|e| e, back);
                return self.reference.step(lr, t, g, state);
            }
        };
        let time = state.as_ref().map_or(0, |s| s.momentum.time) + 1;
        let mut p = writable(tensor);
        let g = writable(grad);

        let (mut m, mut v) = match state {
            Some(s) => {
                let moment = |t| writable(cpu(t).unwrap_or_else(|_| unreachable!()));
                (moment(s.momentum.moment_1), moment(s.momentum.moment_2))
            }
            None => (zeros_like(&p), zeros_like(&p)),
        };
        let decay = lr * self.weight_decay as f64;
        let c = Coefficients {
            beta_1: self.beta_1,
            beta_2: self.beta_2,
            factor_1: 1.0 - self.beta_1,
            factor_2: 1.0 - self.beta_2,
            correction_1: 1.0 - self.beta_1.powi(time as i32),
            correction_2: 1.0 - self.beta_2.powi(time as i32),
            epsilon: self.epsilon,
            decay: (decay != 0.0).then_some((1.0 - decay) as f32),
            lr: lr as f32,
        };
        let (start, end) = g.layout().contiguous_offsets().expect("made contiguous");
        let g = &g.storage::<f32>()[start..end];
        update(
            c,
            time == 1,
            values_mut(&mut p),
            g,
            values_mut(&mut m),
            values_mut(&mut v),
        );
        let momentum = AdaptiveMomentumState {
            time,
            moment_1: back(from_flex(m)),
            moment_2: back(from_flex(v)),
            max_moment_2: None,
        };
        (back(from_flex(p)), Some(AdamWState { momentum }))
    }

    fn to_device<const D: usize>(state: Self::State<D>, device: &B::Device) -> Self::State<D> {
        <AdamW as SimpleOptimizer<B>>::to_device(state, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::CpuTrainBackend as Ad;
    use burn::nn::{Linear, LinearConfig};
    use burn::optim::adaptor::OptimizerAdaptor;
    use burn::optim::{GradientsParams, Optimizer};
    use burn::tensor::TensorData;

    fn values<const D: usize>(t: Tensor<Ad, D>) -> Vec<f32> {
        t.into_data().into_vec().unwrap()
    }

    /// `steps` updates of `layer` on a fixed loss, by `opt`.
    fn train<O: Optimizer<Linear<Ad>, Ad>>(
        mut opt: O,
        mut layer: Linear<Ad>,
        steps: usize,
    ) -> Linear<Ad> {
        let device = Default::default();
        let x: Vec<f32> = (0..21)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) / 3.0)
            .collect();
        let x = Tensor::<Ad, 2>::from_data(TensorData::new(x, [3, 7]), &device);
        for step in 0..steps {
            let y = layer.forward(x.clone());
            let loss = (y.clone() * y).sum() + layer.weight.val().sum();
            let grads = GradientsParams::from_grads(loss.backward(), &layer);
            layer = opt.step(1e-2 / (step + 1) as f64, layer, grads);
        }
        layer
    }

    #[test]
    fn same_parameters_as_burns_adamw_bit_for_bit() {
        for decay in [0.0, 0.1] {
            let burns = AdamWConfig::new()
                .with_beta_1(0.9)
                .with_beta_2(0.999)
                .with_epsilon(1e-8)
                .with_weight_decay(decay)
                .init::<Ad, Linear<Ad>>();
            let fused = OptimizerAdaptor::from(FusedAdamW::new(0.9, 0.999, 1e-8, decay));
            let start = LinearConfig::new(7, 5).init::<Ad>(&Default::default());
            // burn initialises parameters lazily, each clone anew: read them first.
            let _ = (start.weight.val(), start.bias.as_ref().map(|b| b.val()));
            let (a, b) = (
                train(burns, start.clone(), 4),
                train(fused, start.clone(), 4),
            );
            let moved = values(a.weight.val()) != values(start.weight.val());
            assert!(moved, "the steps changed the weights");
            assert_eq!(
                values(a.weight.val()),
                values(b.weight.val()),
                "decay {decay}"
            );
            let bias = |l: &Linear<Ad>| values(l.bias.as_ref().unwrap().val());
            assert_eq!(bias(&a), bias(&b), "decay {decay}");
        }
    }

    #[test]
    fn first_step_moves_each_weight_by_lr_against_its_gradient_sign() {
        // After one step m_hat = g and v_hat = g^2, so the update is lr * g / (|g| + eps)
        // on top of the decay: p (1 - lr wd) - lr sign(g) for |g| >> eps.
        let (lr, wd) = (0.01, 0.5);
        let opt = FusedAdamW::new(0.9, 0.999, 1e-8, wd as f32);
        let p: Vec<f32> = vec![1.0, -2.0, 0.5, 3.0];
        let g: Vec<f32> = vec![0.25, -4.0, 1e-3, -0.5];
        let t =
            |v: &Vec<f32>| Tensor::<CpuBackend, 1>::from_floats(v.as_slice(), &Default::default());
        let (out, state) = SimpleOptimizer::<CpuBackend>::step(&opt, lr, t(&p), t(&g), None);
        let out: Vec<f32> = out.into_data().into_vec().unwrap();
        for i in 0..4 {
            let expected = p[i] as f64 * (1.0 - lr * wd) - lr * (g[i] as f64).signum();
            assert!(
                (out[i] as f64 - expected).abs() < 1e-6,
                "{i}: {} vs {expected}",
                out[i]
            );
        }
        let momentum = state.unwrap().momentum;
        assert_eq!(momentum.time, 1);
        let m: Vec<f32> = momentum.moment_1.into_data().into_vec().unwrap();
        assert!((m[1] - -0.4).abs() < 1e-6, "m = (1 - beta_1) g: {}", m[1]);
    }
}
