//! `sensor_msgs/PointCloud2` to points: any field layout (x, y, z as float32 or float64,
//! any integer or float intensity, padding between fields and at the end of a point or a
//! row), either byte order, organised (height > 1) or not; points with a NaN or
//! infinite coordinate are dropped and counted, as the KITTI reader does.

use crate::msg::{Header, PointCloud2, PointField};
use crate::wire::Encoding;

/// A decoded cloud, before its points are read out.
#[derive(Debug, Clone, PartialEq)]
pub struct Cloud {
    pub stamp_ns: i64,
    pub frame_id: String,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: Vec<u8>,
}

/// Points as the range projection takes them, `[x, y, z, intensity]` (intensity 0 when
/// the cloud has none), and how many were dropped for a non-finite coordinate.
#[derive(Debug, Clone, PartialEq)]
pub struct Points {
    pub points: Vec<[f32; 4]>,
    pub non_finite_dropped: usize,
    /// Each kept point's ring (beam) number, when the cloud has a `ring` field (Velodyne,
    /// Ouster, Hesai drivers; `channel` or `laser_id` in some).
    pub rings: Option<Vec<u32>>,
}

impl<H: Header> From<PointCloud2<H>> for Cloud {
    fn from(m: PointCloud2<H>) -> Self {
        Cloud {
            stamp_ns: m.header.stamp_ns(),
            frame_id: m.header.frame_id().to_string(),
            height: m.height,
            width: m.width,
            fields: m.fields,
            is_bigendian: m.is_bigendian,
            point_step: m.point_step,
            row_step: m.row_step,
            data: m.data,
        }
    }
}

pub fn decode_cloud(encoding: Encoding, bytes: &[u8]) -> Result<Cloud, String> {
    crate::decode_stamped!(PointCloud2, encoding, bytes)
}

/// The byte size of a `PointField` datatype.
pub fn datatype_size(datatype: u8) -> Option<usize> {
    match datatype {
        1 | 2 => Some(1),
        3 | 4 => Some(2),
        5..=7 => Some(4),
        8 => Some(8),
        _ => None,
    }
}

/// Reads one field of a point as f64.
#[derive(Debug, Clone, Copy)]
struct FieldReader {
    offset: usize,
    datatype: u8,
    big_endian: bool,
}

impl FieldReader {
    #[inline]
    fn read(&self, point: &[u8]) -> f64 {
        let b = &point[self.offset..];
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let bytes: [u8; $n] = b[..$n].try_into().expect("checked against point_step");
                if self.big_endian {
                    <$t>::from_be_bytes(bytes) as f64
                } else {
                    <$t>::from_le_bytes(bytes) as f64
                }
            }};
        }
        match self.datatype {
            1 => b[0] as i8 as f64,
            2 => b[0] as f64,
            3 => num!(i16, 2),
            4 => num!(u16, 2),
            5 => num!(i32, 4),
            6 => num!(u32, 4),
            7 => num!(f32, 4),
            _ => num!(f64, 8),
        }
    }
}

impl Cloud {
    fn field(&self, names: &[&str]) -> Result<Option<FieldReader>, String> {
        let Some(f) = self
            .fields
            .iter()
            .find(|f| names.contains(&f.name.as_str()))
        else {
            return Ok(None);
        };
        let size = datatype_size(f.datatype)
            .ok_or_else(|| format!("field {} has unknown datatype {}", f.name, f.datatype))?;
        if f.offset as usize + size > self.point_step as usize {
            return Err(format!(
                "field {} (offset {}, {size} bytes) does not fit in point_step {}",
                f.name, f.offset, self.point_step
            ));
        }
        Ok(Some(FieldReader {
            offset: f.offset as usize,
            datatype: f.datatype,
            big_endian: self.is_bigendian,
        }))
    }

    /// The field names, for messages that name what a cloud has.
    pub fn field_names(&self) -> Vec<&str> {
        self.fields.iter().map(|f| f.name.as_str()).collect()
    }

