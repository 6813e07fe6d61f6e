//! A convolution's geometry and the unfold (im2col) and fold of its input.

use burn::nn::conv::Conv2d;
use burn::nn::PaddingConfig2d;
use burn::tensor::backend::Backend;
use rayon::prelude::*;
use std::ops::Range;

/// A convolution runs the whole batch as one product below this many output pixels per
/// image and from this many weights on (see [`ConvGeometry::batched`]).
pub(crate) const BATCHED_BELOW_PIXELS: usize = 100;
pub(crate) const BATCHED_FROM_WEIGHTS: usize = 1 << 19;

/// The geometry of a 2-D convolution (groups 1, dilation 1, symmetric padding).
#[derive(Debug, Clone, Copy)]
pub(crate) struct ConvGeometry {
    pub(crate) cin: usize,
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) kh: usize,
    pub(crate) kw: usize,
    pub(crate) stride: [usize; 2],
    pub(crate) pad: [usize; 2],
    pub(crate) ho: usize,
    pub(crate) wo: usize,
}

/// The outputs `o` (of `outputs`) whose window tap `j` reads input `o * stride + j - pad`
/// inside `0..len` (the others read the padding): one axis of a convolution's or a
/// pool's window.
pub(crate) fn inside(
    len: usize,
    outputs: usize,
    stride: usize,
    pad: usize,
    j: usize,
) -> Range<usize> {
    let lo = pad.saturating_sub(j).div_ceil(stride).min(outputs);
    let hi = if len + pad > j {
        ((len + pad - j - 1) / stride + 1).min(outputs)
    } else {
        0
    };
    lo..hi.max(lo)
}

