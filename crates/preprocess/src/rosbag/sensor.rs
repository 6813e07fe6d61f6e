//! The sensor side of a recording: the range image's rows and field of view for common
//! spinning LiDARs, the crop a camera sees, rows from ring numbers.

use liploc_lidar::ProjectionParams;
use nalgebra::Isometry3;
use serde::Serialize;

/// Spinning LiDARs by their vertical field of view and beam count: the range image gets
/// one row per beam over the sensor's field of view (manufacturers' data sheets).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LidarModel {
    Hdl64e,
    Vlp32c,
    Vlp16,
    Os1_64,
    Os1_128,
    PandarXt32,
}

liploc_core::named!(
    LidarModel,
    "LiDAR model",
    Hdl64e => "hdl64e": "Velodyne HDL-64E, KITTI's: 64 rows, +3 to -25 deg as the paper projects (the release's range image)",
    Vlp32c => "vlp32c": "Velodyne VLP-32C: 32 rows, +15 to -25 deg",
    Vlp16 => "vlp16": "Velodyne VLP-16 (Puck): 16 rows, +15 to -15 deg",
    Os1_64 => "os1-64": "Ouster OS1-64: 64 rows, +22.5 to -22.5 deg",
    Os1_128 => "os1-128": "Ouster OS1-128: 128 rows, +22.5 to -22.5 deg",
    PandarXt32 => "pandar-xt32": "Hesai Pandar XT32: 32 rows, +15 to -16 deg",
);

impl LidarModel {
    /// (rows, fov up, fov down) in degrees.
    pub fn geometry(self) -> (u32, f32, f32) {
        match self {
            LidarModel::Hdl64e => (64, 3.0, -25.0),
            LidarModel::Vlp32c => (32, 15.0, -25.0),
            LidarModel::Vlp16 => (16, 15.0, -15.0),
            LidarModel::Os1_64 => (64, 22.5, -22.5),
            LidarModel::Os1_128 => (128, 22.5, -22.5),
            LidarModel::PandarXt32 => (32, 15.0, -16.0),
        }
    }

    /// The projection for this sensor: the release's 900 columns, 50 m range and crop
    /// (the upper half of the rows, the middle third of the columns).
    pub fn projection(self) -> ProjectionParams {
        let (height, fov_up_deg, fov_down_deg) = self.geometry();
        let base = ProjectionParams::default();
        ProjectionParams {
            height,
            fov_up_deg,
            fov_down_deg,
            crop: Some(liploc_lidar::Crop::release(height, base.width)),
            ..base
        }
    }
}

