//! liploc-fisheye: KITTI-360's two 180-degree fisheye cameras (`image_02` looks to the
//! left of the car, `image_03` to the right) as one camera image.
//!
//! Each fisheye image becomes an equirectangular image of its camera's half-sphere, and
//! the two are placed side by side, left camera first, as the authors' release does for
//! its fisheye input. How each is mapped is a [`FisheyeProjection`]: the release's ideal
//! equidistant lens, or the camera's own MEI calibration ([`mei`]).

pub mod equirect;
pub mod mei;

pub use equirect::{
    calibrated_map, release_map, remap_linear_u8, FixedMap, SampleMap, RELEASE_SIZE,
};
pub use mei::{kitti360_like_image_02, kitti360_like_image_03, MeiCalibration};

use serde::{Deserialize, Serialize};

/// How a fisheye image becomes an equirectangular one.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FisheyeProjection {
    /// The release's: an ideal equidistant 180-degree lens, no calibration.
    Release,
    /// The camera's MEI model from `calibration/image_0[23].yaml`.
    Calibrated,
}

/// The two cameras' maps, made once for a sequence and applied to every frame.
#[derive(Debug, Clone)]
pub struct PairMapper {
    pub left: FixedMap,
    pub right: FixedMap,
}

impl PairMapper {
    /// The release's mapping for fisheye images of this width, at its 1400 x 1400 size.
    pub fn release(left_width: u32, right_width: u32) -> Self {
        Self {
            left: FixedMap::new(&release_map(left_width, RELEASE_SIZE)),
            right: FixedMap::new(&release_map(right_width, RELEASE_SIZE)),
        }
    }

    /// Each camera through its calibration, at the release's size.
    pub fn calibrated(left: &MeiCalibration, right: &MeiCalibration) -> Self {
        Self {
            left: FixedMap::new(&calibrated_map(left, RELEASE_SIZE)),
            right: FixedMap::new(&calibrated_map(right, RELEASE_SIZE)),
        }
    }

    /// The side-by-side RGB pair (left camera, then right) of two RGB fisheye images,
    /// and its size.
    pub fn pair(&self, left: (&[u8], u32, u32), right: (&[u8], u32, u32)) -> (Vec<u8>, u32, u32) {
        let l = self.left.apply(left.0, left.1, left.2, 3);
        let r = self.right.apply(right.0, right.1, right.2, 3);
        side_by_side(&l, self.left.width, &r, self.right.width, self.left.height)
    }
}

/// Two RGB images of the same height, `a` to the left of `b`.
pub fn side_by_side(a: &[u8], aw: u32, b: &[u8], bw: u32, height: u32) -> (Vec<u8>, u32, u32) {
    let (ra, rb) = (aw as usize * 3, bw as usize * 3);
    let mut out = Vec::with_capacity((ra + rb) * height as usize);
    for row in 0..height as usize {
        out.extend_from_slice(&a[row * ra..(row + 1) * ra]);
        out.extend_from_slice(&b[row * rb..(row + 1) * rb]);
    }
    (out, aw + bw, height)
}
