//! The Foxglove SDK message types liploc writes (`foxglove.RawImage`,
//! `foxglove.PoseInFrame`), protobuf-encoded, with the schema (a serialized
//! `FileDescriptorSet`) that MCAP stores so the files open in Foxglove unchanged.
//! Field numbers and types follow the Foxglove SDK's `.proto` files.

use crate::images::{RangeImage, RgbImage};
use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

#[derive(Clone, PartialEq, prost::Message)]
pub struct Timestamp {
    #[prost(int64, tag = "1")]
    pub seconds: i64,
    #[prost(int32, tag = "2")]
    pub nanos: i32,
}

impl Timestamp {
    pub fn from_nanos(ns: u64) -> Self {
        Self {
            seconds: (ns / 1_000_000_000) as i64,
            nanos: (ns % 1_000_000_000) as i32,
        }
    }
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct RawImage {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "7")]
    pub frame_id: String,
    #[prost(fixed32, tag = "2")]
    pub width: u32,
    #[prost(fixed32, tag = "3")]
    pub height: u32,
    #[prost(string, tag = "4")]
    pub encoding: String,
    #[prost(fixed32, tag = "5")]
    pub step: u32,
    #[prost(bytes = "vec", tag = "6")]
    pub data: Vec<u8>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Vector3 {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct Quaternion {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
    #[prost(double, tag = "4")]
    pub w: f64,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct FoxglovePose {
    #[prost(message, optional, tag = "1")]
    pub position: Option<Vector3>,
    #[prost(message, optional, tag = "2")]
    pub orientation: Option<Quaternion>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct PosesInFrame {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "2")]
    pub frame_id: String,
    #[prost(message, repeated, tag = "3")]
    pub poses: Vec<FoxglovePose>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct PoseInFrame {
    #[prost(message, optional, tag = "1")]
    pub timestamp: Option<Timestamp>,
    #[prost(string, tag = "2")]
    pub frame_id: String,
    #[prost(message, optional, tag = "3")]
    pub pose: Option<FoxglovePose>,
}

/// A range image as a `32FC1` image message (metres, little-endian, 0 = no return).
pub fn range_image(img: &RangeImage, ts: u64, frame_id: &str) -> RawImage {
    let mut data = Vec::with_capacity(img.range_m.len() * 4);
    for v in &img.range_m {
        data.extend_from_slice(&v.to_le_bytes());
    }
    RawImage {
        timestamp: Some(Timestamp::from_nanos(ts)),
        frame_id: frame_id.into(),
        width: img.width,
        height: img.height,
        encoding: "32FC1".into(),
        step: img.width * 4,
        data,
    }
}

/// An `rgb8` image message.
pub fn rgb_image(img: &RgbImage, ts: u64, frame_id: &str) -> RawImage {
    RawImage {
        timestamp: Some(Timestamp::from_nanos(ts)),
        frame_id: frame_id.into(),
        width: img.width,
        height: img.height,
        encoding: "rgb8".into(),
        step: img.width * 3,
        data: img.data.clone(),
    }
}

/// A pose as Foxglove's `Pose` (position, orientation quaternion).
pub fn foxglove_pose(pose: &crate::pose::Pose) -> FoxglovePose {
    let [x, y, z] = pose.translation();
    let [qx, qy, qz, qw] = pose.quaternion_xyzw();
    FoxglovePose {
        position: Some(Vector3 { x, y, z }),
        orientation: Some(Quaternion {
            x: qx,
            y: qy,
            z: qz,
            w: qw,
        }),
    }
}

/// A pose message in the coordinate frame `frame_id`.
pub fn pose_in_frame(pose: &crate::pose::Pose, ts: u64, frame_id: &str) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(Timestamp::from_nanos(ts)),
        frame_id: frame_id.into(),
        pose: Some(foxglove_pose(pose)),
    }
}

fn field(name: &str, number: i32, ty: Type, type_name: Option<&str>) -> FieldDescriptorProto {
    FieldDescriptorProto {
        name: Some(name.into()),
        number: Some(number),
        label: Some(Label::Optional as i32),
        r#type: Some(ty as i32),
        type_name: type_name.map(|t| t.to_string()),
        json_name: Some(name.into()),
        ..Default::default()
    }
}

fn message(name: &str, fields: Vec<FieldDescriptorProto>) -> DescriptorProto {
    DescriptorProto {
        name: Some(name.into()),
        field: fields,
        ..Default::default()
    }
}

fn file(
    name: &str,
    package: &str,
    deps: &[&str],
    msgs: Vec<DescriptorProto>,
) -> FileDescriptorProto {
    FileDescriptorProto {
        name: Some(name.into()),
        package: Some(package.into()),
        dependency: deps.iter().map(|d| d.to_string()).collect(),
        message_type: msgs,
        syntax: Some("proto3".into()),
        ..Default::default()
    }
}

fn timestamp_file() -> FileDescriptorProto {
    file(
        "google/protobuf/timestamp.proto",
        "google.protobuf",
        &[],
        vec![message(
            "Timestamp",
            vec![
                field("seconds", 1, Type::Int64, None),
                field("nanos", 2, Type::Int32, None),
            ],
        )],
    )
}

/// Serialized `FileDescriptorSet` for `foxglove.RawImage`.
/// The Foxglove message types liploc writes, each with its protobuf schema.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Schema {
    RawImage,
    PoseInFrame,
    PosesInFrame,
}

