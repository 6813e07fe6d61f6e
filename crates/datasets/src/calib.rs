//! KITTI calibration files: `key: n n n ...` lines (`calib.txt`, `calib_velo_to_cam.txt`,
//! `calib_cam_to_cam.txt`, KITTI-360's `perspective.txt` and `calib_cam_to_velo.txt`).

use liploc_core::{Error, Result};
use liploc_io::error::read_text;
use nalgebra::{Matrix3x4, Matrix4};
use std::collections::BTreeMap;
use std::path::Path;

/// Numeric entries of a `key: values` file; non-numeric entries (`calib_time`) are skipped.
pub fn read_key_values(path: &Path) -> Result<BTreeMap<String, Vec<f64>>> {
    let text = read_text(path)?;
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let Some((key, values)) = line.split_once(':') else {
            continue;
        };
        let parsed: std::result::Result<Vec<f64>, _> =
            values.split_whitespace().map(str::parse::<f64>).collect();
        if let Ok(v) = parsed {
            if !v.is_empty() {
                out.insert(key.trim().to_string(), v);
            }
        }
    }
    Ok(out)
}

/// Refuse a calibration file with a non-number where numbers belong: every `key: values`
/// line (but `calib_time`) and every line without a key holds numbers only.
pub fn check_numeric(path: &Path) -> Result<()> {
    let text = read_text(path)?;
    for (i, line) in text.lines().enumerate() {
        let (key, values) = match line.split_once(':') {
            Some((k, v)) => (k.trim(), v),
            None => ("", line),
        };
        if key == "calib_time" {
            continue;
        }
        if let Some(bad) = values
            .split_whitespace()
            .find(|v| v.parse::<f64>().is_err())
        {
            let what = if key.is_empty() {
                String::new()
            } else {
                format!(" ({key})")
            };
            return Err(Error::invalid(
                path,
                format!(
                    "line {}{what}: '{bad}' is not a number; restore the dataset's calibration file",
                    i + 1
                ),
            ));
        }
    }
    Ok(())
}

fn entry<'a>(
    path: &Path,
    kv: &'a BTreeMap<String, Vec<f64>>,
    key: &str,
    n: usize,
) -> Result<&'a [f64]> {
    match kv.get(key) {
        Some(v) if v.len() == n => Ok(v),
        Some(v) => Err(Error::invalid(
            path,
            format!("{key}: {} numbers, expected {n}", v.len()),
        )),
        None => Err(Error::invalid(path, format!("no {key}: entry"))),
    }
}

/// A 3x4 row-major matrix entry (`P2`, `Tr`).
pub fn matrix3x4(
    path: &Path,
    kv: &BTreeMap<String, Vec<f64>>,
    key: &str,
) -> Result<Matrix3x4<f64>> {
    Ok(Matrix3x4::from_row_slice(entry(path, kv, key, 12)?))
}

/// 4x4 homogeneous transform from a 3x4 entry.
pub fn transform(path: &Path, kv: &BTreeMap<String, Vec<f64>>, key: &str) -> Result<Matrix4<f64>> {
    let m = matrix3x4(path, kv, key)?;
    let mut t = Matrix4::identity();
    t.fixed_view_mut::<3, 4>(0, 0).copy_from(&m);
    Ok(t)
}

/// KITTI odometry `calib.txt`: the projection of camera 2 and the LiDAR-to-camera-0 transform.
pub struct OdometryCalibration {
    pub p2: Matrix3x4<f64>,
    pub t_cam0_from_velo: Matrix4<f64>,
}

pub fn read_odometry_calibration(path: &Path) -> Result<OdometryCalibration> {
    let kv = read_key_values(path)?;
    Ok(OdometryCalibration {
        p2: matrix3x4(path, &kv, "P2")?,
        t_cam0_from_velo: transform(path, &kv, "Tr")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_odometry_calib_and_rejects_short_rows() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib.txt");
        std::fs::write(
            &p,
            "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nP2: 700 0 600 40 0 700 180 0.2 0 0 1 0.003\nTr: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n",
        )
        .unwrap();
        let c = read_odometry_calibration(&p).unwrap();
        assert_eq!(c.p2[(0, 3)], 40.0);
        assert_eq!(c.t_cam0_from_velo[(2, 0)], 1.0);
        assert_eq!(c.t_cam0_from_velo[(3, 3)], 1.0);
        std::fs::write(&p, "P2: 1 2 3\nTr: 0 -1 0 0 0 0 -1 -0.08 1 0 0 -0.27\n").unwrap();
        let err = read_odometry_calibration(&p).err().unwrap().to_string();
        assert!(err.contains("P2") && err.contains("calib.txt"), "{err}");
    }
}

#[cfg(test)]
mod numeric {
    use super::*;

    #[test]
    fn non_numbers_are_named_with_their_line() {
        let dir = std::env::temp_dir().join(format!("liploc-calib-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("calib.txt");
        std::fs::write(&p, "calib_time: 09-Jan-2012 13:57:47\nP2: 1 0 0 0\n1 2 3\n").unwrap();
        check_numeric(&p).unwrap();
        std::fs::write(&p, "P2: 1 0 0 0\nTr: 1 0 x 0\n").unwrap();
        let e = check_numeric(&p).unwrap_err().to_string();
        assert!(e.contains("line 2 (Tr)") && e.contains("'x'"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
