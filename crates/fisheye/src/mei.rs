//! The MEI (unified) camera model of KITTI-360's fisheye cameras, and its calibration file.
//!
//! A point `P` in camera coordinates (x right, y down, z along the optical axis) is put on
//! the unit sphere, `s = P / |P|`, projected from `(0, 0, -xi)`: `m = (s.x, s.y) / (s.z + xi)`,
//! distorted (radial `k1`, `k2`, tangential `p1`, `p2`, as Mei's model and OpenCV's
//! `omnidir` module define them) and scaled to pixels: `u = gamma1 * m'.x + u0`,
//! `v = gamma2 * m'.y + v0`, with pixel centres at integer coordinates.
//!
//! KITTI-360 ships one file per camera, `calibration/image_02.yaml` and `image_03.yaml`,
//! written by OpenCV's `FileStorage` (`%YAML:1.0`). [`MeiCalibration::parse`] reads that
//! form; [`MeiCalibration::to_yaml`] writes it (the synthetic world's files).

use liploc_core::{Error, Result};
use liploc_io::error::read_text;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeiCalibration {
    pub camera_name: String,
    pub width: u32,
    pub height: u32,
    pub xi: f64,
    pub k1: f64,
    pub k2: f64,
    pub p1: f64,
    pub p2: f64,
    pub gamma1: f64,
    pub gamma2: f64,
    pub u0: f64,
    pub v0: f64,
}

/// Every number the model needs, as `section.key` in the file.
const FIELDS: [&str; 9] = [
    "mirror_parameters.xi",
    "distortion_parameters.k1",
    "distortion_parameters.k2",
    "distortion_parameters.p1",
    "distortion_parameters.p2",
    "projection_parameters.gamma1",
    "projection_parameters.gamma2",
    "projection_parameters.u0",
    "projection_parameters.v0",
];

impl MeiCalibration {
    pub fn read(path: &Path) -> Result<Self> {
        Self::parse(path, &read_text(path)?)
    }

