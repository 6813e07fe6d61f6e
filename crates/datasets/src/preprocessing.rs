//! The preprocessing record of a frames file (`preprocessing` in `liploc.frames/1`, and
//! in a checkpoint's `config.json`): every parameter that shapes a frame's content, in
//! one place for the preprocessor that writes it and for `liploc-import`, which records
//! what published weights expect. Later stages compare the records to refuse frames made
//! another way.

use crate::CameraInput;
use liploc_fisheye::RELEASE_SIZE;
use liploc_lidar::ProjectionParams;
use liploc_resize::CameraResize;
use serde::Serialize;

/// How the frames' camera image is made from `camera`, in words (recorded with them).
fn describe_camera(camera: CameraInput) -> String {
    match camera {
        CameraInput::Perspective => "the dataset's perspective camera image".into(),
        CameraInput::FisheyeRelease => format!(
            "image_02 | image_03 side by side, each mapped to a {RELEASE_SIZE}x{RELEASE_SIZE} \
             equirectangular half-sphere by the release's ideal equidistant lens (no calibration)"
        ),
        CameraInput::FisheyeCalibrated => format!(
            "image_02 | image_03 side by side, each mapped to a {RELEASE_SIZE}x{RELEASE_SIZE} \
             equirectangular half-sphere through its MEI calibration (image_02.yaml, image_03.yaml)"
        ),
    }
}

/// Everything that shapes the content of a frame (what later stages compare).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PreprocessParams {
    pub projection: ProjectionParams,
    pub camera_width: u32,
    pub camera_height: u32,
    pub camera_resize: CameraResize,
    pub camera: CameraInput,
}

impl Default for PreprocessParams {
    fn default() -> Self {
        Self {
            projection: ProjectionParams::default(),
            camera_width: 224,
            camera_height: 224,
            camera_resize: CameraResize::Release,
            camera: CameraInput::Perspective,
        }
    }
}

impl PreprocessParams {
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(self).expect("params serialise");
        // Recorded so a reader knows how the camera image was resized and what 0 means.
        v["camera_resize_rule"] = self.camera_resize.describe().into();
        v["range_encoding"] = "32FC1 metres, 0 = no return".into();
        v["camera_rule"] = describe_camera(self.camera).into();
        v
    }
}
