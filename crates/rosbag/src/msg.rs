//! The ROS messages liploc reads, field for field as the ROS interface definitions give
//! them (common_interfaces: sensor_msgs, geometry_msgs, nav_msgs, std_msgs, tf2_msgs;
//! builtin_interfaces). Both wire formats are positional (CDR for ROS 2, the ROS 1
//! serialisation for ROS 1), so the field order here is the definition's order.
//!
//! The two ROS generations differ only in the header: ROS 1's `std_msgs/Header` starts
//! with a `uint32 seq` and its `time` is two `uint32`; ROS 2's `builtin_interfaces/Time`
//! is `int32 sec, uint32 nanosec`. Every stamped message is generic over its header.

use serde::{Deserialize, Serialize};

/// What liploc needs of a header, whichever ROS generation wrote it.
pub trait Header {
    /// Nanoseconds since the clock's epoch (ROS 2's `sec` may be negative).
    fn stamp_ns(&self) -> i64;
    fn frame_id(&self) -> &str;
}

/// `builtin_interfaces/Time` (ROS 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

impl Time {
    pub fn from_ns(ns: i64) -> Self {
        Self {
            sec: ns.div_euclid(1_000_000_000) as i32,
            nanosec: ns.rem_euclid(1_000_000_000) as u32,
        }
    }
}

/// `std_msgs/Header` (ROS 2).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header2 {
    pub stamp: Time,
    pub frame_id: String,
}

impl Header for Header2 {
    fn stamp_ns(&self) -> i64 {
        i64::from(self.stamp.sec) * 1_000_000_000 + i64::from(self.stamp.nanosec)
    }
    fn frame_id(&self) -> &str {
        &self.frame_id
    }
}

/// `std_msgs/Header` (ROS 1): `uint32 seq`, `time stamp` (`uint32 secs, uint32 nsecs`),
/// `string frame_id`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header1 {
    pub seq: u32,
    pub secs: u32,
    pub nsecs: u32,
    pub frame_id: String,
}

impl Header for Header1 {
    fn stamp_ns(&self) -> i64 {
        i64::from(self.secs) * 1_000_000_000 + i64::from(self.nsecs)
    }
    fn frame_id(&self) -> &str {
        &self.frame_id
    }
}

/// `sensor_msgs/PointField`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    /// INT8 = 1, UINT8 = 2, INT16 = 3, UINT16 = 4, INT32 = 5, UINT32 = 6, FLOAT32 = 7,
    /// FLOAT64 = 8.
    pub datatype: u8,
    pub count: u32,
}

/// `sensor_msgs/PointCloud2`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointCloud2<H> {
    pub header: H,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    pub is_dense: bool,
}

/// `sensor_msgs/Image`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image<H> {
    pub header: H,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: u8,
    pub step: u32,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CompressedImage<H> {
    pub header: H,
    pub format: String,
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    pub x_offset: u32,
    pub y_offset: u32,
    pub height: u32,
    pub width: u32,
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo` (ROS 1 spells the matrices `D K R P`, ROS 2 `d k r p`; the
/// layout is the same).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo<H> {
    pub header: H,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    pub roi: RegionOfInterest,
}

/// `geometry_msgs/Point` and `geometry_msgs/Vector3` (the same three float64).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Default for Quaternion {
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/Pose` (`position`, `orientation`) and `geometry_msgs/Transform`
/// (`translation`, `rotation`): the same layout.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// A 6 x 6 row-major covariance (`float64[36]`), as six rows of six: serde's arrays stop
/// at 32 elements, and a fixed array is the same bytes either way on both wire formats.
pub type Covariance6 = [[f64; 6]; 6];

/// `geometry_msgs/PoseWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseWithCovariance {
    pub pose: Pose,
    pub covariance: Covariance6,
}

/// `geometry_msgs/Twist`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Twist {
    pub linear: Vector3,
    pub angular: Vector3,
}

/// `geometry_msgs/TwistWithCovariance`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct TwistWithCovariance {
    pub twist: Twist,
    pub covariance: Covariance6,
}

/// `nav_msgs/Odometry`: the pose of `child_frame_id` in `header.frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Odometry<H> {
    pub header: H,
    pub child_frame_id: String,
    pub pose: PoseWithCovariance,
    pub twist: TwistWithCovariance,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseStamped<H> {
    pub header: H,
    pub pose: Pose,
}

/// `geometry_msgs/PoseWithCovarianceStamped` (what AMCL and many localisers publish).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PoseWithCovarianceStamped<H> {
    pub header: H,
    pub pose: PoseWithCovariance,
}

/// `geometry_msgs/TransformStamped`: `child_frame_id`'s coordinates mapped into
/// `header.frame_id`'s.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TransformStamped<H> {
    pub header: H,
    pub child_frame_id: String,
    pub transform: Pose,
}

/// `tf2_msgs/TFMessage` (ROS 1's `tf/tfMessage` has the same layout).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TfMessage<H> {
    pub transforms: Vec<TransformStamped<H>>,
}

/// `sensor_msgs/NavSatStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct NavSatStatus {
    /// -1 no fix, 0 fix, 1 SBAS, 2 GBAS.
    pub status: i8,
    pub service: u16,
}

/// `sensor_msgs/NavSatFix`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NavSatFix<H> {
    pub header: H,
    pub status: NavSatStatus,
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
    pub position_covariance: [f64; 9],
    pub position_covariance_type: u8,
}

/// Only the header of a stamped message: every stamped ROS message starts with it, and
/// both wire formats let a reader stop after the fields it asked for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeaderOnly<H> {
    pub header: H,
}
