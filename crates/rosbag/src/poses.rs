//! Poses from a recording: `nav_msgs/Odometry`, `geometry_msgs/PoseStamped` (and
//! `PoseWithCovarianceStamped`), the `/tf` tree to a fixed frame, or
//! `sensor_msgs/NavSatFix` to a local east-north-up frame; interpolated at a scan's stamp
//! (position linear, rotation slerp, as tf2 interpolates).

use crate::msg::{self, Header, Header1, Header2};
use crate::wire::{decode, Encoding};
use liploc_core::Pose;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::de::DeserializeOwned;
use std::collections::BTreeMap;

pub const ODOMETRY: &str = "nav_msgs/Odometry";
pub const POSE_STAMPED: &str = "geometry_msgs/PoseStamped";
pub const POSE_WITH_COVARIANCE_STAMPED: &str = "geometry_msgs/PoseWithCovarianceStamped";
pub const TF_MESSAGE: &str = "tf2_msgs/TFMessage";
pub const NAV_SAT_FIX: &str = "sensor_msgs/NavSatFix";
/// The types a `--pose-topic` may have.
pub const POSE_TYPES: [&str; 5] = [
    ODOMETRY,
    POSE_STAMPED,
    POSE_WITH_COVARIANCE_STAMPED,
    TF_MESSAGE,
    NAV_SAT_FIX,
];

fn isometry(p: &msg::Pose) -> Isometry3<f64> {
    let q = &p.orientation;
    Isometry3::from_parts(
        Translation3::new(p.position.x, p.position.y, p.position.z),
        UnitQuaternion::from_quaternion(Quaternion::new(q.w, q.x, q.y, q.z)),
    )
}

pub fn to_pose(iso: &Isometry3<f64>) -> Pose {
    Pose::from_matrix4(&iso.to_homogeneous())
}

/// One stamped pose of `child` in `parent`.
#[derive(Debug, Clone, PartialEq)]
pub struct Stamped {
    pub stamp_ns: i64,
    pub parent: String,
    pub child: String,
    pub pose: Isometry3<f64>,
}

/// A GNSS fix.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fix {
    pub stamp_ns: i64,
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_m: f64,
    /// `NavSatStatus.status` >= 0.
    pub has_fix: bool,
}

/// A pose message of one of [`POSE_TYPES`], decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseMessage {
    Poses(Vec<Stamped>),
    Fix(Fix),
}

fn stamped<H: Header>(header: &H, child: &str, pose: &msg::Pose) -> Stamped {
    Stamped {
        stamp_ns: header.stamp_ns(),
        parent: header.frame_id().to_string(),
        child: child.to_string(),
        pose: isometry(pose),
    }
}

pub fn decode_pose(
    msg_type: &str,
    encoding: Encoding,
    bytes: &[u8],
) -> Result<PoseMessage, String> {
    match encoding {
        Encoding::Cdr => decode_pose_as::<Header2>(msg_type, encoding, bytes),
        Encoding::Ros1 => decode_pose_as::<Header1>(msg_type, encoding, bytes),
    }
}

fn decode_pose_as<H: Header + DeserializeOwned>(
    msg_type: &str,
    e: Encoding,
    bytes: &[u8],
) -> Result<PoseMessage, String> {
    Ok(match msg_type {
        ODOMETRY => {
            let m: msg::Odometry<H> = decode(e, bytes)?;
            PoseMessage::Poses(vec![stamped(&m.header, &m.child_frame_id, &m.pose.pose)])
        }
        POSE_STAMPED => {
            let m: msg::PoseStamped<H> = decode(e, bytes)?;
            PoseMessage::Poses(vec![stamped(&m.header, "", &m.pose)])
        }
        POSE_WITH_COVARIANCE_STAMPED => {
            let m: msg::PoseWithCovarianceStamped<H> = decode(e, bytes)?;
            PoseMessage::Poses(vec![stamped(&m.header, "", &m.pose.pose)])
        }
        TF_MESSAGE => {
            let m: msg::TfMessage<H> = decode(e, bytes)?;
            PoseMessage::Poses(
                m.transforms
                    .iter()
                    .map(|t| stamped(&t.header, &t.child_frame_id, &t.transform))
                    .collect(),
            )
        }
        NAV_SAT_FIX => {
            let m: msg::NavSatFix<H> = decode(e, bytes)?;
            PoseMessage::Fix(Fix {
                stamp_ns: m.header.stamp_ns(),
                latitude_deg: m.latitude,
                longitude_deg: m.longitude,
                altitude_m: m.altitude,
                has_fix: m.status.status >= 0,
            })
        }
        other => {
            return Err(format!(
                "{other} is not a pose type ({})",
                POSE_TYPES.join(", ")
            ))
        }
    })
}

