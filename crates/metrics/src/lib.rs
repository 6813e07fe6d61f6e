//! liploc-metrics: what liploc measures and draws, one implementation each.
//!
//! - [`recall`]: recall@K at a distance threshold (liploc-evaluate's reports and
//!   liploc-train's validation).
//! - [`plot`]: the plots of the loss, learning rate, recall@K and memory.

pub mod plot;
pub mod recall;
