//! liploc-lidar