/// Poses of one frame at increasing stamps, interpolated between them.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Track {
    stamps: Vec<i64>,
    poses: Vec<Isometry3<f64>>,
}

impl Track {
    /// Add a pose. A stamp before the last one is a clock that jumps backwards: the
    /// stamp of the last pose is returned as the error. An equal stamp replaces it.
    pub fn push(&mut self, stamp_ns: i64, pose: Isometry3<f64>) -> Result<(), i64> {
        match self.stamps.last() {
            Some(&last) if stamp_ns < last => return Err(last),
            Some(&last) if stamp_ns == last => {
                *self.poses.last_mut().expect("parallel") = pose;
                return Ok(());
            }
            _ => {}
        }
        self.stamps.push(stamp_ns);
        self.poses.push(pose);
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// The time span covered, first and last stamp.
    pub fn span(&self) -> Option<(i64, i64)> {
        Some((*self.stamps.first()?, *self.stamps.last()?))
    }

    /// The pose at `t`: `None` outside the track's span.
    pub fn at(&self, t: i64) -> Option<Isometry3<f64>> {
        let i = self.stamps.partition_point(|&s| s < t);
        if i == self.stamps.len() {
            return None;
        }
        if self.stamps[i] == t {
            return Some(self.poses[i]);
        }
        if i == 0 {
            return None;
        }
        let (t0, t1) = (self.stamps[i - 1], self.stamps[i]);
        let s = (t - t0) as f64 / (t1 - t0) as f64;
        let (a, b) = (&self.poses[i - 1], &self.poses[i]);
        let translation = a.translation.vector.lerp(&b.translation.vector, s);
        // slerp takes the shorter arc, as tf2's does.
        let rotation = a.rotation.slerp(&b.rotation, s);
        Some(Isometry3::from_parts(translation.into(), rotation))
    }
}

/// The transform tree of `/tf` and `/tf_static`: each frame's parent, with a track of
/// the transforms (or one static transform).
#[derive(Debug, Clone, Default)]
pub struct TfTree {
    edges: BTreeMap<String, (String, Edge)>,
}

#[derive(Debug, Clone)]
enum Edge {
    Static(Isometry3<f64>),
    Moving(Track),
}

impl TfTree {
    /// Add one transform (`child` in `parent`). `Err` names a clock that went back.
    pub fn add(&mut self, t: &Stamped, is_static: bool) -> Result<(), String> {
        let parent = t.parent.trim_start_matches('/').to_string();
        let child = t.child.trim_start_matches('/').to_string();
        let entry = self
            .edges
            .entry(child.clone())
            .or_insert_with(|| (parent.clone(), Edge::Moving(Track::default())));
        if entry.0 != parent {
            return Err(format!(
                "frame {child} has two parents, {} and {parent}",
                entry.0
            ));
        }
        match (&mut entry.1, is_static) {
            (e, true) => *e = Edge::Static(t.pose),
            (Edge::Moving(track), false) => track.push(t.stamp_ns, t.pose).map_err(|last| {
                format!(
                    "transform {parent} -> {child} at {} s is earlier than the one before it ({} s): the clock jumps backwards",
                    seconds(t.stamp_ns),
                    seconds(last)
                )
            })?,
            // A static transform stays static: tf2 does the same.
            (Edge::Static(_), false) => {}
        }
        Ok(())
    }

