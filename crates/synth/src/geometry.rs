//! Primitives the world is made of (axis-aligned boxes and ellipsoids), and ray tests.

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct V3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl V3 {
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }
    pub fn dot(self, o: V3) -> f64 {
        self.x * o.x + self.y * o.y + self.z * o.z
    }
    pub fn norm(self) -> f64 {
        self.dot(self).sqrt()
    }
    pub fn normalized(self) -> V3 {
        self * (1.0 / self.norm())
    }
}

impl std::ops::Add for V3 {
    type Output = V3;
    fn add(self, o: V3) -> V3 {
        V3::new(self.x + o.x, self.y + o.y, self.z + o.z)
    }
}
impl std::ops::Sub for V3 {
    type Output = V3;
    fn sub(self, o: V3) -> V3 {
        V3::new(self.x - o.x, self.y - o.y, self.z - o.z)
    }
}
impl std::ops::Mul<f64> for V3 {
    type Output = V3;
    fn mul(self, s: f64) -> V3 {
        V3::new(self.x * s, self.y * s, self.z * s)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned box from `min` to `max`.
    Box { min: V3, max: V3 },
    /// Axis-aligned ellipsoid (tree crowns).
    Ellipsoid { center: V3, radii: V3 },
}

impl Shape {
    /// XY footprint bounds (min x, min y, max x, max y) and top height.
    pub fn bounds(&self) -> ([f64; 4], f64) {
        match *self {
            Shape::Box { min, max } => ([min.x, min.y, max.x, max.y], max.z),
            Shape::Ellipsoid {
                center: c,
                radii: r,
            } => ([c.x - r.x, c.y - r.y, c.x + r.x, c.y + r.y], c.z + r.z),
        }
    }

    /// Nearest intersection with t in (t_min, t_max): (t, outward normal).
    #[inline]
    pub fn hit(&self, o: V3, d: V3, inv: V3, t_min: f64, t_max: f64) -> Option<(f64, V3)> {
        match *self {
            Shape::Box { min, max } => {
                let (tx1, tx2) = ((min.x - o.x) * inv.x, (max.x - o.x) * inv.x);
                let (ty1, ty2) = ((min.y - o.y) * inv.y, (max.y - o.y) * inv.y);
                let (tz1, tz2) = ((min.z - o.z) * inv.z, (max.z - o.z) * inv.z);
                let (nx, fx) = (tx1.min(tx2), tx1.max(tx2));
                let (ny, fy) = (ty1.min(ty2), ty1.max(ty2));
                let (nz, fz) = (tz1.min(tz2), tz1.max(tz2));
                let t_near = nx.max(ny).max(nz);
                let t_far = fx.min(fy).min(fz);
                if t_near > t_far || t_far <= t_min || t_near >= t_max || t_near <= t_min {
                    return None;
                }
                let n = if t_near == nx {
                    V3::new(-d.x.signum(), 0.0, 0.0)
                } else if t_near == ny {
                    V3::new(0.0, -d.y.signum(), 0.0)
                } else {
                    V3::new(0.0, 0.0, -d.z.signum())
                };
                Some((t_near, n))
            }
            Shape::Ellipsoid { center, radii } => {
                // Scale space so the ellipsoid becomes the unit sphere.
                let oc = o - center;
                let os = V3::new(oc.x / radii.x, oc.y / radii.y, oc.z / radii.z);
                let ds = V3::new(d.x / radii.x, d.y / radii.y, d.z / radii.z);
                let a = ds.dot(ds);
                let b = os.dot(ds);
                let c = os.dot(os) - 1.0;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= t_min || t >= t_max {
                    return None;
                }
                let p = oc + d * t;
                let n = V3::new(
                    p.x / (radii.x * radii.x),
                    p.y / (radii.y * radii.y),
                    p.z / (radii.z * radii.z),
                )
                .normalized();
                Some((t, n))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inv(d: V3) -> V3 {
        V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z)
    }

    #[test]
    fn box_and_ellipsoid_hits_by_hand() {
        let b = Shape::Box {
            min: V3::new(10.0, -1.0, 0.0),
            max: V3::new(11.0, 1.0, 3.0),
        };
        let o = V3::new(0.0, 0.0, 1.0);
        let d = V3::new(1.0, 0.0, 0.0);
        let (t, n) = b.hit(o, d, inv(d), 0.0, 100.0).unwrap();
        assert!((t - 10.0).abs() < 1e-12);
        assert_eq!(n, V3::new(-1.0, 0.0, 0.0));
        assert!(b
            .hit(
                o,
                V3::new(-1.0, 0.0, 0.0),
                inv(V3::new(-1.0, 0.0, 0.0)),
                0.0,
                100.0
            )
            .is_none());
        assert!(b.hit(o, d, inv(d), 0.0, 9.0).is_none());
        let e = Shape::Ellipsoid {
            center: V3::new(0.0, 5.0, 1.0),
            radii: V3::new(2.0, 1.0, 3.0),
        };
        let d = V3::new(0.0, 1.0, 0.0);
        let (t, n) = e.hit(o, d, inv(d), 0.0, 100.0).unwrap();
        assert!((t - 4.0).abs() < 1e-12, "{t}");
        assert!((n.y + 1.0).abs() < 1e-12);
    }
}
