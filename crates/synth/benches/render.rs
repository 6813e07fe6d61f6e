//! liploc-synth throughput: frames/s (camera + LiDAR, PNG and .bin encoding) at image
//! scale 1.0 and 0.5 on all cores, and the grid tracer's rays/s next to the brute-force
//! tracer (every object tested) in the same run. `cargo bench -p liploc-synth`.

use liploc_synth::geometry::V3;
use liploc_synth::layout::{png_bytes, scan_bytes};
use liploc_synth::rng::Rng;
use liploc_synth::town::{Style, Town, TownParams};
use liploc_synth::{render_frame, sequence_rigs, SynthConfig};
use rayon::prelude::*;
use std::time::Instant;

fn main() {
    let mut config = SynthConfig::small("/tmp/unused".into());
    config.town = TownParams::new(7, Style::Downtown);
    config.lidar.azimuth_steps = 2000;
    config.frames = 24;
    let town = Town::generate(config.town);
    let world = town.world(0);
    let rigs = sequence_rigs(&config, &town, 0);
    println!(
        "town: {} objects, {} threads",
        world.objects.len(),
        rayon::current_num_threads()
    );
    for scale in [1.0, 0.5] {
        config.image_scale = scale;
        let k = config.intrinsics();
        let t = Instant::now();
        let points: usize = rigs
            .par_iter()
            .enumerate()
            .map(|(i, rig)| {
                let (returns, rgb) = render_frame(&config, &world, 0, i as u64, rig, None);
                let pts: Vec<[f32; 4]> = returns.iter().map(|r| r.point).collect();
                std::hint::black_box(scan_bytes(&pts));
                std::hint::black_box(png_bytes(&rgb, k.width, k.height));
                pts.len()
            })
            .sum();
        let s = t.elapsed().as_secs_f64();
        println!(
            "image scale {scale:.1} ({}x{}), 64 x 2000 LiDAR: {:>6.2} frames/s ({} points/frame)",
            k.width,
            k.height,
            rigs.len() as f64 / s,
            points / rigs.len()
        );
    }
    // Rays from the sensor positions in LiDAR-like directions, grid vs brute force.
    let mut rng = Rng::new(1);
    let rays: Vec<(V3, V3)> = (0..20_000)
        .map(|i| {
            let m = rigs[i % rigs.len()].world_from_velo;
            let o = V3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
            let az = rng.range(0.0, std::f64::consts::TAU);
            let el = rng.range(-24.9f64, 2.0).to_radians();
            (
                o,
                V3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()),
            )
        })
        .collect();
    let time = |f: &dyn Fn(V3, V3) -> f64| {
        let t = Instant::now();
        let s: f64 = rays.iter().map(|&(o, d)| f(o, d)).sum();
        std::hint::black_box(s);
        rays.len() as f64 / t.elapsed().as_secs_f64()
    };
    let grid = time(&|o, d| world.trace(o, d, 120.0).t);
    let brute = time(&|o, d| world.trace_brute_force(o, d, 120.0).t);
    println!(
        "single thread: grid {grid:>10.0} rays/s, brute force {brute:>8.0} rays/s, ratio {:.1}x",
        grid / brute
    );
}
