//! `enc_l3`'s product: a few rows by a large weight matrix.
//!
//! At one scene `enc_l3` multiplies 9 rows by a 3200 x 1600 matrix: 20 MB of weights for
//! 92 MFLOP, so its time is the time to stream the weights in. gemm repacks its right-hand
//! side on every call and, at 9 rows, ran at ~4 GB/s (4.7 ms of a 13 ms pass on one thread,
//! issue 7). Here the weights are packed once, at load, into column panels one SIMD vector
//! wide, stored panel after panel, so a product reads them front to back, prefetched
//! [`AHEAD`] vectors ahead, while up to [`GROUP`] rows accumulate in registers.
//!
//! With more rows the product becomes compute-bound, and this kernel (~80 GFLOP/s on one
//! AVX-512 core) falls behind gemm on the plain layout (~110): at 96 rows, the largest chunk
//! `predict` sends, 10.8-12 ms against 9.0-9.3 ms on one thread, at 48 rows it is still
//! ahead (5.8-6.0 against 8.1-8.2 ms), and gemm on these panels is slower than either
//! (11.8-12.3 ms at 96 rows). Keeping both layouts would cost another 20 MB.

use std::ops::Range;

use pulp::{Arch, Simd, WithSimd};

/// Rows accumulated together: 12 accumulators, a weight vector and a broadcast fit the
/// 16 vector registers of AVX2 (AVX-512 has 32).
const GROUP: usize = 12;

/// How far ahead of the product (in panel rows, one cache line each on AVX-512) the weights
/// are prefetched. Without it a product of 9 rows took 3.1 ms, with it 1.8-2.2 ms (one
/// thread, cold caches): each weight line feeds 12 FMAs that wait for it, and they fill the
/// scheduler before enough loads are in flight. Best of 16, 32, 64 and 128
/// (`benches/examples/enc_l3.rs`); a second prefetch into L2 further ahead gained nothing
/// measurable; a 4-vector x 6-row tile made LLVM spill the accumulators (3.7 ms), and a
/// 2-vector x 6-row one (two row groups at 9 rows, the second reading the panel from L2)
/// took 3.0 ms against this layout's 2.1-2.4 ms, alternated in one run.
const AHEAD: usize = 64;

/// `W^T [inputs, outputs]` rearranged as `[panels][inputs][width]`, `width` the SIMD width
/// of this CPU (the last panel padded with zeros).
#[derive(Clone, Debug)]
pub struct Panels {
    data: Vec<f32>,
    inputs: usize,
    outputs: usize,
    width: usize,
}

impl Panels {
    /// From a layer's `weight [outputs, inputs]`, row-major (the checkpoint's layout).
    pub fn new(weight: &[f32], inputs: usize, outputs: usize) -> Self {
        assert_eq!(
            weight.len(),
            inputs * outputs,
            "weights of {outputs} x {inputs}"
        );
        let width = Arch::new().dispatch(Lanes);
        let mut data = vec![0.0; outputs.div_ceil(width) * inputs * width];
        for (p, panel) in data.chunks_exact_mut(inputs * width).enumerate() {
            let cols = p * width..((p + 1) * width).min(outputs);
            for (j, c) in cols.enumerate() {
                let column = &weight[c * inputs..(c + 1) * inputs];
                for (row, &w) in panel.chunks_exact_mut(width).zip(column) {
                    row[j] = w;
                }
            }
        }
        Panels {
            data,
            inputs,
            outputs,
            width,
        }
    }

    pub fn panels(&self) -> usize {
        self.outputs.div_ceil(self.width)
    }

    /// The output columns of panels `panels`.
    pub fn columns(&self, panels: Range<usize>) -> Range<usize> {
        panels.start * self.width..(panels.end * self.width).min(self.outputs)
    }

