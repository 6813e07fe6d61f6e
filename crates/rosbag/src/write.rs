//! Writing a ROS 2 bag in MCAP storage, as rosbag2's MCAP plugin does: profile `ros2`,
//! schemas in `ros2msg` encoding (the definition with its dependencies after `=====`
//! lines), messages in CDR. liploc-synth writes its drives this way, and the tests.

use crate::wire::to_cdr;
use liploc_core::{Error, Result};
use liploc_io::atomic::AtomicFile;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const HEADER: &str = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n";
const TIME: &str = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const SEP: &str =
    "================================================================================\n";

fn with_deps(main: &str, deps: &[&str]) -> String {
    let mut s = main.to_string();
    for d in deps {
        s += SEP;
        s += d;
    }
    s
}

/// The `ros2msg` definition of a message type liploc writes.
pub fn definition(msg_type: &str) -> Option<String> {
    let point_field = "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\nuint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\nuint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n";
    let point = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n";
    let vector3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n";
    let quaternion =
        "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n";
    let pose = "MSG: geometry_msgs/Pose\nPoint position\nQuaternion orientation\n";
    let transform = "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n";
    let roi = "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";
    Some(match msg_type {
        "sensor_msgs/msg/PointCloud2" => with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\nbool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\nbool is_dense\n",
            &[HEADER, TIME, point_field],
        ),
        "sensor_msgs/msg/Image" => with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
            &[HEADER, TIME],
        ),
        "sensor_msgs/msg/CompressedImage" => with_deps(
            "std_msgs/Header header\nstring format\nuint8[] data\n",
            &[HEADER, TIME],
        ),
        "sensor_msgs/msg/CameraInfo" => with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n",
            &[HEADER, TIME, roi],
        ),
        "nav_msgs/msg/Odometry" => with_deps(
            "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n",
            &[
                HEADER,
                TIME,
                "MSG: geometry_msgs/PoseWithCovariance\nPose pose\nfloat64[36] covariance\n",
                pose,
                point,
                quaternion,
                "MSG: geometry_msgs/TwistWithCovariance\nTwist twist\nfloat64[36] covariance\n",
                "MSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n",
                vector3,
            ],
        ),
        "tf2_msgs/msg/TFMessage" => with_deps(
            "geometry_msgs/TransformStamped[] transforms\n",
            &[
                "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\nTransform transform\n",
                HEADER,
                TIME,
                transform,
                vector3,
                quaternion,
            ],
        ),
        "geometry_msgs/msg/PoseStamped" => with_deps(
            "std_msgs/Header header\nPose pose\n",
            &[HEADER, TIME, pose, point, quaternion],
        ),
        "sensor_msgs/msg/NavSatFix" => with_deps(
            "std_msgs/Header header\nNavSatStatus status\nfloat64 latitude\nfloat64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\nuint8 position_covariance_type\n",
            &[
                HEADER,
                TIME,
                "MSG: sensor_msgs/NavSatStatus\nint8 status\nuint16 service\n",
            ],
        ),
        _ => return None,
    })
}

/// A ROS 2 bag being written (one `.mcap` file), renamed into place by
/// [`BagWriter::finish`].
pub struct BagWriter {
    mcap: mcap::Writer<AtomicFile>,
    path: PathBuf,
    channels: BTreeMap<String, u16>,
    sequence: u32,
}

fn err(path: &Path, e: mcap::McapError) -> Error {
    crate::recording::mcap_error(path, e)
}

impl BagWriter {
    pub fn create(path: &Path) -> Result<Self> {
        Self::create_with(path, true)
    }

    /// A bag without a summary section (no statistics, indexes or summary offsets), as a
    /// writer that streams to a pipe leaves it: readers must find everything by reading.
    pub fn create_without_summary(path: &Path) -> Result<Self> {
        Self::create_with(path, false)
    }

    fn create_with(path: &Path, summary: bool) -> Result<Self> {
        let file = AtomicFile::create(path)?;
        let mcap = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("ros2")
            .library(format!("liploc-rosbag {}", env!("CARGO_PKG_VERSION")))
            .emit_summary_records(summary)
            .emit_summary_offsets(summary)
            .emit_statistics(summary)
            .emit_chunk_indexes(summary)
            .emit_message_indexes(summary)
            .create(file)
            .map_err(|e| err(path, e))?;
        Ok(Self {
            mcap,
            path: path.to_path_buf(),
            channels: BTreeMap::new(),
            sequence: 0,
        })
    }

    /// Declare `topic` of ROS 2 type `msg_type` (`sensor_msgs/msg/Image`).
    pub fn topic(&mut self, topic: &str, msg_type: &str) -> Result<()> {
        let def = definition(msg_type)
            .ok_or_else(|| Error::Usage(format!("no definition of {msg_type} to write")))?;
        let schema = self
            .mcap
            .add_schema(msg_type, "ros2msg", def.as_bytes())
            .map_err(|e| err(&self.path, e))?;
        // rosbag2 records the QoS a topic was recorded with; readers do not need it.
        let id = self
            .mcap
            .add_channel(schema, topic, "cdr", &BTreeMap::new())
            .map_err(|e| err(&self.path, e))?;
        self.channels.insert(topic.to_string(), id);
        Ok(())
    }

    /// Write one message, received at `log_time_ns`.
    pub fn write<T: Serialize>(&mut self, topic: &str, log_time_ns: u64, msg: &T) -> Result<()> {
        self.write_raw(topic, log_time_ns, &to_cdr(msg))
    }

    /// Write one message already in CDR.
    pub fn write_raw(&mut self, topic: &str, log_time_ns: u64, cdr: &[u8]) -> Result<()> {
        let channel = *self
            .channels
            .get(topic)
            .ok_or_else(|| Error::Usage(format!("topic {topic} was not declared")))?;
        self.sequence += 1;
        self.mcap
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: self.sequence,
                    log_time: log_time_ns,
                    publish_time: log_time_ns,
                },
                cdr,
            )
            .map_err(|e| err(&self.path, e))
    }

    pub fn finish(mut self) -> Result<()> {
        self.mcap.finish().map_err(|e| err(&self.path, e))?;
        self.mcap.into_inner().commit()
    }
}