    /// Parse an OpenCV YAML calibration file; `path` names the file in errors.
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let bad = |m: String| Error::invalid(path, m);
        let entries = parse_opencv_yaml(text).map_err(bad)?;
        let get = |key: &str| {
            entries.get(key).map(String::as_str).ok_or_else(|| {
                bad(format!(
                    "no '{key}' (is this a KITTI-360 fisheye calibration?)"
                ))
            })
        };
        let model = get("model_type")?;
        if model != "MEI" {
            return Err(bad(format!(
                "model_type is '{model}'; only the MEI (unified) model is supported"
            )));
        }
        let size = |key: &str| -> Result<u32> {
            get(key)?
                .parse::<u32>()
                .ok()
                .filter(|&v| v > 0)
                .ok_or_else(|| bad(format!("'{key}' must be a positive integer")))
        };
        let mut v = [0.0f64; 9];
        for (slot, key) in v.iter_mut().zip(FIELDS) {
            let text = get(key)?;
            *slot = text
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("'{key}' is '{text}', not a finite number")))?;
        }
        let [xi, k1, k2, p1, p2, gamma1, gamma2, u0, v0] = v;
        if xi < 0.0 {
            return Err(bad(format!(
                "mirror_parameters.xi is {xi}; it must not be negative"
            )));
        }
        if gamma1 <= 0.0 || gamma2 <= 0.0 {
            return Err(bad(format!(
                "projection_parameters.gamma1/gamma2 ({gamma1}, {gamma2}) must be positive"
            )));
        }
        Ok(Self {
            camera_name: entries.get("camera_name").cloned().unwrap_or_default(),
            width: size("image_width")?,
            height: size("image_height")?,
            xi,
            k1,
            k2,
            p1,
            p2,
            gamma1,
            gamma2,
            u0,
            v0,
        })
    }

    /// The file as OpenCV's `FileStorage` writes it (and KITTI-360 ships it).
    pub fn to_yaml(&self) -> String {
        let e = |v: f64| {
            // C's %.16e: a sign and at least two exponent digits.
            let s = format!("{v:.16e}");
            let (mantissa, exp) = s.split_once('e').expect("an exponent");
            let exp: i32 = exp.parse().expect("an integer exponent");
            let sign = if exp < 0 { '-' } else { '+' };
            format!("{mantissa}e{sign}{:02}", exp.abs())
        };
        format!(
            "%YAML:1.0\n---\nmodel_type: MEI\ncamera_name: {}\nimage_width: {}\nimage_height: {}\n\
             mirror_parameters:\n   xi: {}\ndistortion_parameters:\n   k1: {}\n   k2: {}\n   p1: {}\n   p2: {}\n\
             projection_parameters:\n   gamma1: {}\n   gamma2: {}\n   u0: {}\n   v0: {}\n",
            self.camera_name,
            self.width,
            self.height,
            e(self.xi),
            e(self.k1),
            e(self.k2),
            e(self.p1),
            e(self.p2),
            e(self.gamma1),
            e(self.gamma2),
            e(self.u0),
            e(self.v0)
        )
    }

    /// The same camera with its image scaled by `s` (pixel centres kept at integers).
    pub fn scaled(&self, s: f64) -> Self {
        let size = |n: u32| ((n as f64 * s).round() as u32).max(1);
        Self {
            width: size(self.width),
            height: size(self.height),
            gamma1: self.gamma1 * s,
            gamma2: self.gamma2 * s,
            u0: (self.u0 + 0.5) * s - 0.5,
            v0: (self.v0 + 0.5) * s - 0.5,
            ..self.clone()
        }
    }

    fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let r2 = x * x + y * y;
        let radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2;
        (
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Pixel coordinates of a point in camera coordinates, or `None` where the model has
    /// no image of it: the origin, and points on the far side of the sphere as seen from
    /// the projection centre (`s.z <= -1/xi`), whose image would fold onto nearer rays.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let n = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        if n == 0.0 || !n.is_finite() {
            return None;
        }
        let s = [p[0] / n, p[1] / n, p[2] / n];
        if s[2] * self.xi <= -1.0 || s[2] + self.xi <= 0.0 {
            return None;
        }
        let d = s[2] + self.xi;
        let (x, y) = self.distort(s[0] / d, s[1] / d);
        Some([self.gamma1 * x + self.u0, self.gamma2 * y + self.v0])
    }

    /// The unit ray of pixel coordinates `(u, v)`, or `None` outside the model's image
    /// (beyond the sphere's outline, or where undistortion does not converge).
    pub fn unproject(&self, u: f64, v: f64) -> Option<[f64; 3]> {
        let (xd, yd) = ((u - self.u0) / self.gamma1, (v - self.v0) / self.gamma2);
        // Undistort by fixed-point iteration, then check by distorting again.
        let (mut x, mut y) = (xd, yd);
        for _ in 0..50 {
            let (dx, dy) = self.distort(x, y);
            let (nx, ny) = (x + (xd - dx), y + (yd - dy));
            if !(nx.is_finite() && ny.is_finite()) || nx.abs() > 1e3 || ny.abs() > 1e3 {
                return None;
            }
            (x, y) = (nx, ny);
        }
        let (dx, dy) = self.distort(x, y);
        if (dx - xd).hypot(dy - yd) > 1e-9 * (1.0 + xd.hypot(yd)) {
            return None;
        }
        // Lift onto the unit sphere: the nearer intersection of the ray from (0, 0, -xi).
        let r2 = x * x + y * y;
        let disc = 1.0 + (1.0 - self.xi * self.xi) * r2;
        if disc < 0.0 {
            return None;
        }
        let lambda = (self.xi + disc.sqrt()) / (1.0 + r2);
        let s = [lambda * x, lambda * y, lambda - self.xi];
        // Keep only rays that project back here (the near side of the sphere).
        if s[2] * self.xi <= -1.0 {
            return None;
        }
        Some(s)
    }
}

