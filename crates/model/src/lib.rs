//! liploc-model
