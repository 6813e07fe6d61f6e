//! The world: objects (boxes, ellipsoids) with materials, the ground (roads, markings,
//! sidewalks, grass), and a uniform 2-D grid over the ground plane that rays walk
//! through cell by cell (a DDA), so a ray only tests the objects near its path.

use crate::geometry::{Shape, V3};
use crate::rng::{hash, unit, value_noise};

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surface {
    Plain,
    /// Building facade: rows of windows per floor.
    Facade {
        floor_height_m: f64,
        window_width_m: f64,
        window_spacing_m: f64,
        window_colour: [f64; 3],
        /// Ground floor without windows up to this height (shops, garages).
        plinth_m: f64,
    },
    Foliage,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub albedo: [f64; 3],
    /// LiDAR reflectance in [0, 1].
    pub reflectance: f64,
    pub surface: Surface,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Building,
    Tree,
    Pole,
    Wall,
    Car,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    pub shape: Shape,
    pub material: Material,
    pub kind: Kind,
}

/// Street network on the ground: straight streets along x = xs[i] and y = ys[j].
#[derive(Debug, Clone, PartialEq)]
pub struct Ground {
    pub xs: Vec<f64>,
    pub ys: Vec<f64>,
    pub road_half_width_m: f64,
    pub sidewalk_m: f64,
    /// Lane line offset from the centre line (solid edge line); 0 = none.
    pub edge_line_m: f64,
    /// Beyond the sidewalk: grass (true) or paved (false).
    pub lawn: bool,
    pub seed: u64,
    pub asphalt: [f64; 3],
    pub grass: [f64; 3],
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GroundClass {
    Asphalt,
    Marking,
    Sidewalk,
    Grass,
    Paved,
}

fn nearest(lines: &[f64], v: f64) -> f64 {
    lines
        .iter()
        .map(|&l| v - l)
        .fold(f64::INFINITY, |a, d| if d.abs() < a.abs() { d } else { a })
}

impl Ground {
    /// A plain asphalt plane (test scenes).
    pub fn plain() -> Self {
        Ground {
            xs: vec![],
            ys: vec![],
            road_half_width_m: 0.0,
            sidewalk_m: 0.0,
            edge_line_m: 0.0,
            lawn: false,
            seed: 0,
            asphalt: [0.3, 0.3, 0.32],
            grass: [0.3, 0.5, 0.2],
        }
    }

    pub fn class_at(&self, x: f64, y: f64) -> GroundClass {
        if self.xs.is_empty() && self.ys.is_empty() {
            return GroundClass::Asphalt;
        }
        let dx = nearest(&self.xs, x); // distance from a street along y
        let dy = nearest(&self.ys, y); // distance from a street along x
        let rw = self.road_half_width_m;
        let on_ns = dx.abs() < rw;
        let on_ew = dy.abs() < rw;
        if on_ns && on_ew {
            return GroundClass::Asphalt; // junction
        }
        if on_ns || on_ew {
            let (across, along) = if on_ns { (dx, y) } else { (dy, x) };
            let near_junction = if on_ns {
                dy.abs() < rw + 4.0
            } else {
                dx.abs() < rw + 4.0
            };
            let dashed_centre = across.abs() < 0.08 && along.rem_euclid(9.0) < 3.0;
            let edge = self.edge_line_m > 0.0 && (across.abs() - self.edge_line_m).abs() < 0.08;
            if !near_junction && (dashed_centre || edge) {
                return GroundClass::Marking;
            }
            return GroundClass::Asphalt;
        }
        let d = dx.abs().min(dy.abs());
        if d < rw + self.sidewalk_m {
            GroundClass::Sidewalk
        } else if self.lawn {
            GroundClass::Grass
        } else {
            GroundClass::Paved
        }
    }

