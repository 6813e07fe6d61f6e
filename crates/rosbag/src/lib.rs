//! liploc-rosbag: robot recordings as liploc reads them. A ROS 2 bag in MCAP storage
//! (a `.mcap` file or a rosbag2 folder) or a ROS 1 `.bag` is streamed message by message
//! ([`Recording`]); `sensor_msgs/PointCloud2` becomes points ([`cloud`]), camera
//! messages RGB images ([`camera`]), and odometry, poses, the tf tree or GNSS fixes
//! poses interpolated at any stamp ([`poses`]). [`write::BagWriter`] writes ROS 2 bags
//! (liploc-synth's drives, the tests).
//!
//! Messages are decoded through serde from the ROS interface definitions ([`msg`]).

pub mod camera;
pub mod cloud;
pub mod msg;
pub mod poses;
mod recording;
mod ros1;
pub mod wire;
pub mod write;

pub use recording::{mcap_error, RawMessage, Recording, Storage, Topic};

/// The LiDAR message type.
pub const POINT_CLOUD2: &str = "sensor_msgs/PointCloud2";