/// The crop of the range image that the camera sees: the image's border (K's rays from
/// its edge pixels) turned into the LiDAR frame and projected as the range image
/// projects points, the bounding box of those pixels, clamped to the image. A camera
/// whose view crosses the range image's left/right seam (behind the LiDAR's x axis) or
/// lies outside its vertical field of view is refused.
pub fn camera_crop(
    p: &ProjectionParams,
    k: &[f64; 9],
    (w, h): (u32, u32),
    lidar_from_camera: &Isometry3<f64>,
) -> std::result::Result<liploc_lidar::Crop, String> {
    let (fx, cx, fy, cy) = (k[0], k[2], k[4], k[5]);
    if !(fx > 0.0 && fy > 0.0) || w == 0 || h == 0 {
        return Err(format!(
            "the camera's intrinsics (K {k:?}, {w}x{h}) have no focal length"
        ));
    }
    let (fov_up, fov_down) = (
        f64::from(p.fov_up_deg).to_radians(),
        f64::from(p.fov_down_deg).to_radians(),
    );
    let fov = fov_up.abs() + fov_down.abs();
    let pixel = |px: f64, py: f64| {
        let ray = lidar_from_camera.rotation
            * nalgebra::Vector3::new((px - cx) / fx, (py - cy) / fy, 1.0);
        let yaw = -ray.y.atan2(ray.x);
        let pitch = (ray.z / ray.norm()).asin();
        (yaw, pitch)
    };
    let (axis_yaw, _) = pixel(cx, cy);
    let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    let steps = 64;
    for i in 0..=steps {
        let t = i as f64 / steps as f64;
        let (x, y) = (t * f64::from(w), t * f64::from(h));
        for (px, py) in [(x, 0.0), (x, f64::from(h)), (0.0, y), (f64::from(w), y)] {
            let (yaw, pitch) = pixel(px, py);
            // Yaw relative to the optical axis, so a view across the seam is seen whole.
            let rel = (yaw - axis_yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            let yaw = axis_yaw + rel;
            if yaw.abs() > std::f64::consts::PI {
                return Err(format!(
                    "the camera looks across the range image's seam (its view spans yaw {:.0} deg about the LiDAR's -x axis): the crop would not be one piece",
                    yaw.to_degrees()
                ));
            }
            let u = 0.5 * (yaw / std::f64::consts::PI + 1.0) * f64::from(p.width);
            let v = (1.0 - (pitch + fov_down.abs()) / fov) * f64::from(p.height);
            (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
        }
    }
    let clamp = |x: f64, n: u32| x.clamp(0.0, f64::from(n)) as u32;
    let crop = liploc_lidar::Crop {
        row_start: clamp(v0.floor(), p.height),
        row_end: clamp(v1.ceil(), p.height),
        col_start: clamp(u0.floor(), p.width),
        col_end: clamp(u1.ceil(), p.width),
    };
    if crop.row_start >= crop.row_end || crop.col_start >= crop.col_end {
        return Err(format!(
            "the camera's view misses the LiDAR's field of view ({} to {} deg) entirely",
            p.fov_up_deg, p.fov_down_deg
        ));
    }
    Ok(crop)
}

/// Rows of the range image from ring numbers: row 0 is the highest beam, whichever way
/// the driver numbers them (Velodyne's ring 0 is the lowest beam, Ouster's the highest),
/// told by the mean elevation of the lowest and highest ring numbers in the scan.
pub fn rows_of_rings(
    points: &[[f32; 4]],
    rings: &[u32],
    height: u32,
) -> std::result::Result<Vec<u32>, String> {
    let Some(&max) = rings.iter().max() else {
        return Ok(Vec::new());
    };
    if max >= height {
        return Err(format!(
            "ring {max} does not fit the range image's {height} rows (--lidar-model): the sensor has more beams"
        ));
    }
    let min = *rings.iter().min().expect("non-empty");
    let mean_elevation = |ring: u32| {
        let (sum, n) = points.iter().zip(rings).filter(|(_, &r)| r == ring).fold(
            (0.0f64, 0usize),
            |(s, n), (p, _)| {
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt().max(1e-6);
                (s + f64::from(p[2] / r), n + 1)
            },
        );
        sum / n.max(1) as f64
    };
    let lowest_first = mean_elevation(min) <= mean_elevation(max);
    Ok(rings
        .iter()
        .map(|&r| if lowest_first { height - 1 - r } else { r })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    /// KITTI's rig (the synthetic one: the camera 0.27 m ahead of the LiDAR, looking
    /// along its x axis; K of KITTI's left camera at half size), by hand: the horizontal
    /// half-angles atan(310.3 / 359.4) = 40.8 deg either side of the axis give columns
    /// 450 -+ 40.8 / 360 x 900 = 348 .. 552; the vertical ones, atan(92.6 / 359.4) = 14.4
    /// deg up (above the sensor's +3: row 0) and atan(95.4 / 359.4) = 14.9 deg down, row
    /// (1 - (25 - 14.9) / 28) x 64 = 40.9.
    #[test]
    fn camera_crop_of_a_kitti_like_rig() {
        let k = [359.428, 0.0, 310.3, 0.0, 359.428, 92.6, 0.0, 0.0, 1.0];
        // Camera axes: z forward = LiDAR x, x right = LiDAR -y, y down = LiDAR -z.
        let r = nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0);
        let lidar_from_camera = |yaw: f64| {
            Isometry3::from_parts(
                Translation3::new(0.27, 0.0, -0.08),
                UnitQuaternion::from_euler_angles(0.0, 0.0, yaw) * UnitQuaternion::from_matrix(&r),
            )
        };
        let p = ProjectionParams::uncropped();
        let c = camera_crop(&p, &k, (620, 188), &lidar_from_camera(0.0)).unwrap();
        assert_eq!((c.row_start, c.row_end), (0, 41), "{c:?}");
        assert!(
            (347..=349).contains(&c.col_start) && (551..=553).contains(&c.col_end),
            "{c:?}"
        );
        // The camera turned 90 deg to the LiDAR's left (+y): yaw -90 deg, columns about 225.
        let c = camera_crop(
            &p,
            &k,
            (620, 188),
            &lidar_from_camera(std::f64::consts::FRAC_PI_2),
        )
        .unwrap();
        assert!(
            (122..=124).contains(&c.col_start) && (326..=328).contains(&c.col_end),
            "{c:?}"
        );
        // Looking backwards: across the seam, refused.
        let e =
            camera_crop(&p, &k, (620, 188), &lidar_from_camera(std::f64::consts::PI)).unwrap_err();
        assert!(e.contains("seam"), "{e}");
    }

    /// A VLP-16 (16 rows over +15 to -15 deg): points at +10, 0 and -10 deg elevation on
    /// rings 15, 8 and 0 (Velodyne's order, ring 0 the lowest beam) go to rows 0, 7, 15,
    /// where their elevations would give rows 2, 8, 13 ((1 - (el + 15) / 30) x 16,
    /// floored); numbered the other way (Ouster's, ring 0 the highest) the same rows.
    #[test]
    fn rows_from_rings_in_either_numbering() {
        let at = |el: f32| {
            [
                10.0 * el.to_radians().cos(),
                0.0,
                10.0 * el.to_radians().sin(),
                0.0,
            ]
        };
        let pts = [at(10.0), at(0.0), at(-10.0)];
        assert_eq!(
            rows_of_rings(&pts, &[15, 8, 0], 16).unwrap(),
            vec![0, 7, 15]
        );
        assert_eq!(
            rows_of_rings(&pts, &[0, 7, 15], 16).unwrap(),
            vec![0, 7, 15]
        );
        let p = LidarModel::Vlp16.projection();
        let by_elevation: Vec<u32> = pts
            .iter()
            .map(|q| liploc_lidar::pixel_of(&p, q[0], q[1], q[2], 10.0).0)
            .collect();
        assert_eq!(by_elevation, vec![2, 8, 13]);
        let e = rows_of_rings(&pts, &[0, 8, 16], 16).unwrap_err();
        assert!(e.contains("ring 16") && e.contains("16 rows"), "{e}");
    }

    #[test]
    fn hdl64e_preset_is_the_release_projection() {
        assert_eq!(LidarModel::Hdl64e.projection(), ProjectionParams::default());
        liploc_core::names::assert_names_round_trip::<LidarModel>();
        let p = LidarModel::Os1_128.projection();
        assert_eq!((p.output_size(), p.fov_up_deg), ((300, 64), 22.5));
    }
}