    /// Add the edges of `statics` this tree lacks (`/tf_static` beside `/tf`).
    pub fn merge_static(&mut self, statics: &TfTree) {
        for (child, edge) in &statics.edges {
            self.edges
                .entry(child.clone())
                .or_insert_with(|| edge.clone());
        }
    }

    /// The top of the tree above `frame`: the fixed frame when none is named.
    pub fn root_of(&self, frame: &str) -> Option<String> {
        let frame = frame.trim_start_matches('/');
        if !self.frames().iter().any(|f| f == frame) {
            return None;
        }
        let mut at = frame;
        for _ in 0..=self.edges.len() {
            match self.edges.get(at) {
                Some((parent, _)) => at = parent,
                None => return Some(at.to_string()),
            }
        }
        None
    }

    /// Every frame the tree names.
    pub fn frames(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .edges
            .iter()
            .flat_map(|(c, (p, _))| [c.clone(), p.clone()])
            .collect();
        v.sort();
        v.dedup();
        v
    }

    /// The chain of frames from `frame` up to `root`, or why there is none.
    fn chain(&self, root: &str, frame: &str) -> Result<Vec<&str>, String> {
        let mut chain: Vec<&str> = vec![];
        let mut at = frame;
        while at != root {
            match self.edges.get_key_value(at) {
                Some((child, (parent, _))) => {
                    chain.push(child);
                    at = parent;
                    if chain.len() > self.edges.len() {
                        return Err(format!("the tf tree has a loop through {frame}"));
                    }
                }
                None => {
                    return Err(format!(
                        "the tf tree has no path from {frame} to {root} (frames: {})",
                        self.frames().join(", ")
                    ))
                }
            }
        }
        Ok(chain)
    }

    /// Whether every edge from `frame` up to `root` is static.
    pub fn is_static_path(&self, root: &str, frame: &str) -> Result<bool, String> {
        Ok(self
            .chain(root, frame)?
            .iter()
            .all(|c| matches!(self.edges[*c].1, Edge::Static(_))))
    }

    /// `frame` in `root` at `t`; `Ok(None)` where a moving edge does not cover `t`.
    pub fn lookup(
        &self,
        root: &str,
        frame: &str,
        t: i64,
    ) -> Result<Option<Isometry3<f64>>, String> {
        let (root, frame) = (root.trim_start_matches('/'), frame.trim_start_matches('/'));
        let mut pose = Isometry3::identity();
        for child in self.chain(root, frame)? {
            let edge = match &self.edges[child].1 {
                Edge::Static(p) => *p,
                Edge::Moving(track) => match track.at(t) {
                    Some(p) => p,
                    None => return Ok(None),
                },
            };
            pose = edge * pose;
        }
        Ok(Some(pose))
    }
}

/// WGS-84 geodetic coordinates to a local east-north-up frame at the first fix.
#[derive(Debug, Clone, Copy)]
pub struct Enu {
    origin_ecef: Vector3<f64>,
    lat: f64,
    lon: f64,
    alt: f64,
}

fn ecef(lat_deg: f64, lon_deg: f64, alt: f64) -> Vector3<f64> {
    const A: f64 = 6_378_137.0;
    const F: f64 = 1.0 / 298.257_223_563;
    let e2 = F * (2.0 - F);
    let (lat, lon) = (lat_deg.to_radians(), lon_deg.to_radians());
    let n = A / (1.0 - e2 * lat.sin().powi(2)).sqrt();
    Vector3::new(
        (n + alt) * lat.cos() * lon.cos(),
        (n + alt) * lat.cos() * lon.sin(),
        (n * (1.0 - e2) + alt) * lat.sin(),
    )
}

impl Enu {
    pub fn at(fix: &Fix) -> Self {
        Self {
            origin_ecef: ecef(fix.latitude_deg, fix.longitude_deg, fix.altitude_m),
            lat: fix.latitude_deg.to_radians(),
            lon: fix.longitude_deg.to_radians(),
            alt: fix.altitude_m,
        }
    }

