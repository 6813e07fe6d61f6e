//! Loading one frame's files: a Velodyne scan and a camera PNG.

use liploc_core::frames::RgbImage;
use liploc_core::{Error, Result};
use liploc_io::error::read_file;
use std::path::Path;

/// A scan as read from a `.bin`: finite (x, y, z, reflectance) points, and how many
/// points were dropped for NaN or infinite coordinates.
#[derive(Debug, Clone, PartialEq)]
pub struct Scan {
    pub points: Vec<[f32; 4]>,
    pub non_finite_dropped: usize,
}

/// Read a KITTI Velodyne `.bin`: little-endian float32 records of x, y, z, reflectance.
pub fn read_scan(path: &Path) -> Result<Scan> {
    parse_scan(path, &read_file(path)?)
}

/// Parse the bytes of a Velodyne `.bin` read from `path` (named in errors).
pub fn parse_scan(path: &Path, bytes: &[u8]) -> Result<Scan> {
    if bytes.is_empty() {
        return Err(Error::invalid(
            path,
            "the scan file is empty (0 bytes); restore it from the dataset",
        ));
    }
    if !bytes.len().is_multiple_of(16) {
        return Err(Error::invalid(
            path,
            format!(
                "size {} bytes is not a multiple of 16 (float32 x, y, z, reflectance); truncated?",
                bytes.len()
            ),
        ));
    }
    let mut points = Vec::with_capacity(bytes.len() / 16);
    let mut dropped = 0;
    for rec in bytes.chunks_exact(16) {
        let f = |i: usize| f32::from_le_bytes([rec[i], rec[i + 1], rec[i + 2], rec[i + 3]]);
        let p = [f(0), f(4), f(8), f(12)];
        if p[0].is_finite() && p[1].is_finite() && p[2].is_finite() {
            points.push(p);
        } else {
            dropped += 1;
        }
    }
    Ok(Scan {
        points,
        non_finite_dropped: dropped,
    })
}

/// Decode a camera image (PNG) to RGB8, whatever its size or channel layout.
pub fn read_image(path: &Path) -> Result<RgbImage> {
    decode_image(path, &read_file(path)?)
}

/// Decode the bytes of a PNG read from `path` (named in errors) to RGB8.
pub fn decode_image(path: &Path, bytes: &[u8]) -> Result<RgbImage> {
    decode_image_as(path, bytes, image::ImageFormat::Png)
}

/// Decode the bytes of an 8-bit image of `format` (PNG, JPEG) read from `path` (named in
/// errors) to RGB8, grey and alpha converted: camera images of the datasets and of a
/// user's folder alike.
pub fn decode_image_as(path: &Path, bytes: &[u8], format: image::ImageFormat) -> Result<RgbImage> {
    let name = match format {
        image::ImageFormat::Png => "PNG",
        image::ImageFormat::Jpeg => "JPEG",
        _ => "image",
    };
    let img = image::load_from_memory_with_format(bytes, format)
        .map_err(|e| Error::invalid(path, format!("cannot decode {name}: {e}")))?;
    // Camera images are 8-bit; a deeper image is not one of them.
    if img.color().bytes_per_pixel() / img.color().channel_count() != 1 {
        return Err(Error::invalid(
            path,
            format!(
                "a {:?} {name}; camera images are 8 bits per channel",
                img.color()
            ),
        ));
    }
    let img = img.into_rgb8();
    Ok(RgbImage {
        width: img.width(),
        height: img.height(),
        data: img.into_raw(),
    })
}

/// Image size (width, height) from the PNG header, without decoding.
pub fn read_image_size(path: &Path) -> Result<(u32, u32)> {
    image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .into_dimensions()
        .map_err(|e| Error::invalid(path, format!("cannot read image header: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scan_size_and_non_finite_points() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000000.bin");
        let mut bytes = Vec::new();
        for v in [
            1.0f32,
            2.0,
            3.0,
            0.5,
            f32::NAN,
            0.0,
            0.0,
            0.1,
            4.0,
            f32::INFINITY,
            1.0,
            0.2,
        ] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(&p, &bytes).unwrap();
        let scan = read_scan(&p).unwrap();
        assert_eq!(scan.points, vec![[1.0, 2.0, 3.0, 0.5]]);
        assert_eq!(scan.non_finite_dropped, 2);
        std::fs::write(&p, &bytes[..bytes.len() - 3]).unwrap();
        let err = read_scan(&p).err().unwrap().to_string();
        assert!(
            err.contains("000000.bin") && err.contains("multiple of 16"),
            "{err}"
        );
    }

    #[test]
    fn corrupt_png_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("000003.png");
        std::fs::write(&p, b"\x89PNG\r\n\x1a\nnot really").unwrap();
        let err = read_image(&p).err().unwrap().to_string();
        assert!(err.contains("000003.png") && err.contains("PNG"), "{err}");
    }
}