impl ConvGeometry {
    /// Rows of the unfolded input (`Cin * kh * kw`).
    pub(crate) fn k(&self) -> usize {
        self.cin * self.kh * self.kw
    }
    pub(crate) fn p(&self) -> usize {
        self.ho * self.wo
    }
    /// A 1x1 convolution of stride 1 without padding reads the input as it is.
    pub(crate) fn is_pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == [1, 1] && self.pad == [0, 0]
    }

    /// The output columns `ox` whose input column `ox * sw + j - pw` lies inside the
    /// image (the others read the padding).
    pub(crate) fn inside(&self, j: usize) -> Range<usize> {
        inside(self.w, self.wo, self.stride[1], self.pad[1], j)
    }

    /// Whether all the batch's images go through one product, their columns side by
    /// side: per image, a product this thin with this many weights spends its time
    /// packing the weights and rewriting the weight gradient rather than multiplying
    /// (ResNet-50's last stage, 7 x 7 pixels; wider images and smaller weights go per
    /// image; measurements: docs/results/train-speed.md).
    pub(crate) fn batched(&self, cout: usize) -> bool {
        self.p() < BATCHED_BELOW_PIXELS && cout * self.k() >= BATCHED_FROM_WEIGHTS
    }

    /// The rows of `channels` of `cols[K, P]` for one image `x[Cin, H, W]` (zeros where
    /// the kernel reaches the padding): `cols` starts at the first of these rows, and
    /// rows lie `ld` apart.
    pub(crate) fn unfold(&self, x: &[f32], cols: &mut [f32], ld: usize, channels: Range<usize>) {
        if self.keeps_size() {
            return self.unfold_same(x, cols, ld, channels);
        }
        let (p, [sh, sw], [ph, pw]) = (self.p(), self.stride, self.pad);
        // A strided row whose values several taps read (windows wider than the stride) is
        // split by phase first, so that each tap copies a contiguous run (a 7x7 stem reads
        // every input value 12 times); a patch embedding reads each value once.
        let split = sw > 1 && self.kw > sw;
        let mut phases = Phases::new(self.w, sw);
        for (c_row, c) in channels.enumerate() {
            let plane = &x[c * self.h * self.w..][..self.h * self.w];
            if split {
                phases.split(plane);
            }
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let row = &mut cols[((c_row * self.kh + i) * self.kw + j) * ld..][..p];
                    let cols_in = self.inside(j);
                    let first = (cols_in.start * sw + j).saturating_sub(pw);
                    let offset = phases.offset(first);
                    for oy in 0..self.ho {
                        let y = (oy * sh + i) as isize - ph as isize;
                        let out = &mut row[oy * self.wo..(oy + 1) * self.wo];
                        if y < 0 || y >= self.h as isize || cols_in.is_empty() {
                            out.fill(0.0);
                            continue;
                        }
                        let y = y as usize;
                        out[..cols_in.start].fill(0.0);
                        out[cols_in.end..].fill(0.0);
                        let out = &mut out[cols_in.clone()];
                        if sw == 1 {
                            out.copy_from_slice(&plane[y * self.w + first..][..out.len()]);
                        } else if split {
                            out.copy_from_slice(phases.run(y, offset, out.len()));
                        } else {
                            let src = plane[y * self.w + first..].iter().step_by(sw);
                            out.iter_mut().zip(src).for_each(|(o, &v)| *o = v);
                        }
                    }
                }
            }
        }
    }

    /// Stride 1 with the output as large as the input (`2 pad = kernel - 1`).
    fn keeps_size(&self) -> bool {
        self.stride == [1, 1] && self.ho == self.h && self.wo == self.w
    }

    /// [`ConvGeometry::unfold`] where the output keeps the input's size: a tap's row of
    /// `cols` is the channel's plane shifted by `(i - ph) w + (j - pw)`, copied as one
    /// block, then the top and bottom rows and the columns that the shift wrapped round
    /// from the neighbouring row (the padding) zeroed.
    fn unfold_same(&self, x: &[f32], cols: &mut [f32], ld: usize, channels: Range<usize>) {
        let (h, w, [ph, pw]) = (self.h, self.w, self.pad);
        let plane = h * w;
        for (c_row, c) in channels.enumerate() {
            let src = &x[c * plane..][..plane];
            for i in 0..self.kh {
                // Output rows whose input row lies inside the image.
                let rows = inside(h, h, 1, ph, i);
                for j in 0..self.kw {
                    let row = &mut cols[((c_row * self.kh + i) * self.kw + j) * ld..][..plane];
                    let cols_in = self.inside(j);
                    let (lo, hi) = (rows.start * w, rows.end * w);
                    row[..lo].fill(0.0);
                    row[hi..].fill(0.0);
                    if cols_in.is_empty() {
                        row[lo..hi].fill(0.0);
                        continue;
                    }
                    // Output o reads input o + shift; the block from the first inside
                    // column of the first inside row to the last of the last.
                    let (from, to) = (lo + cols_in.start, hi - (w - cols_in.end));
                    let start = from + i * w + j - ph * w - pw;
                    row[from..to].copy_from_slice(&src[start..start + (to - from)]);
                    for oy in rows.clone() {
                        let r = &mut row[oy * w..(oy + 1) * w];
                        r[..cols_in.start].fill(0.0);
                        r[cols_in.end..].fill(0.0);
                    }
                }
            }
        }
    }

    /// The unfolded columns of the `n` images of `x`, side by side: `cols[K, n P]`.
    pub(crate) fn unfold_batch(&self, x: &[f32], n: usize, cols: &mut [f32]) {
        let (p, image, taps) = (self.p(), self.cin * self.h * self.w, self.kh * self.kw);
        let ld = n * p;
        // Blocks of whole channels, a few per thread (each image's columns of a row are
        // written by the task that owns the row).
        let per_task = self.cin.div_ceil(4 * rayon::current_num_threads()).max(1);
        cols.par_chunks_mut(per_task * taps * ld)
            .enumerate()
            .for_each(|(t, rows)| {
                let channels = t * per_task..((t + 1) * per_task).min(self.cin);
                for (b, x) in x.chunks_exact(image).take(n).enumerate() {
                    self.unfold(x, &mut rows[b * p..], ld, channels.clone());
                }
            });
    }

    /// The adjoint of [`ConvGeometry::unfold`] over all channels: `dx[Cin, H, W] +=
    /// fold(dcols)`, the rows of `dcols` `ld` apart.
    pub(crate) fn fold(&self, dcols: &[f32], ld: usize, dx: &mut [f32]) {
        let (p, [sh, sw], [ph, pw]) = (self.p(), self.stride, self.pad);
        for c in 0..self.cin {
            for i in 0..self.kh {
                for j in 0..self.kw {
                    let row = &dcols[((c * self.kh + i) * self.kw + j) * ld..][..p];
                    let cols_in = self.inside(j);
                    for oy in 0..self.ho {
                        let y = (oy * sh + i) as isize - ph as isize;
                        if y < 0 || y >= self.h as isize || cols_in.is_empty() {
                            continue;
                        }
                        let dst = &mut dx[(c * self.h + y as usize) * self.w..][..self.w];
                        let g = &row[oy * self.wo..(oy + 1) * self.wo][cols_in.clone()];
                        let first = cols_in.start * sw + j - pw;
                        if sw == 1 {
                            let dst = &mut dst[first..first + g.len()];
                            dst.iter_mut().zip(g).for_each(|(d, &g)| *d += g);
                        } else {
                            let dst = dst[first..].iter_mut().step_by(sw);
                            dst.zip(g).for_each(|(d, &g)| *d += g);
                        }
                    }
                }
            }
        }
    }
}

