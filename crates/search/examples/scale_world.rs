//! The scale benchmark's map: embeddings that imitate the neighbour structure of a
//! LiDAR map's (clustered along drives, places driven many times), written as `.npy` for
//! both sides of `make bench-scale`. See docs/results/scale.md for the generator.
//!
//! A city of side `sqrt(n) * 10` m (the same drive density at every size) is driven by
//! database drives of 1 000 frames, one frame per metre, each a random walk (heading
//! turned by N(0, 0.05) rad per metre, walls reflect it). A frame's embedding is
//!   normalise( A (w * (phi(p) + 0.5 a_drive + 0.5 n_frame)) )
//! in a latent space of 32 dimensions: phi(p) are 32 random Fourier features of the
//! position (length scale 25 m: places a few metres apart look alike, places 100 m apart
//! mostly do not, and with so few features some far places alias, as real ones do),
//! a_drive is a unit vector per drive (its light and weather), n_frame one per frame
//! (sensor noise), w_i = i^-0.5 weighs the latent dimensions, and A [256 x 32] of N(0, 1)
//! entries lifts them into the embedding; a random unit vector of 0.12 times the lifted
//! vector's length is added (so the top 32 principal directions hold about 98.5 % of the
//! variance, as in a trained map, not all of it). That matches what a trained liploc map looks
//! like (the demo model's map against its camera queries: top-1 cosine 0.81, gap to the
//! second 0.015, participation ratio of the covariance 8.8 of 256; this generator at 20k
//! entries: 0.75, 0.017, 12.5), where uniform noise (participation ratio ~250) would make
//! every index look alike. Query drives re-drive database routes from a random frame,
//! 0 to 2 m off the route on each axis, with their own appearance, so each has a true
//! place within 20 m.
//!
//! `--kind high` writes a map that is not low-dimensional, to test what the low kind
//! flatters: 256 Fourier features of equal weight, no lift (each feature one dimension of
//! the embedding), appearance and frame noise in all 256 dimensions, no residual. Its
//! drives wander through every dimension (the participation ratio of its covariance is
//! near 256), while neighbours still lie along the routes.

use std::io::Write;
use std::path::{Path, PathBuf};

const DIM: usize = 256;
const FRAMES_PER_DRIVE: usize = 1000;
const LENGTH_SCALE: f64 = 25.0;
const DRIVE_SCALE: f32 = 0.5;
const FRAME_SCALE: f32 = 0.5;
const RESIDUAL: f32 = 0.12;

/// SplitMix64: the generator is a function of the seed alone.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        z ^ (z >> 31)
    }
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
    fn normal(&mut self) -> f64 {
        let (u, v) = (self.uniform().max(1e-300), self.uniform());
        (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
    }
    fn unit_vector(&mut self, len: usize) -> Vec<f32> {
        let v: Vec<f32> = (0..len).map(|_| self.normal() as f32).collect();
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / n).collect()
    }
}

/// The latent space: random Fourier features of a 2-D position (phi(p).phi(q) ~
/// exp(-|p - q|^2 / 2 L^2)), the weights of its dimensions and the lift into the
/// embedding.
struct Features {
    latent: usize,
    /// Add the residual spread over all dimensions (the low kind).
    residual: bool,
    w: Vec<[f64; 2]>,
    b: Vec<f64>,
    weight: Vec<f32>,
    /// [DIM x latent], row-major; empty: none (latent = DIM).
    lift: Vec<f32>,
}

impl Features {
    /// The low kind: 32 features of weights i^-0.5, lifted; the high kind: 256 of weight
    /// 1, not lifted.
    fn new(rng: &mut Rng, high: bool) -> Self {
        let latent = if high { DIM } else { 32 };
        let w = (0..latent)
            .map(|_| [rng.normal() / LENGTH_SCALE, rng.normal() / LENGTH_SCALE])
            .collect();
        let b = (0..latent)
            .map(|_| rng.uniform() * std::f64::consts::TAU)
            .collect();
        let weight = (1..=latent)
            .map(|i| if high { 1.0 } else { (i as f32).powf(-0.5) })
            .collect();
        let lift = if high {
            Vec::new()
        } else {
            (0..DIM * latent).map(|_| rng.normal() as f32).collect()
        };
        Features {
            latent,
            residual: !high,
            w,
            b,
            weight,
            lift,
        }
    }
    fn phi(&self, p: [f64; 2], out: &mut [f32]) {
        let s = (2.0 / self.latent as f64).sqrt();
        for ((o, w), b) in out.iter_mut().zip(&self.w).zip(&self.b) {
            *o = (s * (w[0] * p[0] + w[1] * p[1] + b).cos()) as f32;
        }
    }
}

/// One random-walk route of `FRAMES_PER_DRIVE` positions.
fn route(rng: &mut Rng, side: f64) -> Vec<[f64; 2]> {
    let mut p = [rng.uniform() * side, rng.uniform() * side];
    let mut heading = rng.uniform() * std::f64::consts::TAU;
    (0..FRAMES_PER_DRIVE)
        .map(|_| {
            heading += 0.05 * rng.normal();
            p[0] += heading.cos();
            p[1] += heading.sin();
            for (axis, flip) in [(0, std::f64::consts::PI), (1, 0.0)] {
                if p[axis] < 0.0 || p[axis] > side {
                    p[axis] = p[axis].clamp(0.0, side);
                    heading = flip - heading;
                }
            }
            p
        })
        .collect()
}

