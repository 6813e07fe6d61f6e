//! Measurements of the stage binaries as a user runs them (`make memory`, `make
//! memory-rosbag`, the last step of `make bench-scale`), through the bin `liploc-memory`:
//!
//! - [`memory`]: peak resident memory of the streaming stages as the frames file grows,
//!   and of liploc-preprocess on ROS 2 bags of growing size.
//! - [`large_map`]: liploc-localize's start-up, latency and memory on a city-sized map
//!   (`liploc-memory --large-map N`).

pub mod large_map;
pub mod memory;
