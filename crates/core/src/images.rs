//! The two images of a frame, as liploc holds them in memory.

/// A range image: row-major, metres, 0 where no point landed.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeImage {
    pub width: u32,
    pub height: u32,
    pub range_m: Vec<f32>,
}

impl RangeImage {
    pub fn zeros(width: u32, height: u32) -> Self {
        Self {
            width,
            height,
            range_m: vec![0.0; (width * height) as usize],
        }
    }
    pub fn at(&self, row: u32, col: u32) -> f32 {
        self.range_m[(row * self.width + col) as usize]
    }
    /// Fraction of pixels holding a return.
    pub fn valid_fraction(&self) -> f64 {
        let valid = self.range_m.iter().filter(|&&r| r > 0.0).count();
        valid as f64 / self.range_m.len().max(1) as f64
    }
}

/// An 8-bit RGB image, row-major, interleaved.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}