/// Embeddings of frames at `positions`, seen under `appearance`.
fn embed(positions: &[[f64; 2]], appearance: &[f32], f: &Features, rng: &mut Rng) -> Vec<f32> {
    let mut out = vec![0f32; positions.len() * DIM];
    let mut z = vec![0f32; f.latent];
    for (p, row) in positions.iter().zip(out.chunks_exact_mut(DIM)) {
        f.phi(*p, &mut z);
        let noise = rng.unit_vector(f.latent);
        for (i, zi) in z.iter_mut().enumerate() {
            *zi = f.weight[i] * (*zi + DRIVE_SCALE * appearance[i] + FRAME_SCALE * noise[i]);
        }
        if f.lift.is_empty() {
            row.copy_from_slice(&z);
        } else {
            for (j, e) in row.iter_mut().enumerate() {
                *e = f.lift[j * f.latent..(j + 1) * f.latent]
                    .iter()
                    .zip(&z)
                    .map(|(a, b)| a * b)
                    .sum();
            }
        }
        if f.residual {
            // The residual in all 256 dimensions that a real map has beside its dominant few.
            let norm = row.iter().map(|x| x * x).sum::<f32>().sqrt();
            for (e, r) in row.iter_mut().zip(rng.unit_vector(DIM)) {
                *e += RESIDUAL * norm * r;
            }
        }
        let n = row.iter().map(|x| x * x).sum::<f32>().sqrt();
        row.iter_mut().for_each(|x| *x /= n);
    }
    out
}

/// A little-endian `.npy` file (format 1.0) of shape `shape`.
fn write_npy(path: &Path, descr: &str, shape: &[usize], bytes: &[u8]) {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let tuple = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {tuple}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let tmp = path.with_extension("npy.tmp");
    let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp).expect("create"));
    f.write_all(b"\x93NUMPY\x01\x00").unwrap();
    f.write_all(&(header.len() as u16).to_le_bytes()).unwrap();
    f.write_all(header.as_bytes()).unwrap();
    f.write_all(bytes).unwrap();
    f.into_inner().unwrap().sync_all().unwrap();
    std::fs::rename(&tmp, path).expect("rename");
}

fn as_bytes<T>(v: &[T]) -> &[u8] {
    // SAFETY: f32 and f64 have no padding; read as bytes for the file.
    unsafe { std::slice::from_raw_parts(v.as_ptr().cast(), std::mem::size_of_val(v)) }
}

fn main() {
    let mut args: Vec<String> = std::env::args().collect();
    let high = match args.iter().position(|a| a == "--kind") {
        Some(at) if at + 1 < args.len() => {
            let kind = args.remove(at + 1);
            args.remove(at);
            match kind.as_str() {
                "low" => false,
                "high" => true,
                other => {
                    eprintln!("scale_world: --kind is low or high, not {other:?}");
                    std::process::exit(2);
                }
            }
        }
        _ => false,
    };
    if args.len() != 5 {
        eprintln!("usage: scale_world ENTRIES QUERIES SEED OUT_DIR [--kind low|high]  (ENTRIES, QUERIES: multiples of 1000)");
        std::process::exit(2);
    }
    let parse = |s: &str| s.parse::<usize>().expect("a number");
    let (entries, queries, seed) = (parse(&args[1]), parse(&args[2]), parse(&args[3]) as u64);
    let out = PathBuf::from(&args[4]);
    std::fs::create_dir_all(&out).expect("out dir");
    let side = (entries as f64).sqrt() * 10.0;
    let mut rng = Rng(seed);
    let features = Features::new(&mut rng, high);
    let (drives, query_drives) = (entries / FRAMES_PER_DRIVE, queries / FRAMES_PER_DRIVE);
    let routes: Vec<Vec<[f64; 2]>> = (0..drives).map(|_| route(&mut rng, side)).collect();
    let mut db = Vec::with_capacity(entries * DIM);
    for r in &routes {
        let look = rng.unit_vector(features.latent);
        db.extend(embed(r, &look, &features, &mut rng));
    }
    // Query drives follow a database route from a random frame (going on along the next
    // route's frames at the end), a few metres off it.
    let mut query_pos = Vec::with_capacity(queries);
    let mut q = Vec::with_capacity(queries * DIM);
    for _ in 0..query_drives {
        let (d, start) = (
            rng.next() as usize % drives,
            rng.next() as usize % FRAMES_PER_DRIVE,
        );
        let offset = [rng.uniform() * 4.0 - 2.0, rng.uniform() * 4.0 - 2.0];
        let path: Vec<[f64; 2]> = (0..FRAMES_PER_DRIVE)
            .map(|i| {
                let at = d * FRAMES_PER_DRIVE + start + i;
                let p = routes[(at / FRAMES_PER_DRIVE) % drives][at % FRAMES_PER_DRIVE];
                [p[0] + offset[0], p[1] + offset[1]]
            })
            .collect();
        let look = rng.unit_vector(features.latent);
        q.extend(embed(&path, &look, &features, &mut rng));
        query_pos.extend(path);
    }
    let db_pos: Vec<[f64; 2]> = routes.into_iter().flatten().collect();
    let flat = |p: &[[f64; 2]]| -> Vec<f64> { p.iter().flatten().copied().collect() };
    write_npy(
        &out.join("database.npy"),
        "<f4",
        &[entries, DIM],
        as_bytes(&db),
    );
    write_npy(
        &out.join("queries.npy"),
        "<f4",
        &[queries, DIM],
        as_bytes(&q),
    );
    write_npy(
        &out.join("database_xy.npy"),
        "<f8",
        &[entries, 2],
        as_bytes(&flat(&db_pos)),
    );
    write_npy(
        &out.join("queries_xy.npy"),
        "<f8",
        &[queries, 2],
        as_bytes(&flat(&query_pos)),
    );
    println!(
        "{entries} entries, {queries} queries, city {side:.0} m square, in {}",
        out.display()
    );
}
