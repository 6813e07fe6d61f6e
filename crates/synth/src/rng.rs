//! Deterministic randomness: see `liploc_core::rng`.
pub use liploc_core::rng::*;
