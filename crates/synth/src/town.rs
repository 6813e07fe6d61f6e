//! Procedural towns. A town is a grid of streets (so routes turn at junctions, revisit
//! places and can run a stretch in the opposite direction), with buildings, trees,
//! poles, walls and parked cars along the streets.
//!
//! Distinctiveness, by design: every block draws its own building rhythm (widths, gaps,
//! setbacks), height range, facade palette entries and window style, and trees, poles and
//! fences come at irregular spacing. Colours come from a small shared palette (about a
//! dozen facade colours), so no colour names a place: a place is told apart by the
//! combination of geometry (what the LiDAR sees) and appearance (what the camera sees),
//! as on real streets. Parked cars are the part that changes between drives.

use crate::geometry::{Shape, V3};
use crate::rng::{hash, unit, Rng};
use crate::world::{Ground, Kind, Material, Object, Surface, World};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    Downtown,
    Suburb,
    Highway,
}

liploc_core::named!(
    Style,
    "style",
    Downtown => "downtown": "short blocks, buildings up to 36 m close to the road",
    Suburb => "suburb": "low houses set back behind lawns, fences and trees",
    Highway => "highway": "long blocks, a wide road, few buildings far from it",
);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Palette {
    Warm,
    Cool,
    Mixed,
}

liploc_core::named!(
    Palette,
    "palette",
    Warm => "warm": "facades in warm colours",
    Cool => "cool": "facades in cool colours",
    Mixed => "mixed": "warm and cool facades, half each",
);

/// Everything that fixes a town.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TownParams {
    pub seed: u64,
    pub style: Style,
    pub palette: Palette,
    /// Multiplies how many frontage slots get a building (1 = the style's default).
    pub density: f64,
    /// Streets per direction (the town has blocks x blocks blocks).
    pub blocks: usize,
}

impl TownParams {
    pub fn new(seed: u64, style: Style) -> Self {
        Self {
            seed,
            style,
            palette: Palette::Mixed,
            density: 1.0,
            blocks: 6,
        }
    }
}

/// Per-style numbers (metres).
struct StyleSpec {
    block: (f64, f64),
    road_half: f64,
    sidewalk: f64,
    edge_line: f64,
    building_prob: f64,
    width: (f64, f64),
    depth: (f64, f64),
    height: (f64, f64),
    setback: (f64, f64),
    gap: (f64, f64),
    tree_spacing: (f64, f64),
    pole_spacing: (f64, f64),
    fence_prob: f64,
    car_prob: f64,
    lawn: bool,
}

fn spec(style: Style) -> StyleSpec {
    match style {
        Style::Downtown => StyleSpec {
            block: (60.0, 110.0),
            road_half: 6.5,
            sidewalk: 3.0,
            edge_line: 3.5,
            building_prob: 0.85,
            width: (8.0, 28.0),
            depth: (10.0, 22.0),
            height: (8.0, 36.0),
            setback: (0.0, 2.5),
            gap: (0.0, 4.0),
            tree_spacing: (14.0, 40.0),
            pole_spacing: (22.0, 40.0),
            fence_prob: 0.1,
            car_prob: 0.55,
            lawn: false,
        },
        Style::Suburb => StyleSpec {
            block: (70.0, 120.0),
            road_half: 6.5,
            sidewalk: 2.0,
            edge_line: 0.0,
            building_prob: 0.6,
            width: (7.0, 14.0),
            depth: (7.0, 12.0),
            height: (4.0, 9.0),
            setback: (4.0, 10.0),
            gap: (4.0, 14.0),
            tree_spacing: (6.0, 18.0),
            pole_spacing: (28.0, 50.0),
            fence_prob: 0.5,
            car_prob: 0.3,
            lawn: true,
        },
        Style::Highway => StyleSpec {
            block: (180.0, 320.0),
            road_half: 9.0,
            sidewalk: 1.0,
            edge_line: 7.5,
            building_prob: 0.15,
            width: (20.0, 50.0),
            depth: (15.0, 30.0),
            height: (6.0, 14.0),
            setback: (12.0, 30.0),
            gap: (20.0, 60.0),
            tree_spacing: (5.0, 25.0),
            pole_spacing: (35.0, 60.0),
            fence_prob: 0.35,
            car_prob: 0.0,
            lawn: true,
        },
    }
}

