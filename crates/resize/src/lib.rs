//! Resampling of 8-bit images, interleaved channels, row-major.
//!
//! [`linear_u8`] is OpenCV's `cv2.resize(..., interpolation=cv2.INTER_LINEAR)` on `uint8`
//! images, which the authors' release applies to camera images and to the 8-bit range
//! image at load time: pixel centres aligned (`src = (dst + 0.5) * scale - 0.5`), no
//! antialiasing whatever the scale, edges clamped, and OpenCV's fixed-point arithmetic
//! (11-bit weights, rounded as OpenCV rounds), so that the result matches it byte for byte.
//! Matching it matters because the authors' weights were trained on exactly these inputs.
//!
//! [`CameraResize`] names the two rules a camera image is brought to the frames' camera
//! size by ([`resize_rgb8`]): preprocessing applies it to dataset images, and
//! liploc-localize to new images, by the rule the checkpoint's frames were made with.

/// How a camera image is resized to the frames' camera size (the aspect ratio is not
/// kept: the whole image is stretched, nothing cropped).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraResize {
    /// The release's: OpenCV's INTER_LINEAR on the 8-bit image (no antialiasing), byte
    /// for byte; what the authors' weights were trained on.
    Release,
    /// A triangle filter as wide as the scale (antialiased).
    Antialias,
}

liploc_core::named!(
    CameraResize,
    "camera resize",
    Release => "release": "OpenCV's INTER_LINEAR on the 8-bit image, as the release",
    Antialias => "antialias": "antialiased triangle filter",
);

impl CameraResize {
    pub fn describe(self) -> &'static str {
        match self {
            CameraResize::Release => {
                "OpenCV INTER_LINEAR on uint8 (the release's cv2.resize), aspect not kept"
            }
            CameraResize::Antialias => "antialiased triangle filter, aspect not kept",
        }
    }
}

/// An interleaved RGB image of `width` x `height` resized to `out_width` x `out_height`
/// by `rule` (a copy when the size is already right).
pub fn resize_rgb8(
    data: &[u8],
    width: u32,
    height: u32,
    out_width: u32,
    out_height: u32,
    rule: CameraResize,
) -> Vec<u8> {
    assert_eq!(data.len(), (width * height * 3) as usize, "RGB bytes");
    if (width, height) == (out_width, out_height) {
        return data.to_vec();
    }
    match rule {
        CameraResize::Release => linear_u8(
            data,
            3,
            width as usize,
            height as usize,
            out_width as usize,
            out_height as usize,
        ),
        CameraResize::Antialias => {
            let buf = image::RgbImage::from_raw(width, height, data.to_vec())
                .expect("width*height*3 bytes");
            image::imageops::resize(
                &buf,
                out_width,
                out_height,
                image::imageops::FilterType::Triangle,
            )
            .into_raw()
        }
    }
}

/// OpenCV's fixed-point weight scale for INTER_LINEAR (`INTER_RESIZE_COEF_BITS` = 11).
const COEF_BITS: u32 = 11;
const COEF_SCALE: f32 = (1 << COEF_BITS) as f32;

/// For each destination index along one axis: the source index below its centre (may be
/// -1 or past the end) and its fraction, as OpenCV computes them (the scale kept as
/// 1 / (dst / src) in double, each position in float).
fn positions(src_len: usize, dst_len: usize) -> Vec<(i64, f32)> {
    let scale = 1.0 / (dst_len as f64 / src_len as f64);
    (0..dst_len)
        .map(|d| {
            let f = ((d as f64 + 0.5) * scale - 0.5) as f32;
            let s = f.floor();
            (s as i64, f - s)
        })
        .collect()
}

/// The two 11-bit weights of a fraction: `saturate_cast<short>` rounds half to even.
fn weights(frac: f32) -> [i32; 2] {
    [
        ((1.0 - frac) * COEF_SCALE).round_ties_even() as i32,
        (frac * COEF_SCALE).round_ties_even() as i32,
    ]
}

/// `cv2.resize(src, (dst_w, dst_h), interpolation=cv2.INTER_LINEAR)` for a `uint8` image
/// of `channels` interleaved channels.
pub fn linear_u8(
    src: &[u8],
    channels: usize,
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
) -> Vec<u8> {
    assert_eq!(src.len(), channels * src_w * src_h, "image size");
    assert!(
        src_w > 0 && src_h > 0 && dst_w > 0 && dst_h > 0,
        "empty image"
    );
    if (src_w, src_h) == (dst_w, dst_h) {
        return src.to_vec();
    }
    // Columns: a position left of the first pixel or at/after the last takes that pixel
    // whole (OpenCV resets the fraction there).
    let xs: Vec<(usize, usize, [i32; 2])> = positions(src_w, dst_w)
        .into_iter()
        .map(|(s, f)| {
            let (s, f) = if s < 0 {
                (0, 0.0)
            } else if s >= src_w as i64 - 1 {
                (src_w as i64 - 1, 0.0)
            } else {
                (s, f)
            };
            let s = s as usize;
            (s, (s + 1).min(src_w - 1), weights(f))
        })
        .collect();
    let row_len = dst_w * channels;
    // Horizontal pass of one source row: exact integers (value * 2^11).
    let hrow = |y: usize| -> Vec<i32> {
        let row = &src[y * src_w * channels..(y + 1) * src_w * channels];
        let mut out = Vec::with_capacity(row_len);
        for &(s0, s1, [w0, w1]) in &xs {
            for c in 0..channels {
                out.push(row[s0 * channels + c] as i32 * w0 + row[s1 * channels + c] as i32 * w1);
            }
        }
        out
    };
    let clip = |y: i64| y.clamp(0, src_h as i64 - 1) as usize;
    let mut dst = Vec::with_capacity(row_len * dst_h);
    for (sy, fy) in positions(src_h, dst_h) {
        // Rows: clipped into the image, the weights kept as computed.
        let [b0, b1] = weights(fy);
        let (r0, r1) = (hrow(clip(sy)), hrow(clip(sy + 1)));
        dst.extend(r0.iter().zip(&r1).map(|(&a, &b)| vertical(a, b, b0, b1)));
    }
    dst
}

/// The vertical blend of two horizontally filtered values with 11-bit weights, rounded
/// as OpenCV's vectorised 8-bit path does: both products taken to 16-bit precision, then
/// (sum + 2) >> 2.
fn vertical(s0: i32, s1: i32, b0: i32, b1: i32) -> u8 {
    let v = (((s0 >> 4) * b0) >> 16) + (((s1 >> 4) * b1) >> 16) + 2;
    (v >> 2).clamp(0, 255) as u8
}
