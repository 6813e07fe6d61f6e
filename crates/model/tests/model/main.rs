//! liploc-model's and liploc-kernels' integration tests in one binary (each part instantiates the model and
//! burn's autodiff, so one binary is compiled and linked, not one per file).

mod kernels;
mod model;
mod vit_shortcut;
