//! liploc-model: the LIP-Loc dual encoder (ViT or ResNet per modality, projection heads
//! into a shared 256-d space), its losses, input transforms, and weight import/export
//! with the release's PyTorch `state_dict` key names.
//!
//! Generic over the burn backend; [`CpuBackend`] (burn's `flex`) is the default, CUDA
//! comes with the `cuda` feature.

pub mod augment;
pub mod config;
pub mod device;
pub mod loss;
pub mod model;
pub mod netvlad;
pub mod pool;
pub mod range_prediction;
pub mod resnet;
pub mod transforms;
pub mod vit;
pub mod weights;

pub use config::{Backbone, LossKind, ModelConfig, Pooling, RangePrediction, Temperature};
pub use model::LipLoc;

pub use liploc_kernels::{CpuBackend, CpuTrainBackend};
