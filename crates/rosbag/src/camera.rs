//! `sensor_msgs/Image` (rgb8, bgr8, rgba8, bgra8, mono8, mono16) and
//! `sensor_msgs/CompressedImage` (JPEG, PNG) to RGB8, and `sensor_msgs/CameraInfo`.

use crate::msg::{self, CameraInfo, CompressedImage, Header, Image};
use crate::wire::Encoding;
use liploc_core::frames::RgbImage;

/// A camera message, decoded but not yet converted.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraImage {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub pixels: Pixels,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Pixels {
    Raw {
        width: u32,
        height: u32,
        encoding: String,
        big_endian: bool,
        step: u32,
        data: Vec<u8>,
    },
    Compressed {
        format: String,
        data: Vec<u8>,
    },
}

impl<H: Header> From<msg::Image<H>> for CameraImage {
    fn from(m: msg::Image<H>) -> Self {
        CameraImage {
            stamp_ns: m.header.stamp_ns(),
            frame_id: m.header.frame_id().to_string(),
            pixels: Pixels::Raw {
                width: m.width,
                height: m.height,
                encoding: m.encoding,
                big_endian: m.is_bigendian != 0,
                step: m.step,
                data: m.data,
            },
        }
    }
}

impl<H: Header> From<msg::CompressedImage<H>> for CameraImage {
    fn from(m: msg::CompressedImage<H>) -> Self {
        CameraImage {
            stamp_ns: m.header.stamp_ns(),
            frame_id: m.header.frame_id().to_string(),
            pixels: Pixels::Compressed {
                format: m.format,
                data: m.data,
            },
        }
    }
}

pub const IMAGE: &str = "sensor_msgs/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/CompressedImage";
pub const CAMERA_INFO: &str = "sensor_msgs/CameraInfo";

/// Decode a message of type `msg_type` (`sensor_msgs/Image` or `CompressedImage`).
pub fn decode_camera(
    msg_type: &str,
    encoding: Encoding,
    bytes: &[u8],
) -> Result<CameraImage, String> {
    match msg_type {
        IMAGE => crate::decode_stamped!(Image, encoding, bytes),
        COMPRESSED_IMAGE => crate::decode_stamped!(CompressedImage, encoding, bytes),
        _ => Err(format!("{msg_type} is not a camera image type")),
    }
}

impl<H: Header> From<CameraInfo<H>> for (String, Intrinsics) {
    fn from(m: CameraInfo<H>) -> Self {
        (
            m.header.frame_id().to_string(),
            Intrinsics {
                width: m.width,
                height: m.height,
                k: m.k,
            },
        )
    }
}

/// The intrinsics a `CameraInfo` gives: the image size and the 3 x 3 `K`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub k: [f64; 9],
}

pub fn decode_camera_info(
    encoding: Encoding,
    bytes: &[u8],
) -> Result<(String, Intrinsics), String> {
    crate::decode_stamped!(CameraInfo, encoding, bytes)
}

impl CameraImage {
    /// Width and height, where the message says them without decoding (raw images).
    pub fn raw_size(&self) -> Option<(u32, u32)> {
        match &self.pixels {
            Pixels::Raw { width, height, .. } => Some((*width, *height)),
            Pixels::Compressed { .. } => None,
        }
    }

    /// The image as RGB8.
    pub fn to_rgb(&self) -> Result<RgbImage, String> {
        match &self.pixels {
            Pixels::Raw {
                width,
                height,
                encoding,
                big_endian,
                step,
                data,
            } => raw_to_rgb(*width, *height, encoding, *big_endian, *step, data),
            Pixels::Compressed { format, data } => compressed_to_rgb(format, data),
        }
    }
}