    /// The origin: latitude and longitude in degrees, altitude in metres.
    pub fn origin(&self) -> [f64; 3] {
        [self.lat.to_degrees(), self.lon.to_degrees(), self.alt]
    }

    /// East, north, up metres of a fix from the origin.
    pub fn position(&self, fix: &Fix) -> Vector3<f64> {
        let d = ecef(fix.latitude_deg, fix.longitude_deg, fix.altitude_m) - self.origin_ecef;
        let (sl, cl, so, co) = (
            self.lat.sin(),
            self.lat.cos(),
            self.lon.sin(),
            self.lon.cos(),
        );
        Vector3::new(
            -so * d.x + co * d.y,
            -sl * co * d.x - sl * so * d.y + cl * d.z,
            cl * co * d.x + cl * so * d.y + sl * d.z,
        )
    }
}

pub fn seconds(ns: i64) -> String {
    format!("{:.9}", ns as f64 * 1e-9)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iso(t: [f64; 3], yaw: f64) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(t[0], t[1], t[2]),
            UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
        )
    }

    #[test]
    fn track_interpolates_linearly_and_by_slerp() {
        let mut track = Track::default();
        track.push(1_000, iso([0.0, 0.0, 0.0], 0.0)).unwrap();
        track.push(3_000, iso([2.0, -4.0, 1.0], 1.0)).unwrap();
        let mid = track.at(1_500).unwrap();
        assert!((mid.translation.vector - Vector3::new(0.5, -1.0, 0.25)).norm() < 1e-12);
        // A quarter of the way round a 1 rad yaw is 0.25 rad about z.
        assert!((mid.rotation.angle() - 0.25).abs() < 1e-12);
        assert!((mid.rotation.axis().unwrap().z - 1.0).abs() < 1e-12);
        assert_eq!(track.at(3_000), Some(iso([2.0, -4.0, 1.0], 1.0)));
        assert_eq!(track.at(999), None);
        assert_eq!(track.at(3_001), None);
        assert_eq!(track.push(2_000, iso([0.0; 3], 0.0)), Err(3_000));
    }

    #[test]
    fn tf_chain_composes_parent_from_child() {
        let mut tree = TfTree::default();
        let s = |parent: &str, child: &str, t: i64, pose| Stamped {
            stamp_ns: t,
            parent: parent.into(),
            child: child.into(),
            pose,
        };
        // base_link moves 10 m along x in map between t = 0 and t = 10; the LiDAR sits
        // 1 m forward of base_link, turned by 90 degrees.
        tree.add(&s("map", "base_link", 0, iso([0.0; 3], 0.0)), false)
            .unwrap();
        tree.add(
            &s("map", "base_link", 10, iso([10.0, 0.0, 0.0], 0.0)),
            false,
        )
        .unwrap();
        let lidar = iso([1.0, 0.0, 0.0], std::f64::consts::FRAC_PI_2);
        tree.add(&s("base_link", "/lidar", 0, lidar), true).unwrap();
        let p = tree.lookup("map", "lidar", 5).unwrap().unwrap();
        // The LiDAR's x axis points along the map's y; its origin is at x = 6.
        let x_axis = p.rotation * Vector3::x();
        assert!((p.translation.vector - Vector3::new(6.0, 0.0, 0.0)).norm() < 1e-12);
        assert!((x_axis - Vector3::y()).norm() < 1e-12);
        assert_eq!(tree.lookup("map", "lidar", 11).unwrap(), None);
        let err = tree.lookup("odom", "lidar", 5).unwrap_err();
        assert!(
            err.contains("lidar") && err.contains("odom") && err.contains("base_link, lidar, map"),
            "{err}"
        );
    }

    #[test]
    fn enu_of_known_offsets() {
        let fix = |lat: f64, lon: f64, alt: f64| Fix {
            stamp_ns: 0,
            latitude_deg: lat,
            longitude_deg: lon,
            altitude_m: alt,
            has_fix: true,
        };
        let origin = fix(49.0, 8.4, 110.0);
        let enu = Enu::at(&origin);
        // 0.001 degree of latitude at 49 N is 111.21 m of meridian arc (WGS-84: M =
        // a (1 - e^2) / (1 - e^2 sin^2 phi)^1.5 = 6 371 849 m; M x 1e-3 x pi / 180).
        let north = enu.position(&fix(49.001, 8.4, 110.0));
        assert!((north.y - 111.210).abs() < 0.01, "{north}");
        assert!(north.x.abs() < 1e-6 && north.z.abs() < 0.01, "{north}");
        // 0.001 degree of longitude: N cos(phi) x 1e-3 x pi / 180 = 73.17 m.
        let east = enu.position(&fix(49.0, 8.401, 110.0));
        assert!((east.x - 73.172).abs() < 0.01, "{east}");
        let up = enu.position(&fix(49.0, 8.4, 115.0));
        assert!((up.z - 5.0).abs() < 1e-6 && up.x.abs() < 1e-6, "{up}");
    }
}