const FACADES_WARM: [[f64; 3]; 6] = [
    [0.72, 0.52, 0.40],
    [0.80, 0.70, 0.55],
    [0.62, 0.36, 0.28],
    [0.86, 0.80, 0.68],
    [0.70, 0.60, 0.45],
    [0.55, 0.45, 0.40],
];
const FACADES_COOL: [[f64; 3]; 6] = [
    [0.60, 0.64, 0.68],
    [0.78, 0.80, 0.82],
    [0.45, 0.50, 0.58],
    [0.85, 0.86, 0.88],
    [0.52, 0.58, 0.55],
    [0.35, 0.38, 0.42],
];
const WINDOWS: [[f64; 3]; 3] = [[0.10, 0.14, 0.20], [0.22, 0.28, 0.36], [0.05, 0.06, 0.07]];
const CARS: [[f64; 3]; 7] = [
    [0.8, 0.1, 0.1],
    [0.1, 0.2, 0.6],
    [0.9, 0.9, 0.9],
    [0.1, 0.1, 0.1],
    [0.5, 0.5, 0.55],
    [0.2, 0.45, 0.25],
    [0.85, 0.7, 0.2],
];
const LEAVES: [[f64; 3]; 4] = [
    [0.20, 0.40, 0.15],
    [0.28, 0.45, 0.18],
    [0.15, 0.32, 0.14],
    [0.35, 0.42, 0.16],
];

fn facade_colour(p: Palette, rng: &mut Rng) -> [f64; 3] {
    match p {
        Palette::Warm => FACADES_WARM[rng.below(6)],
        Palette::Cool => FACADES_COOL[rng.below(6)],
        Palette::Mixed => {
            if rng.chance(0.5) {
                FACADES_WARM[rng.below(6)]
            } else {
                FACADES_COOL[rng.below(6)]
            }
        }
    }
}

fn boxed(min: V3, max: V3, material: Material, kind: Kind) -> Object {
    Object {
        shape: Shape::Box { min, max },
        material,
        kind,
    }
}

fn plain(albedo: [f64; 3], reflectance: f64) -> Material {
    Material {
        albedo,
        reflectance,
        surface: Surface::Plain,
    }
}

/// A frontage: one side of one block, running along `axis` (0 = x, 1 = y) from `a` to `b`
/// at the building line `line` (sidewalk edge); buildings extend away from the street
/// in direction `outward` (+1 or -1) by at most `max_depth`.
struct Frontage {
    axis: usize,
    a: f64,
    b: f64,
    line: f64,
    outward: f64,
    max_depth: f64,
}

fn xy(axis: usize, along: f64, across: f64) -> (f64, f64) {
    if axis == 0 {
        (along, across)
    } else {
        (across, along)
    }
}

fn footprint(f: &Frontage, a0: f64, a1: f64, c0: f64, c1: f64, z0: f64, z1: f64) -> (V3, V3) {
    let (x0, y0) = xy(f.axis, a0, f.line + f.outward * c0);
    let (x1, y1) = xy(f.axis, a1, f.line + f.outward * c1);
    (
        V3::new(x0.min(x1), y0.min(y1), z0),
        V3::new(x0.max(x1), y0.max(y1), z1),
    )
}

