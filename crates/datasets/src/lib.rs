//! liploc-datasets