#[cfg(test)]
mod wire_tests {
    use super::*;

    /// A `geometry_msgs/PoseStamped` laid out byte by byte as the CDR specification (XCDR1)
    /// and the message definition give it: the 4-byte encapsulation (CDR little-endian),
    /// `int32 sec`, `uint32 nanosec`, `string frame_id` (uint32 length with its NUL, the
    /// bytes, the NUL), padding to the next 8-byte boundary (counted from after the
    /// encapsulation), then seven float64.
    #[test]
    fn pose_stamped_from_bytes_built_by_hand() {
        let mut b = vec![0x00, 0x01, 0x00, 0x00];
        b.extend(1_650_000_000i32.to_le_bytes());
        b.extend(250_000_000u32.to_le_bytes());
        b.extend(4u32.to_le_bytes());
        b.extend(b"map\0");
        // 16 bytes so far after the encapsulation: already 8-aligned, no padding.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        for v in [1.5f64, -2.0, 0.25, 0.0, 0.0, h, h] {
            b.extend(v.to_le_bytes());
        }
        let PoseMessage::Poses(p) = decode_pose(POSE_STAMPED, Encoding::Cdr, &b).unwrap() else {
            panic!("a pose")
        };
        assert_eq!(p[0].stamp_ns, 1_650_000_000_250_000_000);
        assert_eq!(p[0].parent, "map");
        assert_eq!(p[0].pose.translation.vector, Vector3::new(1.5, -2.0, 0.25));
        assert!((p[0].pose.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // frame_id "odom" (5 bytes with its NUL) ends at 17: 7 bytes of padding to 24.
        let mut b = vec![0x00, 0x01, 0x00, 0x00];
        b.extend(0i32.to_le_bytes());
        b.extend(0u32.to_le_bytes());
        b.extend(5u32.to_le_bytes());
        b.extend(b"odom\0");
        b.extend([0u8; 7]);
        for v in [3.0f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
            b.extend(v.to_le_bytes());
        }
        let PoseMessage::Poses(p) = decode_pose(POSE_STAMPED, Encoding::Cdr, &b).unwrap() else {
            panic!("a pose")
        };
        assert_eq!(
            (p[0].parent.as_str(), p[0].pose.translation.x),
            ("odom", 3.0)
        );
        // The same message in ROS 1's serialisation: seq, secs, nsecs, the string
        // without NUL, no padding.
        let mut r = 7u32.to_le_bytes().to_vec();
        r.extend(0u32.to_le_bytes());
        r.extend(0u32.to_le_bytes());
        r.extend(4u32.to_le_bytes());
        r.extend(b"odom");
        for v in [3.0f64, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] {
            r.extend(v.to_le_bytes());
        }
        let PoseMessage::Poses(q) = decode_pose(POSE_STAMPED, Encoding::Ros1, &r).unwrap() else {
            panic!("a pose")
        };
        assert_eq!(q[0], p[0]);
    }
}