/// A 1400 x 1400 left camera (`image_02`) with parameters of the size KITTI-360's carry:
/// the synthetic world's fisheye, and a realistic case for tests and benches.
#[allow(clippy::excessive_precision)] // written with the 17 digits the YAML files carry
pub fn kitti360_like_image_02() -> MeiCalibration {
    MeiCalibration {
        camera_name: "image_02".into(),
        width: 1400,
        height: 1400,
        xi: 2.2134047507854890,
        k1: 1.6798235660113681e-02,
        k2: 1.6548773243373522,
        p1: 4.2223943394772046e-04,
        p2: 4.2462134260997584e-04,
        gamma1: 1.3363220825849971e+03,
        gamma2: 1.3357883350012958e+03,
        u0: 7.1694323510126321e+02,
        v0: 7.0576498308221585e+02,
    }
}

/// The right camera (`image_03`) to [`kitti360_like_image_02`].
#[allow(clippy::excessive_precision)]
pub fn kitti360_like_image_03() -> MeiCalibration {
    MeiCalibration {
        camera_name: "image_03".into(),
        width: 1400,
        height: 1400,
        xi: 2.5535139132482758,
        k1: 4.9370396274089505e-02,
        k2: 4.5068455478645308,
        p1: 1.3477698472982495e-03,
        p2: -7.0340482615055284e-04,
        gamma1: 1.4854388981875156e+03,
        gamma2: 1.4849477411748708e+03,
        u0: 6.9888316784030962e+02,
        v0: 6.9814541887723055e+02,
    }
}

