//! liploc-kernels: the CPU kernels behind liploc's networks. LayerNorm, BatchNorm (train
//! mode, alone, with the ReLU after it, or with a ResNet block's residual and ReLU),
//! attention, Linear, GELU, conv2d, max pooling and a ViT's token assembly, forward and
//! backward each in one pass over contiguous data, as autodiff operations of their own,
//! their products by the `gemm` crate (the large ones on all threads by our own,
//! [`panels`]). burn builds the norms from about ten broadcasting element-wise operations
//! whose backward walks strided views; on the CPU backends these kernels replace them.
//! Every other backend (CUDA, f16) takes burn's modules unchanged: [`dispatch`] makes the
//! choice at run time by the backend's type, so the model code stays generic. Sums run in
//! a fixed order, so a step gives the same result whichever thread ran what.
//!
//! The interface is safe: burn modules and tensors in, tensors out. Every `unsafe` of the
//! model path (SIMD intrinsics, buffers written in place) lives here, each `unsafe fn`
//! with its `# Safety` contract.
//!
//! [`FusedAdamW`]: the optimiser's update in one pass per parameter.
//!
//! One file a job: [`cpu`] (downcasts, buffers, the autodiff record), [`dispatch`] (which
//! path a tensor takes), [`reduce`] (ordered sums), [`approx`] (vectorising exp and erf),
//! [`wide`] (8-lane loops on AVX2), [`gemm`] (products), [`panels`] (the large ones), then
//! one file per kernel. Their tests against burn's own modules are in liploc-model's test
//! binary (`crates/model/tests/model/kernels.rs`), which instantiates burn's autodiff
//! already: a test binary of their own would compile it a second time.

/// The kernels' one-time setup, made by the program that owns the backend before its first
/// step (`liploc_model::device`'s dispatch does): the `gemm` crate's packing policy, a
/// process-wide setting of that crate. Without it every kernel gives the same bits, more
/// slowly.
pub fn setup() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(gemm::pack_every_operand);
}

/// The CPU inference backend (burn's `flex`), the one these kernels serve.
pub type CpuBackend = burn::backend::Flex;
/// The CPU training backend: [`CpuBackend`] under burn's autodiff.
pub type CpuTrainBackend = burn::backend::Autodiff<CpuBackend>;

mod adamw;
mod approx;
mod attention;
mod batch_norm;
mod conv;
pub mod cpu;
pub mod dispatch;
mod gelu;
mod gemm;
mod layer_norm;
mod linear;
mod max_pool;
#[cfg(target_arch = "x86_64")]
mod panels;
mod reduce;
mod tokens;
mod wide;

pub use adamw::FusedAdamW;
pub use attention::attention;
pub use batch_norm::{batch_norm, batch_norm_add_relu, batch_norm_relu};
pub use conv::conv2d;
pub use dispatch::with_burn_modules;
pub use gelu::gelu;
pub use gemm::{product_flops, sgemm};
pub use layer_norm::layer_norm;
pub use linear::linear;
pub use max_pool::max_pool2d;
pub use tokens::{tokens, tokens_unfused};