fn raw_to_rgb(
    width: u32,
    height: u32,
    encoding: &str,
    big_endian: bool,
    step: u32,
    data: &[u8],
) -> Result<RgbImage, String> {
    let (w, h, step) = (width as usize, height as usize, step as usize);
    let channels = match encoding {
        "rgb8" | "bgr8" => 3,
        "rgba8" | "bgra8" => 4,
        "mono8" | "8UC1" => 1,
        "mono16" | "16UC1" => 2,
        other => {
            return Err(format!(
                "image encoding {other:?} is not one liploc reads (rgb8, bgr8, rgba8, bgra8, mono8, mono16)"
            ))
        }
    };
    if step < w * channels {
        return Err(format!(
            "step {step} is less than width {w} x {channels} bytes ({encoding})"
        ));
    }
    if h > 0 && data.len() < (h - 1) * step + w * channels {
        return Err(format!(
            "data has {} bytes but a {w}x{h} {encoding} image with step {step} needs {}: truncated",
            data.len(),
            (h - 1) * step + w * channels
        ));
    }
    let mut out = Vec::with_capacity(w * h * 3);
    for row in 0..h {
        let r = &data[row * step..row * step + w * channels];
        match encoding {
            "rgb8" => out.extend_from_slice(r),
            "bgr8" => r
                .chunks_exact(3)
                .for_each(|p| out.extend([p[2], p[1], p[0]])),
            "rgba8" => r
                .chunks_exact(4)
                .for_each(|p| out.extend([p[0], p[1], p[2]])),
            "bgra8" => r
                .chunks_exact(4)
                .for_each(|p| out.extend([p[2], p[1], p[0]])),
            "mono8" | "8UC1" => r.iter().for_each(|&v| out.extend([v; 3])),
            _ => r.chunks_exact(2).for_each(|p| {
                // 16-bit grey to 8 bits by its high byte, as cv_bridge's mono16 -> mono8.
                let v = if big_endian { p[0] } else { p[1] };
                out.extend([v; 3])
            }),
        }
    }
    Ok(RgbImage {
        width,
        height,
        data: out,
    })
}

fn compressed_to_rgb(format: &str, data: &[u8]) -> Result<RgbImage, String> {
    // image_transport writes "jpeg", "png", or "bgr8; jpeg compressed bgr8".
    let lower = format.to_ascii_lowercase();
    let kind = if lower.contains("png") {
        image::ImageFormat::Png
    } else if lower.contains("jpeg") || lower.contains("jpg") {
        image::ImageFormat::Jpeg
    } else {
        image::guess_format(data)
            .map_err(|_| format!("compressed image format {format:?} is neither JPEG nor PNG"))?
    };
    let img = image::load_from_memory_with_format(data, kind)
        .map_err(|e| format!("cannot decode the {kind:?} image ({format:?}): {e}"))?;
    // A 16-bit PNG keeps its high byte, as the raw mono16 path does.
    let rgb = img.into_rgb8();
    Ok(RgbImage {
        width: rgb.width(),
        height: rgb.height(),
        data: rgb.into_raw(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raw_encodings_give_the_same_rgb() {
        // Two pixels, (10, 20, 30) and (200, 100, 0), with 3 bytes of row padding.
        let rgb = [10u8, 20, 30, 200, 100, 0];
        let want = RgbImage {
            width: 2,
            height: 1,
            data: rgb.to_vec(),
        };
        let cases: [(&str, Vec<u8>); 4] = [
            ("rgb8", vec![10, 20, 30, 200, 100, 0, 9, 9, 9]),
            ("bgr8", vec![30, 20, 10, 0, 100, 200, 9, 9, 9]),
            ("rgba8", vec![10, 20, 30, 255, 200, 100, 0, 255, 9, 9, 9]),
            ("bgra8", vec![30, 20, 10, 255, 0, 100, 200, 255, 9, 9, 9]),
        ];
        for (enc, data) in cases {
            let step = data.len() as u32;
            assert_eq!(
                raw_to_rgb(2, 1, enc, false, step, &data).unwrap(),
                want,
                "{enc}"
            );
        }
        let mono16 = raw_to_rgb(2, 1, "mono16", false, 4, &[0x34, 0x12, 0xff, 0xab]).unwrap();
        assert_eq!(mono16.data, vec![0x12, 0x12, 0x12, 0xab, 0xab, 0xab]);
        let mono16_be = raw_to_rgb(2, 1, "mono16", true, 4, &[0x12, 0x34, 0xab, 0xff]).unwrap();
        assert_eq!(mono16_be.data, mono16.data);
        let err = raw_to_rgb(2, 2, "rgb8", false, 6, &rgb).unwrap_err();
        assert!(err.contains("truncated"), "{err}");
        let err = raw_to_rgb(2, 1, "yuv422", false, 4, &rgb).unwrap_err();
        assert!(err.contains("yuv422"), "{err}");
    }
}
