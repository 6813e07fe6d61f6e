//! Message bytes to the structs of [`crate::msg`]: CDR (ROS 2) through the `cdr` crate,
//! the ROS 1 serialisation through `serde_rosmsg`.

use crate::msg::{Header, Header1, Header2, HeaderOnly};
use serde::de::DeserializeOwned;
use std::path::Path;

/// One topic of a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topic {
    pub name: String,
    /// Normalised (`sensor_msgs/PointCloud2`).
    pub msg_type: String,
    pub count: u64,
    /// `None` for an encoding liploc cannot decode (named in [`Topic::encoding_name`]).
    pub encoding: Option<Encoding>,
    pub encoding_name: String,
}

/// One message as stored: its topic, the recorder's log time and the encoded bytes.
pub struct RawMessage<'a> {
    pub topic: &'a str,
    pub msg_type: &'a str,
    pub encoding: Encoding,
    pub log_time_ns: u64,
    pub data: &'a [u8],
    /// The file it came from (rosbag2 folders hold several).
    pub file: &'a Path,
}

/// How a recording encodes its messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// OMG CDR with its 4-byte encapsulation header (ROS 2, `message_encoding: cdr`).
    Cdr,
    /// ROS 1's serialisation (little-endian, unaligned, length-prefixed arrays).
    Ros1,
}

impl Encoding {
    /// The encoding an MCAP channel names, if liploc reads it.
    pub fn of_mcap(message_encoding: &str) -> Option<Self> {
        match message_encoding {
            "cdr" => Some(Encoding::Cdr),
            "ros1" => Some(Encoding::Ros1),
            _ => None,
        }
    }
}

/// A message type as one spelling: ROS 2 schemas name `sensor_msgs/msg/Image`, ROS 1
/// `sensor_msgs/Image`; ROS 1's tf messages are `tf/tfMessage`.
pub fn normalise_type(name: &str) -> String {
    match name.replacen("/msg/", "/", 1).as_str() {
        "tf/tfMessage" => "tf2_msgs/TFMessage".to_string(),
        other => other.to_string(),
    }
}

/// Bytes of `encoding` to `T`, or the reason they are not one. `T` is the message with
/// the header of that generation ([`Header2`] for CDR, [`Header1`] for ROS 1).
pub fn decode<T: DeserializeOwned>(encoding: Encoding, bytes: &[u8]) -> Result<T, String> {
    match encoding {
        Encoding::Cdr => {
            cdr::deserialize::<T>(bytes).map_err(|e| format!("not a CDR message of this type: {e}"))
        }
        Encoding::Ros1 => {
            let mut de = serde_rosmsg::de::Deserializer::new(
                std::io::Cursor::new(bytes),
                bytes.len() as u32,
            );
            T::deserialize(&mut de).map_err(|e| format!("not a ROS 1 message of this type: {e}"))
        }
    }
}

/// Decode a stamped message type `M<H>` whichever generation wrote it: `$m` is the
/// message's generic name, `$out` what both generations convert into.
#[macro_export]
macro_rules! decode_stamped {
    ($m:ident, $encoding:expr, $bytes:expr) => {
        match $encoding {
            $crate::wire::Encoding::Cdr => {
                $crate::wire::decode::<$m<$crate::msg::Header2>>($encoding, $bytes).map(Into::into)
            }
            $crate::wire::Encoding::Ros1 => {
                $crate::wire::decode::<$m<$crate::msg::Header1>>($encoding, $bytes).map(Into::into)
            }
        }
    };
}

/// The header stamp (ns) and frame of any stamped message, without decoding the rest.
pub fn header_of(encoding: Encoding, bytes: &[u8]) -> Result<(i64, String), String> {
    fn of<H: Header + DeserializeOwned>(e: Encoding, b: &[u8]) -> Result<(i64, String), String> {
        let h: HeaderOnly<H> = decode(e, b)?;
        Ok((h.header.stamp_ns(), h.header.frame_id().to_string()))
    }
    match encoding {
        Encoding::Cdr => of::<Header2>(encoding, bytes),
        Encoding::Ros1 => of::<Header1>(encoding, bytes),
    }
}

/// Serialise a message as a ROS 2 recorder stores it: CDR little-endian with its
/// encapsulation header.
pub fn to_cdr<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    cdr::serialize::<_, _, cdr::CdrLe>(msg, cdr::Infinite).expect("serialising to memory")
}

/// Serialise a message as ROS 1 does (no length prefix: a bag's message record carries
/// the length itself).
pub fn to_ros1<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    let mut v = serde_rosmsg::to_vec(msg).expect("serialising to memory");
    v.drain(..4);
    v
}
