//! Pose files: KITTI odometry (`poses/XX.txt`, 12 numbers a line, one line per frame),
//! KITTI-360 (`poses.txt`, frame number + 12 numbers), and KITTI raw OXTS records.

use liploc_core::{Error, Pose, Result};
use liploc_io::error::read_text;
use nalgebra::{Matrix3, Matrix4, Vector3};
use std::collections::BTreeMap;
use std::path::Path;

fn numbers(path: &Path, line_no: usize, line: &str) -> Result<Vec<f64>> {
    line.split_whitespace()
        .map(|t| {
            t.parse::<f64>().map_err(|_| {
                Error::invalid(path, format!("line {}: '{t}' is not a number", line_no + 1))
            })
        })
        .collect()
}

fn pose_from(path: &Path, line_no: usize, v: &[f64]) -> Result<Pose> {
    let rows: [f64; 12] = v.try_into().expect("caller checks length");
    if rows.iter().any(|x| !x.is_finite()) {
        return Err(Error::invalid(
            path,
            format!("line {}: non-finite pose", line_no + 1),
        ));
    }
    Ok(Pose::from_rows(rows))
}

/// KITTI odometry poses: exactly `expected_rows` lines of 12 numbers.
pub fn read_kitti_poses(path: &Path, expected_rows: usize) -> Result<Vec<Pose>> {
    let text = read_text(path)?;
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    if lines.len() != expected_rows {
        return Err(Error::invalid(
            path,
            format!(
                "{} pose rows, but the sequence has {expected_rows} frames",
                lines.len()
            ),
        ));
    }
    lines
        .iter()
        .enumerate()
        .map(|(i, line)| {
            let v = numbers(path, i, line)?;
            if v.len() != 12 {
                return Err(Error::invalid(
                    path,
                    format!(
                        "line {}: {} numbers, expected 12 (a 3x4 pose)",
                        i + 1,
                        v.len()
                    ),
                ));
            }
            pose_from(path, i, &v)
        })
        .collect()
}

/// KITTI-360 poses: lines of a frame number and 12 numbers; not every frame has one.
pub fn read_kitti360_poses(path: &Path) -> Result<BTreeMap<u64, Pose>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        let v = numbers(path, i, line)?;
        if v.len() != 13 {
            return Err(Error::invalid(
                path,
                format!(
                    "line {}: {} numbers, expected 13 (frame + 3x4 pose)",
                    i + 1,
                    v.len()
                ),
            ));
        }
        if v[0] < 0.0 || v[0].fract() != 0.0 {
            return Err(Error::invalid(
                path,
                format!("line {}: bad frame number {}", i + 1, v[0]),
            ));
        }
        out.insert(v[0] as u64, pose_from(path, i, &v[1..])?);
    }
    Ok(out)
}

/// The fields of one OXTS record liploc needs (degrees, metres, radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Oxts {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_m: f64,
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
}

/// One OXTS file: a single line of 30 numbers (KITTI raw `oxts/dataformat.txt`).
pub fn read_oxts(path: &Path) -> Result<Oxts> {
    let text = read_text(path)?;
    let line = text.lines().next().unwrap_or("");
    let v = numbers(path, 0, line)?;
    if v.len() != 30 {
        return Err(Error::invalid(
            path,
            format!("{} numbers, expected 30 OXTS fields", v.len()),
        ));
    }
    Ok(Oxts {
        lat_deg: v[0],
        lon_deg: v[1],
        alt_m: v[2],
        roll: v[3],
        pitch: v[4],
        yaw: v[5],
    })
}

const EARTH_RADIUS_M: f64 = 6378137.0;

/// OXTS records to poses as the KITTI devkit's `convertOxtsToPose`: Mercator projection
/// with the scale of the first record's latitude, rotation Rz(yaw) Ry(pitch) Rx(roll),
/// everything relative to the first record's pose.
pub fn oxts_to_poses(records: &[Oxts]) -> Vec<Pose> {
    let Some(first) = records.first() else {
        return Vec::new();
    };
    let scale = (first.lat_deg.to_radians()).cos();
    let absolute = |o: &Oxts| {
        let tx = scale * o.lon_deg.to_radians() * EARTH_RADIUS_M;
        let ty = scale
            * EARTH_RADIUS_M
            * ((90.0 + o.lat_deg) * std::f64::consts::PI / 360.0)
                .tan()
                .ln();
        let t = Vector3::new(tx, ty, o.alt_m);
        let (sr, cr) = o.roll.sin_cos();
        let (sp, cp) = o.pitch.sin_cos();
        let (sy, cy) = o.yaw.sin_cos();
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cr, -sr, 0.0, sr, cr);
        let ry = Matrix3::new(cp, 0.0, sp, 0.0, 1.0, 0.0, -sp, 0.0, cp);
        let rz = Matrix3::new(cy, -sy, 0.0, sy, cy, 0.0, 0.0, 0.0, 1.0);
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&(rz * ry * rx));
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
        Pose::from_matrix4(&m)
    };
    let first_inv = absolute(first).inverse();
    records
        .iter()
        .map(|o| first_inv.compose(&absolute(o)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_rows_are_checked() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("00.txt");
        std::fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 2\n").unwrap();
        let poses = read_kitti_poses(&p, 2).unwrap();
        assert_eq!(poses[1].translation(), [0.5, 0.0, 2.0]);
        let err = read_kitti_poses(&p, 3).err().unwrap().to_string();
        assert!(
            err.contains("2 pose rows") && err.contains("00.txt"),
            "{err}"
        );
        std::fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1\n").unwrap();
        let err = read_kitti_poses(&p, 2).err().unwrap().to_string();
        assert!(
            err.contains("line 2") && err.contains("11 numbers"),
            "{err}"
        );
    }

    #[test]
    fn oxts_mercator_by_hand() {
        // Two records 0.0001 deg of latitude apart at 49 deg north, heading east (yaw 0).
        let a = Oxts {
            lat_deg: 49.0,
            lon_deg: 8.0,
            alt_m: 100.0,
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.0,
        };
        let b = Oxts {
            lat_deg: 49.0001,
            lon_deg: 8.0,
            alt_m: 101.0,
            ..a
        };
        let poses = oxts_to_poses(&[a, b]);
        assert_eq!(poses[0].translation(), [0.0, 0.0, 0.0]);
        let t = poses[1].translation();
        // Mercator northing scaled by cos(lat0): d(northing) = s R dlat / cos(lat) = R dlat
        // to first order at lat0, so about 6378137 * 1e-4 * pi / 180 = 11.13 m.
        assert!(t[0].abs() < 1e-6, "{t:?}");
        assert!((t[1] - 11.132).abs() < 0.01, "{t:?}");
        assert!((t[2] - 1.0).abs() < 1e-9);
        // With a yaw of 90 deg (heading north) the same step is straight ahead (+x).
        let a2 = Oxts {
            yaw: std::f64::consts::FRAC_PI_2,
            ..a
        };
        let b2 = Oxts {
            yaw: std::f64::consts::FRAC_PI_2,
            ..b
        };
        let t = oxts_to_poses(&[a2, b2])[1].translation();
        assert!((t[0] - 11.132).abs() < 0.01 && t[1].abs() < 1e-6, "{t:?}");
    }
}