    /// Read the points out. Fails on a cloud without x, y, z or with a data array shorter
    /// than its size says.
    pub fn points(&self) -> Result<Points, String> {
        let coord = |n: &str| {
            self.field(&[n])?
                .ok_or_else(|| format!("no {n} field (fields: {})", self.field_names().join(", ")))
        };
        let (x, y, z) = (coord("x")?, coord("y")?, coord("z")?);
        let intensity = self.field(&["intensity", "reflectivity", "i"])?;
        let ring = self.field(&["ring", "channel", "laser_id"])?;
        let (step, row_step) = (self.point_step as usize, self.row_step as usize);
        let (width, height) = (self.width as usize, self.height as usize);
        if step == 0 {
            return Err("point_step is 0".into());
        }
        if row_step < width * step {
            return Err(format!(
                "row_step {row_step} is less than width {width} x point_step {step}"
            ));
        }
        let need = if height == 0 {
            0
        } else {
            (height - 1) * row_step + width * step
        };
        if self.data.len() < need {
            return Err(format!(
                "data has {} bytes but {height} rows of {width} points need {need}: truncated",
                self.data.len()
            ));
        }
        let mut points = Vec::with_capacity(width * height);
        let mut rings = ring.map(|_| Vec::with_capacity(width * height));
        let mut dropped = 0;
        for row in 0..height {
            let row_data = &self.data[row * row_step..];
            for col in 0..width {
                let p = &row_data[col * step..(col + 1) * step];
                let (px, py, pz) = (x.read(p) as f32, y.read(p) as f32, z.read(p) as f32);
                if px.is_finite() && py.is_finite() && pz.is_finite() {
                    let i = intensity.map_or(0.0, |f| f.read(p) as f32);
                    points.push([px, py, pz, i]);
                    if let (Some(rings), Some(f)) = (rings.as_mut(), ring) {
                        rings.push(f.read(p).max(0.0) as u32);
                    }
                } else {
                    dropped += 1;
                }
            }
        }
        Ok(Points {
            points,
            non_finite_dropped: dropped,
            rings,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn field(name: &str, offset: u32, datatype: u8) -> PointField {
        PointField {
            name: name.into(),
            offset,
            datatype,
            count: 1,
        }
    }

    /// An organised 2 x 2 cloud, big-endian, float64 coordinates, a uint16 intensity,
    /// 4 bytes of padding per point and 8 per row; one point NaN.
    #[test]
    fn any_layout_reads_the_same_points() {
        let step = 8 * 3 + 2 + 4; // x y z f64, intensity u16, padding
        let row_step = 2 * step + 8;
        let pts = [
            [1.5f64, -2.0, 0.25, 7.0],
            [f64::NAN, 1.0, 1.0, 1.0],
            [3.0, 4.0, -5.0, 65535.0],
            [0.0, 0.0, 0.0, 0.0],
        ];
        let mut data = vec![0xAAu8; 2 * row_step];
        for (k, p) in pts.iter().enumerate() {
            let base = (k / 2) * row_step + (k % 2) * step;
            for (j, v) in p[..3].iter().enumerate() {
                data[base + 8 * j..base + 8 * j + 8].copy_from_slice(&v.to_be_bytes());
            }
            data[base + 24..base + 26].copy_from_slice(&(p[3] as u16).to_be_bytes());
        }
        let cloud = Cloud {
            stamp_ns: 0,
            frame_id: "lidar".into(),
            height: 2,
            width: 2,
            fields: vec![
                field("x", 0, 8),
                field("y", 8, 8),
                field("z", 16, 8),
                field("intensity", 24, 4),
            ],
            is_bigendian: true,
            point_step: step as u32,
            row_step: row_step as u32,
            data,
        };
        let out = cloud.points().unwrap();
        assert_eq!(out.non_finite_dropped, 1);
        assert_eq!(
            out.points,
            vec![
                [1.5, -2.0, 0.25, 7.0],
                [3.0, 4.0, -5.0, 65535.0],
                [0.0, 0.0, 0.0, 0.0]
            ]
        );
        let mut short = cloud.clone();
        short.data.truncate(row_step + step);
        let err = short.points().unwrap_err();
        assert!(err.contains("truncated"), "{err}");
        let mut no_z = cloud;
        no_z.fields.retain(|f| f.name != "z");
        let err = no_z.points().unwrap_err();
        assert!(
            err.contains("no z field") && err.contains("intensity"),
            "{err}"
        );
    }
}