    /// Albedo and LiDAR reflectance of the ground at (x, y).
    pub fn material_at(&self, x: f64, y: f64) -> ([f64; 3], f64) {
        let n = value_noise(self.seed, x * 0.7, y * 0.7) * 0.6
            + value_noise(self.seed ^ 1, x * 3.1, y * 3.1) * 0.4;
        let vary =
            |c: [f64; 3], amp: f64| c.map(|v| (v * (1.0 - amp + 2.0 * amp * n)).clamp(0.0, 1.0));
        match self.class_at(x, y) {
            GroundClass::Asphalt => (vary(self.asphalt, 0.12), 0.08),
            GroundClass::Marking => ([0.85, 0.85, 0.8], 0.6),
            GroundClass::Sidewalk => {
                // Paving slabs: a faint grid.
                let joint = (x.rem_euclid(1.5) < 0.05) || (y.rem_euclid(1.5) < 0.05);
                (
                    vary(
                        if joint {
                            [0.45, 0.44, 0.42]
                        } else {
                            [0.6, 0.58, 0.55]
                        },
                        0.08,
                    ),
                    0.2,
                )
            }
            GroundClass::Grass => (vary(self.grass, 0.3), 0.35),
            GroundClass::Paved => (vary([0.52, 0.5, 0.47], 0.15), 0.18),
        }
    }
}

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Target {
    Object(u32),
    Ground,
    Sky,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    pub normal: V3,
    pub target: Target,
}

/// The ground plane z = 0 if the ray meets it before `t_max`, otherwise sky.
fn sky_or_ground(o: V3, d: V3, t_max: f64) -> Hit {
    let up = V3::new(0.0, 0.0, 1.0);
    let tg = if d.z < 0.0 { -o.z / d.z } else { f64::INFINITY };
    if tg > 1e-9 && tg < t_max {
        Hit {
            t: tg,
            normal: up,
            target: Target::Ground,
        }
    } else {
        Hit {
            t: t_max,
            normal: up,
            target: Target::Sky,
        }
    }
}

pub struct World {
    pub objects: Vec<Object>,
    pub ground: Ground,
    grid_origin: (f64, f64),
    cell_m: f64,
    nx: usize,
    ny: usize,
    cell_start: Vec<u32>,
    cell_items: Vec<u32>,
    max_height_m: f64,
}

impl World {
    pub fn new(objects: Vec<Object>, ground: Ground) -> Self {
        let cell_m = 8.0;
        let mut b = [
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut max_h: f64 = 0.0;
        for o in &objects {
            let (ob, top) = o.shape.bounds();
            b = [
                b[0].min(ob[0]),
                b[1].min(ob[1]),
                b[2].max(ob[2]),
                b[3].max(ob[3]),
            ];
            max_h = max_h.max(top);
        }
        if objects.is_empty() {
            b = [0.0, 0.0, 1.0, 1.0];
        }
        let origin = (b[0] - 1.0, b[1] - 1.0);
        let nx = (((b[2] + 1.0 - origin.0) / cell_m).ceil() as usize).max(1);
        let ny = (((b[3] + 1.0 - origin.1) / cell_m).ceil() as usize).max(1);
        let mut per_cell: Vec<Vec<u32>> = vec![Vec::new(); nx * ny];
        for (i, o) in objects.iter().enumerate() {
            let (ob, _) = o.shape.bounds();
            let cx0 = ((ob[0] - origin.0) / cell_m).floor() as usize;
            let cy0 = ((ob[1] - origin.1) / cell_m).floor() as usize;
            let cx1 = (((ob[2] - origin.0) / cell_m).floor() as usize).min(nx - 1);
            let cy1 = (((ob[3] - origin.1) / cell_m).floor() as usize).min(ny - 1);
            for cy in cy0..=cy1 {
                for cx in cx0..=cx1 {
                    per_cell[cy * nx + cx].push(i as u32);
                }
            }
        }
        let mut cell_start = Vec::with_capacity(nx * ny + 1);
        let mut cell_items = Vec::new();
        for c in &per_cell {
            cell_start.push(cell_items.len() as u32);
            cell_items.extend_from_slice(c);
        }
        cell_start.push(cell_items.len() as u32);
        World {
            objects,
            ground,
            grid_origin: origin,
            cell_m,
            nx,
            ny,
            cell_start,
            cell_items,
            max_height_m: max_h,
        }
    }

    /// Nearest hit along `o + t d` for t in (0, t_max); `d` must be unit length.
    pub fn trace(&self, o: V3, d: V3, t_max: f64) -> Hit {
        let mut best = sky_or_ground(o, d, t_max);
        let inv = V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        self.walk(o, d, &mut |idx| {
            let obj = &self.objects[idx as usize];
            if let Some((t, n)) = obj.shape.hit(o, d, inv, 1e-6, best.t) {
                if t < best.t {
                    best = Hit {
                        t,
                        normal: n,
                        target: Target::Object(idx),
                    };
                }
            }
            best.t
        });
        best
    }

    /// [`World::trace`] without the grid: every object tested. The reference the grid
    /// walk is checked against, and the baseline of the render benchmark.
    pub fn trace_brute_force(&self, o: V3, d: V3, t_max: f64) -> Hit {
        let mut best = sky_or_ground(o, d, t_max);
        let inv = V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        for (i, obj) in self.objects.iter().enumerate() {
            if let Some((t, n)) = obj.shape.hit(o, d, inv, 1e-6, best.t) {
                best = Hit {
                    t,
                    normal: n,
                    target: Target::Object(i as u32),
                };
            }
        }
        best
    }

    /// True if anything blocks `o + t d` for t in (0, t_max) (shadow rays).
    pub fn occluded(&self, o: V3, d: V3, t_max: f64) -> bool {
        if d.z < 0.0 && -o.z / d.z < t_max {
            return true;
        }
        let mut blocked = false;
        let inv = V3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        self.walk(o, d, &mut |idx| {
            if !blocked
                && self.objects[idx as usize]
                    .shape
                    .hit(o, d, inv, 1e-6, t_max)
                    .is_some()
            {
                blocked = true;
            }
            if blocked {
                0.0
            } else {
                t_max
            }
        });
        blocked
    }

    /// Visit the objects of every grid cell the ray crosses, nearest cell first. `visit`
    /// returns the current nearest hit distance; the walk stops once that lies before the
    /// next cell.
    fn walk(&self, o: V3, d: V3, visit: &mut impl FnMut(u32) -> f64) {
        let (gx, gy) = self.grid_origin;
        let (w, h) = (self.nx as f64 * self.cell_m, self.ny as f64 * self.cell_m);
        // Clip the ray to the grid's XY extent.
        let mut t0: f64 = 0.0;
        let mut t1: f64 = f64::INFINITY;
        for (oc, dc, lo, hi) in [(o.x, d.x, gx, gx + w), (o.y, d.y, gy, gy + h)] {
            if dc.abs() < 1e-12 {
                if oc < lo || oc > hi {
                    return;
                }
            } else {
                let (a, b) = ((lo - oc) / dc, (hi - oc) / dc);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        if t0 > t1 {
            return;
        }
        let px = o.x + d.x * t0;
        let py = o.y + d.y * t0;
        let mut cx = (((px - gx) / self.cell_m).floor() as i64).clamp(0, self.nx as i64 - 1);
        let mut cy = (((py - gy) / self.cell_m).floor() as i64).clamp(0, self.ny as i64 - 1);
        let step_x = if d.x > 0.0 { 1 } else { -1 };
        let step_y = if d.y > 0.0 { 1 } else { -1 };
        let next_boundary =
            |c: i64, step: i64, g: f64| g + (c + i64::from(step > 0)) as f64 * self.cell_m;
        let mut t_next_x = if d.x.abs() < 1e-12 {
            f64::INFINITY
        } else {
            (next_boundary(cx, step_x, gx) - o.x) / d.x
        };
        let mut t_next_y = if d.y.abs() < 1e-12 {
            f64::INFINITY
        } else {
            (next_boundary(cy, step_y, gy) - o.y) / d.y
        };
        let dt_x = if d.x.abs() < 1e-12 {
            f64::INFINITY
        } else {
            self.cell_m / d.x.abs()
        };
        let dt_y = if d.y.abs() < 1e-12 {
            f64::INFINITY
        } else {
            self.cell_m / d.y.abs()
        };
        // Nearest hit so far; kept across cells, since an object spans several.
        let mut nearest = f64::INFINITY;
        loop {
            let cell = cy as usize * self.nx + cx as usize;
            let t_exit = t_next_x.min(t_next_y);
            let (a, b) = (
                self.cell_start[cell] as usize,
                self.cell_start[cell + 1] as usize,
            );
            for &idx in &self.cell_items[a..b] {
                nearest = visit(idx);
            }
            if nearest <= t_exit {
                return;
            }
            // Above every object and climbing: nothing more to hit.
            if d.z >= 0.0 && o.z + d.z * t_exit > self.max_height_m {
                return;
            }
            if d.z < 0.0 && o.z + d.z * t_exit < 0.0 {
                return; // below ground: the ground hit is nearer
            }
            if t_exit > t1 {
                return;
            }
            if t_next_x < t_next_y {
                cx += step_x;
                t_next_x += dt_x;
            } else {
                cy += step_y;
                t_next_y += dt_y;
            }
            if cx < 0 || cy < 0 || cx >= self.nx as i64 || cy >= self.ny as i64 {
                return;
            }
        }
    }

    /// Albedo at a hit point, with the surface pattern (windows, foliage speckle).
    pub fn albedo_at(&self, hit: &Hit, p: V3) -> ([f64; 3], f64) {
        match hit.target {
            Target::Ground => self.ground.material_at(p.x, p.y),
            Target::Sky => ([0.0; 3], 0.0),
            Target::Object(i) => {
                let m = &self.objects[i as usize].material;
                match m.surface {
                    Surface::Plain => (m.albedo, m.reflectance),
                    Surface::Foliage => {
                        let n = unit(hash(&[
                            i as u64,
                            (p.x * 4.0) as i64 as u64,
                            (p.y * 4.0) as i64 as u64,
                            (p.z * 4.0) as i64 as u64,
                        ]));
                        (m.albedo.map(|c| c * (0.75 + 0.5 * n)), m.reflectance)
                    }
                    Surface::Facade {
                        floor_height_m,
                        window_width_m,
                        window_spacing_m,
                        window_colour,
                        plinth_m,
                    } => {
                        if hit.normal.z.abs() > 0.5 {
                            return (m.albedo.map(|c| c * 0.8), m.reflectance); // roof
                        }
                        let along = if hit.normal.x.abs() > 0.5 { p.y } else { p.x };
                        let in_col = (along.rem_euclid(window_spacing_m)) < window_width_m;
                        let f = (p.z - plinth_m).rem_euclid(floor_height_m) / floor_height_m;
                        let in_row = p.z > plinth_m && (0.3..0.8).contains(&f);
                        if in_col && in_row {
                            (window_colour, 0.05) // glass returns little light
                        } else {
                            (m.albedo, m.reflectance)
                        }
                    }
                }
            }
        }
    }
}