    /// `y [rows, cols] += x [rows, inputs] W^T[:, cols]`, `cols` the columns of `panels`
    /// and `y` holding just those.
    pub fn accumulate(&self, x: &[f32], rows: usize, panels: Range<usize>, y: &mut [f32]) {
        let cols = self.columns(panels.clone());
        assert!(
            x.len() == rows * self.inputs
                && panels.end <= self.panels()
                && y.len() == rows * cols.len(),
            "{rows} rows of {} values into panels {panels:?} of {}: x holds {}, y {}",
            self.inputs,
            self.panels(),
            x.len(),
            y.len()
        );
        if rows == 0 {
            return;
        }
        Arch::new().dispatch(Product {
            panels: self,
            x,
            rows,
            range: panels,
            y,
        });
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
#[inline(always)]
fn prefetch(v: &f32) {
    // SAFETY: a prefetch is a hint: it changes no value the program sees and never
    // faults, and the address comes from a live reference.
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
            (v as *const f32).cast::<i8>(),
        )
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn prefetch(_: &f32) {}

struct Lanes;

impl WithSimd for Lanes {
    type Output = usize;
    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> usize {
        S::F32_LANES
    }
}

struct Product<'a> {
    panels: &'a Panels,
    x: &'a [f32],
    rows: usize,
    range: Range<usize>,
    y: &'a mut [f32],
}

impl WithSimd for Product<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let Product {
            panels,
            x,
            rows,
            range,
            y,
        } = self;
        let (inputs, width) = (panels.inputs, panels.width);
        // Packed on this CPU with the same dispatch, so the widths agree.
        assert_eq!(width, S::F32_LANES, "panels packed for another SIMD width");
        let cols = y.len() / rows;
        let first_col = range.start * width;
        let zero = vec![0.0; inputs];
        for p in range {
            let block = &panels.data[p * inputs * width..][..inputs * width];
            let (vectors, _) = S::as_simd_f32s(block);
            let panel_cols = panels.columns(p..p + 1);
            for group in (0..rows).step_by(GROUP) {
                // Rows past the end read zeros and are not written back.
                let xs: [&[f32]; GROUP] = std::array::from_fn(|g| {
                    let r = group + g;
                    if r < rows {
                        &x[r * inputs..(r + 1) * inputs]
                    } else {
                        &zero[..]
                    }
                });
                let mut acc = [simd.splat_f32s(0.0); GROUP];
                for (k, &w) in vectors.iter().enumerate() {
                    if let Some(ahead) = block.get((k + AHEAD) * width) {
                        prefetch(ahead);
                    }
                    for (a, x) in acc.iter_mut().zip(&xs) {
                        *a = simd.mul_add_e_f32s(simd.splat_f32s(x[k]), w, *a);
                    }
                }
                for (g, a) in acc.iter().enumerate().take(rows - group) {
                    let at = (group + g) * cols + panel_cols.start - first_col;
                    let out = &mut y[at..at + panel_cols.len()];
                    let sum = simd.add_f32s(simd.partial_load_f32s(out), *a);
                    simd.partial_store_f32s(out, sum);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn panels_match_a_plain_product_on_any_split_and_row_count() {
        // 37 outputs: a padded last panel on every SIMD width; more inputs than AHEAD.
        let (inputs, outputs) = (70, 37);
        let weight: Vec<f32> = (0..outputs * inputs)
            .map(|i| ((i * 7919) % 113) as f32 * 0.01 - 0.5)
            .collect();
        let panels = Panels::new(&weight, inputs, outputs);
        for rows in [0, 1, 9, 12, 13, 30] {
            let x: Vec<f32> = (0..rows * inputs)
                .map(|i| ((i * 31) % 17) as f32 * 0.1 - 0.8)
                .collect();
            let n = panels.panels();
            for split in [0..n, 1..n, 0..1, n - 1..n] {
                let cols = panels.columns(split.clone());
                let mut y = vec![1.0; rows * cols.len()];
                panels.accumulate(&x, rows, split, &mut y);
                for r in 0..rows {
                    for (j, c) in cols.clone().enumerate() {
                        let want: f32 = 1.0
                            + (0..inputs)
                                .map(|k| x[r * inputs + k] * weight[c * inputs + k])
                                .sum::<f32>();
                        let got = y[r * cols.len() + j];
                        assert!(
                            (got - want).abs() < 1e-4,
                            "row {r} col {c}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}
