//! liploc-lidar: the LIP-Loc release's spherical range projection of a LiDAR scan,
//! the field-of-view crop, the optional distance threshold, and the release's 8-bit
//! rendering for model input. Pure functions, no I/O, no allocation per point.
//!
//! Defaults equal the release (reference-facts.md, "Range image"): 64 x 900 pixels,
//! +3 / -25 deg vertical field of view, points at r >= 50 m or r == 0 dropped, the
//! nearest point per pixel wins, crop to rows 0..32 and columns W/3..2W/3.
//!
//! ```
//! use liploc_lidar::{project, ProjectionParams};
//! let points = [[10.0f32, 0.0, 0.0, 0.5]]; // straight ahead, 10 m
//! let img = project(&points, &ProjectionParams::uncropped());
//! assert_eq!(img.at(6, 450), 10.0); // row 6 = elevation 0, column W/2 = straight ahead
//! ```

use liploc_core::frames::RangeImage;
use serde::{Deserialize, Serialize};

/// Rows and columns kept by the field-of-view crop (half-open ranges).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Crop {
    pub row_start: u32,
    pub row_end: u32,
    pub col_start: u32,
    pub col_end: u32,
}

impl Crop {
    /// The release's crop: the top half of the rows and the middle third of the columns
    /// (the 120 deg in front of the car, the part the camera sees).
    pub fn release(height: u32, width: u32) -> Self {
        Self {
            row_start: 0,
            row_end: height / 2,
            col_start: width / 3,
            col_end: 2 * width / 3,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProjectionParams {
    pub height: u32,
    pub width: u32,
    pub fov_up_deg: f32,
    pub fov_down_deg: f32,
    /// Points at or beyond this range are dropped inside the projection (the release
    /// always applies 50 m here, whatever threshold is configured).
    pub max_range_m: f32,
    /// Optional pre-crop by distance before projection: keep points with r < threshold.
    pub distance_threshold_m: Option<f32>,
    /// `None` gives the full image.
    pub crop: Option<Crop>,
}

impl Default for ProjectionParams {
    fn default() -> Self {
        Self {
            height: 64,
            width: 900,
            fov_up_deg: 3.0,
            fov_down_deg: -25.0,
            max_range_m: 50.0,
            distance_threshold_m: None,
            crop: Some(Crop::release(64, 900)),
        }
    }
}

impl ProjectionParams {
    /// Release defaults without the crop (64 x 900).
    pub fn uncropped() -> Self {
        Self {
            crop: None,
            ..Self::default()
        }
    }

    /// Size of the output image, after the crop: (width, height).
    pub fn output_size(&self) -> (u32, u32) {
        match self.crop {
            Some(c) => (c.col_end - c.col_start, c.row_end - c.row_start),
            None => (self.width, self.height),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.height == 0 || self.width == 0 {
            return Err("range image size must be positive".into());
        }
        if self.fov_up_deg <= self.fov_down_deg {
            return Err("fov_up_deg must be above fov_down_deg".into());
        }
        if let Some(c) = self.crop {
            if c.row_start >= c.row_end
                || c.col_start >= c.col_end
                || c.row_end > self.height
                || c.col_end > self.width
            {
                return Err(format!(
                    "crop {c:?} does not fit a {}x{} image",
                    self.width, self.height
                ));
            }
        }
        Ok(())
    }
}

/// Pixel (row, column) of a point at range `r` (> 0), as the release computes it:
/// floored and clamped into the image, so points outside the vertical field of view
/// land in the first or last row rather than being dropped.
#[inline]
pub fn pixel_of(p: &ProjectionParams, x: f32, y: f32, z: f32, r: f32) -> (u32, u32) {
    let fov_up = p.fov_up_deg.to_radians();
    let fov_down = p.fov_down_deg.to_radians();
    let fov = fov_up.abs() + fov_down.abs();
    let yaw = -y.atan2(x);
    let pitch = (z / r).asin();
    let u = 0.5 * (yaw / std::f32::consts::PI + 1.0) * p.width as f32;
    let v = (1.0 - (pitch + fov_down.abs()) / fov) * p.height as f32;
    let col = (u.floor().max(0.0) as u32).min(p.width - 1);
    let row = (v.floor().max(0.0) as u32).min(p.height - 1);
    (row, col)
}

/// Project a scan of (x, y, z, reflectance) points in the LiDAR frame into a range image
/// (metres, 0 where empty), then crop. Non-finite points must be removed by the reader.
pub fn project(points: &[[f32; 4]], p: &ProjectionParams) -> RangeImage {
    project_rows(points, None, p)
}

/// As [`project`], with each point's row given (a sensor's ring, or beam, index turned
/// into a row, row 0 the highest beam) instead of computed from its elevation; the
/// column still comes from its azimuth. `rows[i]` must be below `p.height`.
pub fn project_rows(points: &[[f32; 4]], rows: Option<&[u32]>, p: &ProjectionParams) -> RangeImage {
    let mut full = RangeImage::zeros(p.width, p.height);
    let limit = match p.distance_threshold_m {
        Some(t) => t.min(p.max_range_m),
        None => p.max_range_m,
    };
    for (i, pt) in points.iter().enumerate() {
        let (x, y, z) = (pt[0], pt[1], pt[2]);
        let r = (x * x + y * y + z * z).sqrt();
        // Both the threshold (r < t) and the 50 m cap (r >= max dropped) exclude the bound.
        if r == 0.0 || r >= limit {
            continue;
        }
        let (row, col) = pixel_of(p, x, y, z, r);
        let row = rows.map_or(row, |rows| rows[i]);
        let cell = &mut full.range_m[(row * p.width + col) as usize];
        // The release sorts by range and writes farthest first; keeping the minimum by
        // comparison gives the same image without a sort.
        if *cell == 0.0 || r < *cell {
            *cell = r;
        }
    }
    match p.crop {
        Some(c) => crop(&full, c),
        None => full,
    }
}

pub fn crop(img: &RangeImage, c: Crop) -> RangeImage {
    let w = c.col_end - c.col_start;
    let mut out = Vec::with_capacity((w * (c.row_end - c.row_start)) as usize);
    for row in c.row_start..c.row_end {
        let start = (row * img.width + c.col_start) as usize;
        out.extend_from_slice(&img.range_m[start..start + w as usize]);
    }
    RangeImage {
        width: w,
        height: c.row_end - c.row_start,
        range_m: out,
    }
}

/// What the 8-bit rendering writes for a pixel without a return.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EmptyPixel {
    /// The release: empty pixels hold -1 m, and numpy's cast of -5.1 to uint8 gives 251
    /// on x86, so empty pixels come out near-white.
    ReleaseCompat,
    /// Empty pixels as 0 (black).
    Zero,
}

/// The release's 8-bit rendering: `uint8(range * 5.1)`, truncating (10 m -> 51,
/// 49.99 m -> 254).
pub fn render_u8(img: &RangeImage, empty: EmptyPixel) -> Vec<u8> {
    img.range_m
        .iter()
        .map(|&r| {
            if r > 0.0 {
                (r * 5.1).clamp(0.0, 255.0) as u8
            } else {
                match empty {
                    // -1 m * 5.1 = -5.1; x86 converts through a signed integer: -5 -> 251.
                    EmptyPixel::ReleaseCompat => ((-5.1f32) as i64) as u8,
                    EmptyPixel::Zero => 0,
                }
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_angles(range: f32, azimuth_deg: f32, elevation_deg: f32) -> [f32; 4] {
        let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        [
            range * el.cos() * az.cos(),
            range * el.cos() * az.sin(),
            range * el.sin(),
            0.0,
        ]
    }

    fn only_pixel(img: &RangeImage) -> (u32, u32, f32) {
        let set: Vec<_> = img
            .range_m
            .iter()
            .enumerate()
            .filter(|(_, &r)| r > 0.0)
            .collect();
        assert_eq!(set.len(), 1, "expected exactly one pixel set");
        let (i, &r) = set[0];
        (i as u32 / img.width, i as u32 % img.width, r)
    }

    #[test]
    fn given_rows_replace_the_elevations_rows() {
        let p = ProjectionParams::uncropped();
        // Straight ahead (elevation row 6) and 45 deg left (column 450 - 112.5), put in rows 40
        // and 2; a nearer point given the same pixel wins.
        let pts = [
            [10.0, 0.0, 0.0, 0.0],
            [5.0, 5.0, 0.0, 0.0],
            [4.0, 0.0, 1.0, 0.0],
        ];
        let img = project_rows(&pts, Some(&[40, 2, 40]), &p);
        assert_eq!(img.at(40, 450), (17.0f32).sqrt());
        assert_eq!(img.at(2, 337), 50.0f32.sqrt());
        assert_eq!(img.range_m.iter().filter(|&&r| r > 0.0).count(), 2);
        assert_eq!(project_rows(&pts[..1], None, &p), project(&pts[..1], &p));
    }

    #[test]
    fn straight_ahead_lands_in_the_middle_column() {
        let p = ProjectionParams::uncropped();
        let img = project(&[[10.0, 0.0, 0.0, 0.0]], &p);
        let (row, col, r) = only_pixel(&img);
        assert_eq!(col, 450);
        // pitch 0: v = (1 - 25/28) * 64 = 6.857 -> row 6.
        assert_eq!(row, 6);
        assert_eq!(r, 10.0);
    }

    #[test]
    fn rows_and_columns_by_hand() {
        let p = ProjectionParams::uncropped();
        // +3 deg (a hair below, to stay clear of float rounding at the edge) -> row 0.
        let (row, _, _) = only_pixel(&project(&[at_angles(20.0, 0.0, 2.99)], &p));
        assert_eq!(row, 0);
        // -25 deg -> v = 64 -> clamped to row 63; -40 deg is clamped too, not dropped.
        let (row, _, _) = only_pixel(&project(&[at_angles(20.0, 0.0, -24.99)], &p));
        assert_eq!(row, 63);
        let (row, _, _) = only_pixel(&project(&[at_angles(20.0, 0.0, -40.0)], &p));
        assert_eq!(row, 63);
        let (row, _, _) = only_pixel(&project(&[at_angles(20.0, 0.0, 10.0)], &p));
        assert_eq!(row, 0);
        // -11 deg: v = (1 - 14/28) * 64 = 32 -> row 32.
        let (row, _, _) = only_pixel(&project(&[at_angles(20.0, 0.0, -11.0 + 0.01)], &p));
        assert_eq!(row, 31);
        // Left (+y) is yaw -90 deg -> u = 0.25 W = 225; right -> 675.
        let (_, col, _) = only_pixel(&project(&[[0.0, 15.0, 0.0, 0.0]], &p));
        assert_eq!(col, 225);
        let (_, col, _) = only_pixel(&project(&[[0.0, -15.0, 0.0, 0.0]], &p));
        assert_eq!(col, 675);
        // Behind: yaw = +-pi -> column 0 or clamped 899.
        let (_, col, _) = only_pixel(&project(&[[-15.0, -1e-6, 0.0, 0.0]], &p));
        assert_eq!(col, 899);
    }

    #[test]
    fn nearest_point_wins_whatever_the_order() {
        let p = ProjectionParams::uncropped();
        let near = [10.0, 0.0, 0.0, 0.0];
        let far = [20.0, 0.0, 0.0, 0.0];
        for pts in [[near, far], [far, near]] {
            let (_, _, r) = only_pixel(&project(&pts, &p));
            assert_eq!(r, 10.0);
        }
    }

    #[test]
    fn max_range_and_threshold_drop_points() {
        let p = ProjectionParams::uncropped();
        assert!(project(&[[50.0, 0.0, 0.0, 0.0]], &p)
            .range_m
            .iter()
            .all(|&r| r == 0.0));
        assert!(project(&[[0.0, 0.0, 0.0, 0.0]], &p)
            .range_m
            .iter()
            .all(|&r| r == 0.0));
        let (_, _, r) = only_pixel(&project(&[[49.9, 0.0, 0.0, 0.0]], &p));
        assert!((r - 49.9).abs() < 1e-5);
        let t30 = ProjectionParams {
            distance_threshold_m: Some(30.0),
            ..p
        };
        assert!(project(&[[30.0, 0.0, 0.0, 0.0]], &t30)
            .range_m
            .iter()
            .all(|&r| r == 0.0));
        assert_eq!(only_pixel(&project(&[[29.0, 0.0, 0.0, 0.0]], &t30)).2, 29.0);
        // A threshold above the cap does not lift the release's 50 m cap.
        let t80 = ProjectionParams {
            distance_threshold_m: Some(80.0),
            ..p
        };
        assert!(project(&[[60.0, 0.0, 0.0, 0.0]], &t80)
            .range_m
            .iter()
            .all(|&r| r == 0.0));
    }

    #[test]
    fn default_crop_is_symmetric_about_straight_ahead() {
        // Training mirrors camera and range image together (transforms::mirror_rows); that
        // is a mirrored place only if a point and its mirror image (y -> -y) land in
        // mirrored columns of the crop: c and 299 - c.
        let p = ProjectionParams::default();
        for deg in [0.3f32, 7.9, 21.5, 44.1, 59.7] {
            let (x, y) = (10.0 * deg.to_radians().cos(), 10.0 * deg.to_radians().sin());
            let (_, c, _) = only_pixel(&project(&[[x, y, 1.0, 0.0]], &p));
            let (_, m, _) = only_pixel(&project(&[[x, -y, 1.0, 0.0]], &p));
            assert_eq!(c + m, 299, "yaw {deg} deg: columns {c} and {m}");
        }
    }

    #[test]
    fn default_crop_keeps_top_half_of_the_front_third() {
        let p = ProjectionParams::default();
        assert_eq!(p.output_size(), (300, 32));
        // Straight ahead: full column 450 -> cropped column 150; row 6 stays 6.
        let img = project(&[[10.0, 0.0, 0.0, 0.0]], &p);
        assert_eq!((img.width, img.height), (300, 32));
        assert_eq!(only_pixel(&img), (6, 150, 10.0));
        // Straight left (column 225) is outside the crop.
        let img = project(&[[0.0, 10.0, 0.0, 0.0]], &p);
        assert!(img.range_m.iter().all(|&r| r == 0.0));
    }

    #[test]
    fn release_rendering_truncates_and_whitens_empty_pixels() {
        let img = RangeImage {
            width: 4,
            height: 1,
            range_m: vec![10.0, 49.99, 0.0, 1.0],
        };
        assert_eq!(
            render_u8(&img, EmptyPixel::ReleaseCompat),
            vec![51, 254, 251, 5]
        );
        assert_eq!(render_u8(&img, EmptyPixel::Zero), vec![51, 254, 0, 5]);
    }
}
