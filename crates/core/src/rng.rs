//! A small deterministic PRNG (SplitMix64) and stateless hashing. Every random choice
//! in the world is a function of seeds and indices, never of thread scheduling, so the
//! same arguments give byte-identical files on any thread count.

#[derive(Debug, Clone)]
pub struct Rng(u64);

/// Mix a 64-bit value (the SplitMix64 finaliser).
#[inline]
pub fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
    z ^ (z >> 31)
}

/// Hash a list of integers into one.
pub fn hash(parts: &[u64]) -> u64 {
    parts.iter().fold(0x9e3779b97f4a7c15u64, |h, &p| {
        mix(h ^ mix(p.wrapping_add(0x632be59bd9b4e019)))
    })
}

/// Uniform [0, 1) from a hash.
#[inline]
pub fn unit(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(mix(seed ^ 0x5851f42d4c957f2d))
    }
    pub fn from_parts(parts: &[u64]) -> Self {
        Rng::new(hash(parts))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        mix(self.0)
    }
    /// Uniform [0, 1).
    pub fn f(&mut self) -> f64 {
        unit(self.next_u64())
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.f()
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.f() * n as f64) as usize % n.max(1)
    }
    pub fn chance(&mut self, p: f64) -> bool {
        self.f() < p
    }
    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.f().max(1e-300);
        let u2 = self.f();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Smooth value noise in 2-D, in [0, 1), for ground textures.
pub fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (xi, yi) = (x.floor(), y.floor());
    let (fx, fy) = (x - xi, y - yi);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let at = |dx: i64, dy: i64| {
        unit(hash(&[
            seed,
            (xi as i64 + dx) as u64,
            (yi as i64 + dy) as u64,
        ]))
    };
    let a = at(0, 0) + (at(1, 0) - at(0, 0)) * sx;
    let b = at(0, 1) + (at(1, 1) - at(0, 1)) * sx;
    a + (b - a) * sy
}
