//! Drives: a route through the street grid (a random walk over junctions, turning left,
//! right or going straight), smoothed at corners, offset into a lane, and sampled every
//! `step_m` metres of travel.

use crate::rng::Rng;
use crate::world::Ground;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DriveParams {
    /// Which route through the town (same seed, same route).
    pub route_seed: u64,
    /// Drive the route backwards (the other side of the road).
    pub reverse: bool,
    /// Extra lateral offset to the right of the lane centre, metres (negative: left).
    pub lane_offset_m: f64,
    /// Metres of travel between frames.
    pub step_m: f64,
}

/// Vehicle pose on the ground: position and heading (radians, from +x toward +y).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehiclePose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
}

/// Junction-to-junction route of at least `length_m` metres.
fn route_nodes(ground: &Ground, seed: u64, length_m: f64) -> Vec<(f64, f64)> {
    let (nx, ny) = (ground.xs.len() as i64, ground.ys.len() as i64);
    let mut rng = Rng::from_parts(&[seed, 0x2047e]);
    let mut i = 1 + rng.below((nx - 2).max(1) as usize) as i64;
    let mut j = 1 + rng.below((ny - 2).max(1) as usize) as i64;
    let dirs = [(1i64, 0i64), (0, 1), (-1, 0), (0, -1)];
    let mut d = rng.below(4);
    let mut nodes = vec![(ground.xs[i as usize], ground.ys[j as usize])];
    let mut length = 0.0;
    while length < length_m {
        // Candidates: straight, left, right (no U-turn), staying inside the grid.
        let mut options: Vec<(usize, f64)> = Vec::new();
        for (turn, w) in [(0usize, 0.5), (1, 0.25), (3, 0.25)] {
            let nd = (d + turn) % 4;
            let (ni, nj) = (i + dirs[nd].0, j + dirs[nd].1);
            if ni >= 0 && nj >= 0 && ni < nx && nj < ny {
                options.push((nd, w));
            }
        }
        if options.is_empty() {
            d = (d + 2) % 4; // dead end: turn around
            continue;
        }
        let total: f64 = options.iter().map(|o| o.1).sum();
        let mut pick = rng.f() * total;
        let mut chosen = options[0].0;
        for (nd, w) in &options {
            if pick < *w {
                chosen = *nd;
                break;
            }
            pick -= w;
        }
        d = chosen;
        i += dirs[d].0;
        j += dirs[d].1;
        let p = (ground.xs[i as usize], ground.ys[j as usize]);
        let last = *nodes.last().expect("non-empty");
        length += ((p.0 - last.0).powi(2) + (p.1 - last.1).powi(2)).sqrt();
        nodes.push(p);
    }
    nodes
}

/// Dense polyline with each corner replaced by a circular arc of radius `r`.
fn smooth(nodes: &[(f64, f64)], r: f64) -> Vec<(f64, f64)> {
    let mut out = vec![nodes[0]];
    for k in 1..nodes.len() - 1 {
        let (p0, p1, p2) = (nodes[k - 1], nodes[k], nodes[k + 1]);
        let d0 = norm2(p1.0 - p0.0, p1.1 - p0.1);
        let d1 = norm2(p2.0 - p1.0, p2.1 - p1.1);
        let cross = d0.0 * d1.1 - d0.1 * d1.0;
        if cross.abs() < 1e-9 {
            out.push(p1);
            continue;
        }
        let a = (p1.0 - d0.0 * r, p1.1 - d0.1 * r);
        let b = (p1.0 + d1.0 * r, p1.1 + d1.1 * r);
        // Quarter arc from a to b (streets meet at right angles): quadratic Bezier
        // sampled densely is close enough to a circle for a vehicle path.
        for s in 0..=16 {
            let t = s as f64 / 16.0;
            let u = 1.0 - t;
            out.push((
                u * u * a.0 + 2.0 * u * t * p1.0 + t * t * b.0,
                u * u * a.1 + 2.0 * u * t * p1.1 + t * t * b.1,
            ));
        }
    }
    out.push(*nodes.last().expect("non-empty"));
    out
}

fn norm2(x: f64, y: f64) -> (f64, f64) {
    let n = (x * x + y * y).sqrt();
    (x / n, y / n)
}

/// Frame poses of a drive of `frames` frames through `ground`'s street grid.
pub fn trajectory(ground: &Ground, p: &DriveParams, frames: usize) -> Vec<VehiclePose> {
    let needed = frames as f64 * p.step_m + 60.0;
    let mut nodes = route_nodes(ground, p.route_seed, needed);
    if p.reverse {
        nodes.reverse();
    }
    let path = smooth(&nodes, 9.0);
    // Right-hand traffic: the lane centre lies half a lane to the right of the centre line.
    let lane = 1.75 + p.lane_offset_m;
    sample_path(&path, lane, p.step_m, 20.0, frames)
}

/// Sample `frames` poses every `step` metres along `path`, offset `lateral` to the right,
/// starting `start` metres in.
pub fn sample_path(
    path: &[(f64, f64)],
    lateral: f64,
    step: f64,
    start: f64,
    frames: usize,
) -> Vec<VehiclePose> {
    let mut cum = vec![0.0];
    for w in path.windows(2) {
        let l = ((w[1].0 - w[0].0).powi(2) + (w[1].1 - w[0].1).powi(2)).sqrt();
        cum.push(cum.last().expect("non-empty") + l);
    }
    let at = |s: f64| -> (f64, f64) {
        let s = s.clamp(0.0, *cum.last().expect("non-empty"));
        let k = cum.partition_point(|&c| c <= s).clamp(1, path.len() - 1);
        let (a, b) = (path[k - 1], path[k]);
        let seg = (cum[k] - cum[k - 1]).max(1e-12);
        let t = ((s - cum[k - 1]) / seg).clamp(0.0, 1.0);
        (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t)
    };
    (0..frames)
        .map(|f| {
            let s = start + f as f64 * step;
            let (c, ahead, behind) = (at(s), at(s + 0.5), at(s - 0.5));
            let yaw = (ahead.1 - behind.1).atan2(ahead.0 - behind.0);
            // Right of heading (yaw) in a z-up frame is (sin yaw, -cos yaw).
            VehiclePose {
                x: c.0 + lateral * yaw.sin(),
                y: c.1 - lateral * yaw.cos(),
                yaw,
            }
        })
        .collect()
}