fn build_frontage(
    f: &Frontage,
    s: &StyleSpec,
    p: &TownParams,
    rng: &mut Rng,
    out: &mut Vec<Object>,
) {
    // The block's own character.
    let heights = {
        let lo = rng.range(s.height.0, (s.height.0 + s.height.1) / 2.0);
        (lo, rng.range(lo + 2.0, s.height.1))
    };
    let window_style = (
        rng.range(2.8, 3.8),
        rng.range(0.7, 1.8),
        rng.range(1.8, 4.0),
        WINDOWS[rng.below(3)],
    );
    let prob = (s.building_prob * p.density).clamp(0.0, 1.0);
    let mut at = f.a + rng.range(0.0, 4.0);
    while at < f.b - 4.0 {
        let w = rng.range(s.width.0, s.width.1).min(f.b - at);
        if rng.chance(prob) {
            let setback = rng.range(s.setback.0, s.setback.1);
            let depth = rng
                .range(s.depth.0, s.depth.1)
                .min(f.max_depth - setback)
                .max(4.0);
            let h = rng.range(heights.0, heights.1);
            let (min, max) = footprint(f, at, at + w, setback, setback + depth, 0.0, h);
            let windowed = !rng.chance(0.15);
            let (floor_h, win_w, spacing, glass) = window_style;
            let material = Material {
                albedo: facade_colour(p.palette, rng),
                reflectance: rng.range(0.25, 0.6),
                surface: if windowed {
                    Surface::Facade {
                        floor_height_m: floor_h,
                        window_width_m: win_w.min(spacing - 0.4),
                        window_spacing_m: spacing,
                        window_colour: glass,
                        plinth_m: if rng.chance(0.4) {
                            rng.range(3.0, 4.5)
                        } else {
                            0.8
                        },
                    }
                } else {
                    Surface::Plain
                },
            };
            out.push(boxed(min, max, material, Kind::Building));
            // Some buildings get a lower annex or a rooftop block: varied silhouettes.
            if rng.chance(0.3) && h > 8.0 {
                let inset = rng.range(1.0, w / 3.0);
                let (min2, max2) = footprint(
                    f,
                    at + inset,
                    at + w - inset,
                    setback + 1.0,
                    setback + depth - 1.0,
                    h,
                    h + rng.range(2.0, 6.0),
                );
                out.push(boxed(
                    min2,
                    max2,
                    plain(material.albedo.map(|c| c * 0.85), 0.4),
                    Kind::Building,
                ));
            }
        } else if rng.chance(s.fence_prob) {
            // A wall or fence along the property line.
            let hgt = rng.range(0.8, 2.4);
            let (min, max) = footprint(f, at, at + w, 0.3, 0.5, 0.0, hgt);
            let grey = rng.range(0.35, 0.75);
            out.push(boxed(
                min,
                max,
                plain([grey, grey * 0.97, grey * 0.92], 0.3),
                Kind::Wall,
            ));
        }
        at += w + rng.range(s.gap.0, s.gap.1);
    }
}

fn tree(x: f64, y: f64, rng: &mut Rng, out: &mut Vec<Object>) {
    let trunk_h = rng.range(1.8, 3.5);
    let r = rng.range(1.2, 3.2);
    let bark = plain([0.30, 0.22, 0.15], 0.3);
    out.push(boxed(
        V3::new(x - 0.18, y - 0.18, 0.0),
        V3::new(x + 0.18, y + 0.18, trunk_h + r * 0.5),
        bark,
        Kind::Tree,
    ));
    let leaves = Material {
        albedo: LEAVES[rng.below(4)],
        reflectance: 0.45,
        surface: Surface::Foliage,
    };
    out.push(Object {
        shape: Shape::Ellipsoid {
            center: V3::new(x, y, trunk_h + r * 0.9),
            radii: V3::new(r, r, r * rng.range(0.9, 1.5)),
        },
        material: leaves,
        kind: Kind::Tree,
    });
}

fn pole(x: f64, y: f64, toward_road: (f64, f64), rng: &mut Rng, out: &mut Vec<Object>) {
    let h = rng.range(6.0, 8.5);
    let metal = plain([0.4, 0.42, 0.45], 0.7);
    out.push(boxed(
        V3::new(x - 0.12, y - 0.12, 0.0),
        V3::new(x + 0.12, y + 0.12, h),
        metal,
        Kind::Pole,
    ));
    let (dx, dy) = toward_road;
    let (ax, ay) = (x + dx * 1.8, y + dy * 1.8);
    out.push(boxed(
        V3::new(x.min(ax) - 0.08, y.min(ay) - 0.08, h - 0.25),
        V3::new(x.max(ax) + 0.08, y.max(ay) + 0.08, h),
        metal,
        Kind::Pole,
    ));
}

