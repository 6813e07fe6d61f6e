//! liploc-localize's integration tests in one binary: each part links the model and the
//! stages, so one binary is linked instead of two.

mod cli;
mod common;
mod synthetic;