impl Schema {
    pub fn name(self) -> &'static str {
        match self {
            Schema::RawImage => "foxglove.RawImage",
            Schema::PoseInFrame => "foxglove.PoseInFrame",
            Schema::PosesInFrame => "foxglove.PosesInFrame",
        }
    }
    /// The serialised `FileDescriptorSet` MCAP carries for the `protobuf` encoding.
    pub fn descriptor(self) -> Vec<u8> {
        match self {
            Schema::RawImage => raw_image_schema(),
            Schema::PoseInFrame => pose_in_frame_schema(),
            Schema::PosesInFrame => poses_in_frame_schema(),
        }
    }
}

pub fn raw_image_schema() -> Vec<u8> {
    let raw = file(
        "foxglove/RawImage.proto",
        "foxglove",
        &["google/protobuf/timestamp.proto"],
        vec![message(
            "RawImage",
            vec![
                field(
                    "timestamp",
                    1,
                    Type::Message,
                    Some(".google.protobuf.Timestamp"),
                ),
                field("frame_id", 7, Type::String, None),
                field("width", 2, Type::Fixed32, None),
                field("height", 3, Type::Fixed32, None),
                field("encoding", 4, Type::String, None),
                field("step", 5, Type::Fixed32, None),
                field("data", 6, Type::Bytes, None),
            ],
        )],
    );
    FileDescriptorSet {
        file: vec![timestamp_file(), raw],
    }
    .encode_to_vec()
}

/// `foxglove.Pose` and the files it needs.
fn pose_files() -> Vec<FileDescriptorProto> {
    let vector3 = file(
        "foxglove/Vector3.proto",
        "foxglove",
        &[],
        vec![message(
            "Vector3",
            vec![
                field("x", 1, Type::Double, None),
                field("y", 2, Type::Double, None),
                field("z", 3, Type::Double, None),
            ],
        )],
    );
    let quaternion = file(
        "foxglove/Quaternion.proto",
        "foxglove",
        &[],
        vec![message(
            "Quaternion",
            vec![
                field("x", 1, Type::Double, None),
                field("y", 2, Type::Double, None),
                field("z", 3, Type::Double, None),
                field("w", 4, Type::Double, None),
            ],
        )],
    );
    let pose = file(
        "foxglove/Pose.proto",
        "foxglove",
        &["foxglove/Quaternion.proto", "foxglove/Vector3.proto"],
        vec![message(
            "Pose",
            vec![
                field("position", 1, Type::Message, Some(".foxglove.Vector3")),
                field(
                    "orientation",
                    2,
                    Type::Message,
                    Some(".foxglove.Quaternion"),
                ),
            ],
        )],
    );
    vec![timestamp_file(), vector3, quaternion, pose]
}

/// Serialized `FileDescriptorSet` for `foxglove.PoseInFrame` and its dependencies.
pub fn pose_in_frame_schema() -> Vec<u8> {
    let pose_in_frame = file(
        "foxglove/PoseInFrame.proto",
        "foxglove",
        &["foxglove/Pose.proto", "google/protobuf/timestamp.proto"],
        vec![message(
            "PoseInFrame",
            vec![
                field(
                    "timestamp",
                    1,
                    Type::Message,
                    Some(".google.protobuf.Timestamp"),
                ),
                field("frame_id", 2, Type::String, None),
                field("pose", 3, Type::Message, Some(".foxglove.Pose")),
            ],
        )],
    );
    let mut files = pose_files();
    files.push(pose_in_frame);
    FileDescriptorSet { file: files }.encode_to_vec()
}

/// Serialized `FileDescriptorSet` for `foxglove.PosesInFrame` (an array of poses, e.g.
/// the poses of a map) and its dependencies.
pub fn poses_in_frame_schema() -> Vec<u8> {
    let mut poses = field("poses", 3, Type::Message, Some(".foxglove.Pose"));
    poses.label = Some(Label::Repeated as i32);
    let poses_in_frame = file(
        "foxglove/PosesInFrame.proto",
        "foxglove",
        &["foxglove/Pose.proto", "google/protobuf/timestamp.proto"],
        vec![message(
            "PosesInFrame",
            vec![
                field(
                    "timestamp",
                    1,
                    Type::Message,
                    Some(".google.protobuf.Timestamp"),
                ),
                field("frame_id", 2, Type::String, None),
                poses,
            ],
        )],
    );
    let mut files = pose_files();
    files.push(poses_in_frame);
    FileDescriptorSet { file: files }.encode_to_vec()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schemas_decode_and_name_the_messages() {
        let set = FileDescriptorSet::decode(raw_image_schema().as_slice()).unwrap();
        let raw = set
            .file
            .iter()
            .find(|f| f.name() == "foxglove/RawImage.proto")
            .unwrap();
        let fields: Vec<_> = raw.message_type[0]
            .field
            .iter()
            .map(|f| (f.name().to_string(), f.number()))
            .collect();
        assert!(fields.contains(&("data".to_string(), 6)));
        assert!(fields.contains(&("frame_id".to_string(), 7)));
        let set = FileDescriptorSet::decode(pose_in_frame_schema().as_slice()).unwrap();
        assert_eq!(set.file.len(), 5);
        let set = FileDescriptorSet::decode(poses_in_frame_schema().as_slice()).unwrap();
        let poses = &set.file[4].message_type[0];
        assert_eq!(poses.name(), "PosesInFrame");
        assert_eq!(poses.field[2].label(), Label::Repeated);
    }

    #[test]
    fn raw_image_wire_format_uses_fixed32_width() {
        let m = RawImage {
            width: 3,
            ..Default::default()
        };
        // tag 2, wire type 5 (fixed32) = 0x15, then 4 little-endian bytes.
        assert_eq!(m.encode_to_vec(), vec![0x15, 3, 0, 0, 0]);
    }
}