/// Parked cars are drawn per slot: `parked_seed` 0 is the town's own arrangement;
/// another seed moves, adds or removes about a third of them.
pub fn car(x: f64, y: f64, axis: usize, colour: [f64; 3], out: &mut Vec<Object>) {
    let (hl, hw) = (2.15, 0.9);
    let (ex, ey) = if axis == 0 { (hl, hw) } else { (hw, hl) };
    let body = plain(colour, 0.65);
    out.push(boxed(
        V3::new(x - ex, y - ey, 0.3),
        V3::new(x + ex, y + ey, 0.95),
        body,
        Kind::Car,
    ));
    let (cx, cy) = if axis == 0 { (1.1, 0.8) } else { (0.8, 1.1) };
    let glassy = plain(
        [
            colour[0] * 0.4 + 0.05,
            colour[1] * 0.4 + 0.07,
            colour[2] * 0.4 + 0.1,
        ],
        0.2,
    );
    out.push(boxed(
        V3::new(x - cx, y - cy, 0.95),
        V3::new(x + cx, y + cy, 1.45),
        glassy,
        Kind::Car,
    ));
}

pub struct Town {
    pub params: TownParams,
    pub ground: Ground,
    /// Objects that do not change between drives.
    pub fixed: Vec<Object>,
    /// Parking slots: (x, y, axis, slot id).
    pub slots: Vec<(f64, f64, usize, u64)>,
    car_prob: f64,
}

/// Street positions: `n` streets with block lengths drawn from `block`.
fn streets(n: usize, block: (f64, f64), rng: &mut Rng) -> Vec<f64> {
    let mut v = vec![0.0];
    for _ in 1..n {
        let last = *v.last().expect("non-empty");
        v.push(last + rng.range(block.0, block.1));
    }
    v
}

impl Town {
    pub fn generate(p: TownParams) -> Town {
        let s = spec(p.style);
        let mut rng = Rng::from_parts(&[p.seed, 0x70776e]);
        let n = p.blocks.max(2) + 1;
        let xs = streets(n, s.block, &mut rng);
        let ys = streets(n, s.block, &mut rng);
        let ground = Ground {
            xs: xs.clone(),
            ys: ys.clone(),
            road_half_width_m: s.road_half,
            sidewalk_m: s.sidewalk,
            edge_line_m: s.edge_line,
            lawn: s.lawn,
            seed: p.seed,
            asphalt: {
                let g = rng.range(0.26, 0.34);
                [g, g, g * 1.05]
            },
            grass: [0.30, 0.48, 0.20],
        };
        let mut fixed = Vec::new();
        let edge = s.road_half + s.sidewalk;
        for i in 0..n - 1 {
            for j in 0..n - 1 {
                let (x0, x1) = (xs[i] + edge, xs[i + 1] - edge);
                let (y0, y1) = (ys[j] + edge, ys[j + 1] - edge);
                let half_x = (x1 - x0) / 2.0;
                let half_y = (y1 - y0) / 2.0;
                let faces = [
                    Frontage {
                        axis: 0,
                        a: x0,
                        b: x1,
                        line: y0,
                        outward: 1.0,
                        max_depth: half_y,
                    },
                    Frontage {
                        axis: 0,
                        a: x0,
                        b: x1,
                        line: y1,
                        outward: -1.0,
                        max_depth: half_y,
                    },
                    Frontage {
                        axis: 1,
                        a: y0,
                        b: y1,
                        line: x0,
                        outward: 1.0,
                        max_depth: half_x,
                    },
                    Frontage {
                        axis: 1,
                        a: y0,
                        b: y1,
                        line: x1,
                        outward: -1.0,
                        max_depth: half_x,
                    },
                ];
                for (k, f) in faces.iter().enumerate() {
                    let mut frng = Rng::from_parts(&[p.seed, i as u64, j as u64, k as u64]);
                    build_frontage(f, &s, &p, &mut frng, &mut fixed);
                }
            }
        }
        // Street furniture along both sides of every street segment.
        let mut slots = Vec::new();
        let mut slot_id = 0u64;
        for (axis, lines, cross) in [(1usize, &xs, &ys), (0usize, &ys, &xs)] {
            for (li, &line) in lines.iter().enumerate() {
                for seg in 0..n - 1 {
                    let (a, b) = (cross[seg] + edge + 1.0, cross[seg + 1] - edge - 1.0);
                    for side in [-1.0f64, 1.0] {
                        let mut r = Rng::from_parts(&[
                            p.seed,
                            0x57,
                            axis as u64,
                            li as u64,
                            seg as u64,
                            (side > 0.0) as u64,
                        ]);
                        let toward = if axis == 1 {
                            (-side, 0.0)
                        } else {
                            (0.0, -side)
                        };
                        let mut at = a + r.range(0.0, s.tree_spacing.1);
                        while at < b {
                            let (x, y) =
                                xy(axis, at, line + side * (s.road_half + s.sidewalk * 0.6));
                            if r.chance(0.8) {
                                tree(x, y, &mut r, &mut fixed);
                            }
                            at += r.range(s.tree_spacing.0, s.tree_spacing.1);
                        }
                        let mut at = a + r.range(0.0, s.pole_spacing.0);
                        while at < b {
                            let (x, y) = xy(axis, at, line + side * (s.road_half + 0.4));
                            pole(x, y, toward, &mut r, &mut fixed);
                            at += r.range(s.pole_spacing.0, s.pole_spacing.1);
                        }
                        if s.car_prob > 0.0 {
                            let mut at = a + 3.0;
                            while at < b - 3.0 {
                                let (x, y) = xy(axis, at, line + side * (s.road_half - 1.0));
                                slots.push((x, y, axis, slot_id));
                                slot_id += 1;
                                at += 6.0;
                            }
                        }
                    }
                }
            }
        }
        Town {
            params: p,
            ground,
            fixed,
            slots,
            car_prob: s.car_prob,
        }
    }

