//! Message bytes to the structs of [`crate::msg`]: CDR (ROS 2) through the `cdr` crate.

use crate::msg::{Header, Header2};
use serde::de::DeserializeOwned;

/// How a recording encodes its messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// OMG CDR with its 4-byte encapsulation header (ROS 2, `message_encoding: cdr`).
    Cdr,
}

impl Encoding {
    /// The encoding an MCAP channel names, if liploc reads it.
    pub fn of_mcap(message_encoding: &str) -> Option<Self> {
        (message_encoding == "cdr").then_some(Encoding::Cdr)
    }
}

/// A message type as one spelling: ROS 2 schemas name `sensor_msgs/msg/Image`, ROS 1
/// `sensor_msgs/Image`.
pub fn normalise_type(name: &str) -> String {
    name.replacen("/msg/", "/", 1)
}

/// CDR bytes to `T`, or the reason they are not one.
pub fn cdr<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    cdr::deserialize::<T>(bytes).map_err(|e| format!("not a CDR message of this type: {e}"))
}

/// The header stamp (ns) and frame of any stamped message, without decoding the rest.
pub fn header_of(encoding: Encoding, bytes: &[u8]) -> Result<(i64, String), String> {
    match encoding {
        Encoding::Cdr => {
            let h: crate::msg::HeaderOnly<Header2> = cdr(bytes)?;
            Ok((h.header.stamp_ns(), h.header.frame_id))
        }
    }
}

/// Serialise a message as a ROS 2 recorder stores it: CDR little-endian with its
/// encapsulation header.
pub fn to_cdr<T: serde::Serialize>(msg: &T) -> Vec<u8> {
    cdr::serialize::<_, _, cdr::CdrLe>(msg, cdr::Infinite).expect("serialising to memory")
}
