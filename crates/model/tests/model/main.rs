//! liploc-model's integration tests in one binary (each part instantiates the model and
//! burn's autodiff, so one binary is compiled and linked instead of two).

mod fused;
mod model;