/// An image plane's rows split by phase for a stride `s`: phase `r` of row `y` holds the
/// row's values `s u + r`, so the values a strided tap reads, `first, first + s, ..`, lie
/// side by side.
pub(crate) struct Phases {
    w: usize,
    s: usize,
    /// Values per phase (the first phase's count; the others are padded to it).
    len: usize,
    values: Vec<f32>,
}

impl Phases {
    pub(crate) fn new(w: usize, s: usize) -> Phases {
        let len = w.div_ceil(s.max(1));
        Phases {
            w,
            s,
            len,
            values: Vec::new(),
        }
    }

    /// Splits every row of `plane` (rows of `w` values).
    pub(crate) fn split(&mut self, plane: &[f32]) {
        let (w, s, len) = (self.w, self.s, self.len);
        self.values.resize(plane.len() / w * s * len, 0.0);
        for (row, out) in plane
            .chunks_exact(w)
            .zip(self.values.chunks_exact_mut(s * len))
        {
            if s == 2 {
                // Pairs, so that the loop vectorises; an odd row's last value alone.
                let (even, odd) = out.split_at_mut(len);
                let pairs = row.chunks_exact(2);
                if let [last] = pairs.remainder() {
                    even[len - 1] = *last;
                }
                for ((e, o), v) in even.iter_mut().zip(odd.iter_mut()).zip(pairs) {
                    (*e, *o) = (v[0], v[1]);
                }
                continue;
            }
            for (r, phase) in out.chunks_exact_mut(len).enumerate() {
                let values = row[r.min(w)..].iter().step_by(s);
                phase.iter_mut().zip(values).for_each(|(o, &v)| *o = v);
            }
        }
    }

    /// Where a row's values `first, first + s, ..` start within the row's phases.
    pub(crate) fn offset(&self, first: usize) -> usize {
        first % self.s * self.len + first / self.s
    }

    /// Row `y`'s `n` values from `offset` (of [`Phases::offset`]), inside the row.
    pub(crate) fn run(&self, y: usize, offset: usize, n: usize) -> &[f32] {
        &self.values[y * self.s * self.len + offset..][..n]
    }
}

/// The geometry of `conv` on an input of `dims`, when the fused kernel covers it.
pub(crate) fn conv_geometry<B: Backend>(
    conv: &Conv2d<B>,
    [_, cin, h, w]: [usize; 4],
) -> Option<ConvGeometry> {
    let [kh, kw] = conv.kernel_size;
    let pad = match conv.padding {
        PaddingConfig2d::Valid => [0, 0],
        PaddingConfig2d::Explicit(t, l, b, r) if t == b && l == r => [t, l],
        _ => return None,
    };
    if conv.groups != 1 || conv.dilation != [1, 1] || h + 2 * pad[0] < kh || w + 2 * pad[1] < kw {
        return None;
    }
    let [sh, sw] = conv.stride;
    Some(ConvGeometry {
        cin,
        h,
        w,
        kh,
        kw,
        stride: [sh, sw],
        pad,
        ho: (h + 2 * pad[0] - kh) / sh + 1,
        wo: (w + 2 * pad[1] - kw) / sw + 1,
    })
}

#[cfg(test)]
mod tests {
    use super::Phases;

    #[test]
    fn a_strided_tap_reads_its_values_side_by_side() {
        // Two rows of 5 at stride 2: evens 0 2 4, odds 1 3 (padded to 3).
        let plane: Vec<f32> = (0..10).map(|v| v as f32).collect();
        let mut phases = Phases::new(5, 2);
        phases.split(&plane);
        assert_eq!(phases.run(0, phases.offset(0), 3), [0.0, 2.0, 4.0]);
        assert_eq!(phases.run(0, phases.offset(1), 2), [1.0, 3.0]);
        assert_eq!(phases.run(1, phases.offset(3), 1), [8.0]);
        assert_eq!(phases.run(1, phases.offset(2), 2), [7.0, 9.0]);
        // Stride 3 on a row of 7: 0 3 6 | 1 4 | 2 5.
        let mut phases = Phases::new(7, 3);
        phases.split(&plane[..7]);
        assert_eq!(phases.run(0, phases.offset(1), 2), [1.0, 4.0]);
        assert_eq!(phases.run(0, phases.offset(5), 1), [5.0]);
        assert_eq!(phases.run(0, phases.offset(3), 2), [3.0, 6.0]);
    }
}