/// The flat `key: value` pairs of an OpenCV YAML file, nested keys as `section.key`.
/// Enough of YAML for OpenCV's `FileStorage` output: scalars, one level of mappings.
fn parse_opencv_yaml(text: &str) -> std::result::Result<BTreeMap<String, String>, String> {
    let mut lines = text.lines().enumerate().filter(|(_, l)| {
        let t = l.trim();
        !t.is_empty() && !t.starts_with('#')
    });
    match lines.next() {
        Some((_, l)) if l.trim_start().starts_with("%YAML") => {}
        _ => return Err("not an OpenCV YAML file (its first line is not '%YAML:1.0')".into()),
    }
    let mut out = BTreeMap::new();
    let mut section: Option<String> = None;
    for (n, line) in lines {
        let t = line.trim();
        if t == "---" || t.starts_with('%') {
            continue;
        }
        let indented = line.starts_with(' ') || line.starts_with('\t');
        let (key, value) = t
            .split_once(':')
            .ok_or_else(|| format!("line {}: expected 'key: value', found '{t}'", n + 1))?;
        let key = key.trim();
        let value = value.split(" #").next().unwrap_or("").trim();
        let value = value.trim_matches('"').trim_matches('\'');
        if !indented {
            section = None;
        }
        match (indented, value.is_empty()) {
            (false, true) => section = Some(key.to_string()),
            (false, false) => {
                out.insert(key.to_string(), value.to_string());
            }
            (true, false) => {
                let s = section
                    .as_ref()
                    .ok_or_else(|| format!("line {}: indented '{key}' outside a section", n + 1))?;
                out.insert(format!("{s}.{key}"), value.to_string());
            }
            (true, true) => {
                return Err(format!("line {}: nested sections are not expected", n + 1))
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kitti360_like() -> MeiCalibration {
        kitti360_like_image_02()
    }

    #[test]
    fn projection_by_hand_without_distortion() {
        let c = MeiCalibration {
            xi: 1.0,
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            gamma1: 100.0,
            gamma2: 100.0,
            u0: 50.0,
            v0: 40.0,
            ..kitti360_like()
        };
        // On the axis: the principal point.
        assert_eq!(c.project([0.0, 0.0, 5.0]), Some([50.0, 40.0]));
        // 90 degrees off axis with xi = 1: s = (1, 0, 0), m = 1 / (0 + 1) = 1.
        let p = c.project([3.0, 0.0, 0.0]).unwrap();
        assert!((p[0] - 150.0).abs() < 1e-12 && (p[1] - 40.0).abs() < 1e-12);
        // 45 degrees down: s = (0, .7071, .7071), m = .7071 / 1.7071 = 0.41421.
        let p = c.project([0.0, 1.0, 1.0]).unwrap();
        assert!((p[1] - (40.0 + 100.0 * (2f64.sqrt() - 1.0))).abs() < 1e-9);
        // Straight behind: no image.
        assert_eq!(c.project([0.0, 0.0, -1.0]), None);
    }

    #[test]
    fn distortion_terms_by_hand() {
        let c = MeiCalibration {
            xi: 0.0,
            k1: 0.1,
            k2: 0.01,
            p1: 0.001,
            p2: 0.002,
            gamma1: 1.0,
            gamma2: 1.0,
            u0: 0.0,
            v0: 0.0,
            ..kitti360_like()
        };
        // xi = 0: m = (x, y) / z, a pinhole; at m = (0.5, 0.25): r2 = 0.3125.
        let p = c.project([0.5, 0.25, 1.0]).unwrap();
        let radial = 1.0 + 0.1 * 0.3125 + 0.01 * 0.3125 * 0.3125;
        let x = 0.5 * radial + 2.0 * 0.001 * 0.125 + 0.002 * (0.3125 + 0.5);
        let y = 0.25 * radial + 0.001 * (0.3125 + 0.125) + 2.0 * 0.002 * 0.125;
        assert!(
            (p[0] - x).abs() < 1e-12 && (p[1] - y).abs() < 1e-12,
            "{p:?}"
        );
    }

    #[test]
    fn unproject_inverts_project_over_the_image() {
        let c = kitti360_like();
        let mut checked = 0;
        for v in (0..1400).step_by(37) {
            for u in (0..1400).step_by(41) {
                let Some(ray) = c.unproject(u as f64, v as f64) else {
                    continue;
                };
                let norm = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
                assert!((norm - 1.0).abs() < 1e-9);
                let p = c
                    .project([ray[0] * 7.0, ray[1] * 7.0, ray[2] * 7.0])
                    .unwrap();
                assert!(
                    (p[0] - u as f64).abs() < 1e-6 && (p[1] - v as f64).abs() < 1e-6,
                    "({u}, {v}) -> {ray:?} -> {p:?}"
                );
                checked += 1;
            }
        }
        // The image circle covers most of the square image.
        assert!(checked > 900, "{checked}");
        // A 180-degree lens: rays 90 degrees off axis are inside the image.
        let side = c.project([1.0, 0.0, 0.0]).unwrap();
        assert!(side[0] > 1000.0 && side[0] < 1400.0, "{side:?}");
    }

    #[test]
    fn yaml_round_trip_and_errors() {
        let c = kitti360_like();
        let text = c.to_yaml();
        assert!(
            text.starts_with("%YAML:1.0\n---\nmodel_type: MEI\n"),
            "{text}"
        );
        assert!(text.contains("   xi: 2.2134047507854890e+00\n"), "{text}");
        let p = Path::new("image_02.yaml");
        assert_eq!(MeiCalibration::parse(p, &text).unwrap(), c);
        let err = |t: &str| MeiCalibration::parse(p, t).unwrap_err().to_string();
        assert!(err("model_type: MEI\n").contains("not an OpenCV YAML"));
        assert!(err(&text.replace("MEI", "KANNALA_BRANDT")).contains("only the MEI"));
        assert!(err(&text.replace("   k2:", "   k9:")).contains("distortion_parameters.k2"));
        assert!(err(&text.replace("1.3363220825849971e+03", "nan")).contains("gamma1"));
        assert!(err(&text.replace("image_width: 1400", "image_width: -3")).contains("image_width"));
        assert!(
            err(&text.replace("gamma1: 1.3363220825849971e+03", "gamma1: -1.0"))
                .contains("positive")
        );
    }
}