    /// The world as one drive sees it: the fixed town plus that drive's parked cars.
    pub fn world(&self, parked_seed: u64) -> World {
        let mut objects = self.fixed.clone();
        for &(x, y, axis, id) in &self.slots {
            let base = unit(hash(&[self.params.seed, 0xca5, id]));
            let mut occupied = base < self.car_prob;
            let mut colour =
                CARS[(hash(&[self.params.seed, 0xc010, id]) % CARS.len() as u64) as usize];
            let (mut x, mut y) = (x, y);
            if parked_seed != 0 && unit(hash(&[parked_seed, 0xc4a9, id])) < 0.35 {
                // This slot changes: a car leaves, arrives, or is replaced by another.
                let r = unit(hash(&[parked_seed, 0x1, id]));
                occupied = if occupied { r < 0.4 } else { r < 0.7 };
                colour = CARS[(hash(&[parked_seed, 0x2, id]) % CARS.len() as u64) as usize];
                let shift = (unit(hash(&[parked_seed, 0x3, id])) - 0.5) * 2.0;
                if axis == 0 {
                    x += shift
                } else {
                    y += shift
                }
            }
            if occupied {
                car(x, y, axis, colour, &mut objects);
            }
        }
        World::new(objects, self.ground.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::Target;

    #[test]
    fn grid_walk_finds_the_same_hits_as_testing_every_object() {
        for style in [Style::Downtown, Style::Suburb] {
            let town = Town::generate(TownParams {
                blocks: 3,
                ..TownParams::new(5, style)
            });
            let world = town.world(0);
            let mut rng = Rng::new(9);
            let (x1, y1) = (
                *town.ground.xs.last().unwrap(),
                *town.ground.ys.last().unwrap(),
            );
            for _ in 0..3000 {
                let o = V3::new(
                    rng.range(-20.0, x1 + 20.0),
                    rng.range(-20.0, y1 + 20.0),
                    rng.range(0.2, 30.0),
                );
                let d = V3::new(rng.normal(), rng.normal(), rng.normal() * 0.5).normalized();
                let (a, b) = (
                    world.trace(o, d, 150.0),
                    world.trace_brute_force(o, d, 150.0),
                );
                assert_eq!(a.target, b.target, "ray from {o:?} along {d:?}");
                assert!((a.t - b.t).abs() < 1e-9);
                let blocked = b.target != Target::Sky && b.t < 150.0;
                assert_eq!(world.occluded(o, d, 150.0), blocked);
            }
        }
    }
}
