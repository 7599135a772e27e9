//! `enc_l3`'s product: a few rows by a large weight matrix.
//!
//! At one scene `enc_l3` multiplies 9 rows by a 3200 x 1600 matrix: 20 MB of f32 weights
//! for 92 MFLOP, so its time is the time to stream the weights in. gemm repacks its
//! right-hand side on every call, which at so few rows streams the weights far below the
//! memory's speed and made `enc_l3` a large share of a one-scene pass (issue 7). Here the
//! weights are packed once, at load, into column panels one SIMD vector wide, stored panel
//! after panel, so a product reads them front to back, prefetched [`AHEAD`] vectors ahead,
//! while up to [`GROUP`] rows accumulate in registers (a last group of fewer rows runs a
//! kernel of its size). Weights that are all f16 values (the shipped checkpoints are
//! stored in f16) are held as f16 where AVX-512 converts them, which halves the bytes to
//! stream and so shortens the product.
//!
//! With more rows than a group the product becomes compute-bound, and one panel by 12 rows
//! is the wrong tile for that: each input costs a weight load and 12 broadcasts for 12
//! FMAs, and each panel is read once per group of rows. Above [`GROUP`] rows the product
//! runs in tiles of adjacent panels by [`TILE_ROWS`] rows instead, all row tiles of a group
//! of panels in turn while the group is in L2: two panels on AVX2 (two weight loads and 6
//! broadcasts for 12 FMAs in its 16 registers), four with AVX-512's 32 (four loads and 6
//! broadcasts for 24 FMAs). On the panel layout, without the repacking
//! gemm does on every call, this keeps up with gemm at the chunks of scenes `predict`
//! sends ([`crate::PREDICT_CHUNK_ROWS`] rows) and is ahead below, so no second copy of
//! the weights is kept.
//! Both kernels sum each output over the inputs in the same order, so they give the
//! same values. `benches/examples/enc_l3.rs` times the panels against gemm.

use std::ops::Range;

use half::f16;
use pulp::{Arch, Simd, WithSimd};

/// Rows accumulated together: 12 accumulators, a weight vector and a broadcast fit the
/// 16 vector registers of AVX2 (AVX-512 has 32).
const GROUP: usize = 12;

/// How far ahead of the product (in panel rows, one cache line each on AVX-512) the weights
/// are prefetched. Without it a product of 9 rows is much slower (one thread, cold
/// caches): each weight line feeds 12 FMAs that wait for it, and they fill the scheduler
/// before enough loads are in flight. Best of 16, 32, 64 and 128
/// (`benches/examples/enc_l3.rs`); a second prefetch into L2 further ahead gained nothing
/// measurable; a 4-vector x 6-row tile made LLVM spill the accumulators, and a 2-vector x
/// 6-row one (two row groups at 9 rows, the second reading the panel from L2) was slower
/// than this layout, alternated in one run.
const AHEAD: usize = 64;

/// Rows per tile of a product of more than [`GROUP`] rows: two panels by 6 rows are 12
/// accumulators, as in [`GROUP`] (four panels, with AVX-512, 24).
const TILE_ROWS: usize = 6;

/// `W^T [inputs, outputs]` rearranged as `[panels][inputs][width]`, `width` the SIMD width
/// of this CPU (the last panel padded with zeros).
#[derive(Clone, Debug)]
pub struct Panels {
    weights: Weights,
    inputs: usize,
    outputs: usize,
    width: usize,
}

/// The panels' values, as f32 or, when every weight is an f16 value (a checkpoint stored
/// in f16, as the shipped ones) and the CPU converts f16 in one instruction (AVX-512), as
/// f16: the same numbers in half the bytes, so half the time to stream them in. The
/// arithmetic stays f32.
#[derive(Clone, Debug)]
enum Weights {
    Single(Vec<f32>),
    Half(Vec<HalfVector>),
}

/// One vector's f16 values, on a 32-byte boundary so that no load straddles two cache
/// lines.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(32))]
struct HalfVector([u16; HALF_LANES]);

/// f16 values per AVX-512 vector.
const HALF_LANES: usize = 16;

impl Panels {
    /// From a layer's `weight [outputs, inputs]`, row-major (the checkpoint's layout).
    pub fn new(weight: &[f32], inputs: usize, outputs: usize) -> Self {
        assert_eq!(
            weight.len(),
            inputs * outputs,
            "weights of {outputs} x {inputs}"
        );
        let width = Arch::new().dispatch(Lanes);
        let len = outputs.div_ceil(width) * inputs * width;
        // Each value of the checkpoint's layout to its place in the panels (the padding
        // stays 0), column by column.
        let pack = |put: &mut dyn FnMut(usize, f32)| {
            for (c, column) in weight.chunks_exact(inputs).enumerate() {
                let (p, j) = (c / width, c % width);
                for (k, &w) in column.iter().enumerate() {
                    put((p * inputs + k) * width + j, w);
                }
            }
        };
        let exact_in_half = weight.iter().all(|&w| f16::from_f32(w).to_f32() == w);
        // 16 lanes is pulp's V4 (AVX-512), which converts f16 in one instruction.
        let weights = if cfg!(target_arch = "x86_64") && width == HALF_LANES && exact_in_half {
            let mut data = vec![HalfVector([0; HALF_LANES]); len / HALF_LANES];
            pack(&mut |i, w| data[i / HALF_LANES].0[i % HALF_LANES] = f16::from_f32(w).to_bits());
            Weights::Half(data)
        } else {
            let mut data = vec![0.0; len];
            pack(&mut |i, w| data[i] = w);
            Weights::Single(data)
        };
        Panels {
            weights,
            inputs,
            outputs,
            width,
        }
    }

    /// Whether the weights are held as f16 (see [`Weights`]).
    pub fn is_half(&self) -> bool {
        matches!(self.weights, Weights::Half(_))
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
fn prefetch<T>(v: Option<&T>) {
    if let Some(v) = v {
        // SAFETY: a prefetch is a hint: it changes no value the program sees and never
        // faults, and the address comes from a live reference.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                (v as *const T).cast::<i8>(),
            )
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
#[inline(always)]
fn prefetch<T>(_: Option<&T>) {}

/// One panel's weights: a SIMD vector per input.
trait Panel<S: Simd>: Copy {
    fn vector(self, simd: S, k: usize) -> S::f32s;
    /// The number of inputs.
    fn len(self) -> usize;
    /// Fetch the cache line of input `k` into L1 (nothing if `k` is past the end).
    fn prefetch(self, k: usize);
}

#[derive(Clone, Copy)]
struct Single<'a, S: Simd>(&'a [S::f32s]);

impl<S: Simd> Panel<S> for Single<'_, S> {
    #[inline(always)]
    fn vector(self, _: S, k: usize) -> S::f32s {
        self.0[k]
    }

    #[inline(always)]
    fn len(self) -> usize {
        self.0.len()
    }

    #[inline(always)]
    fn prefetch(self, k: usize) {
        prefetch(self.0.get(k));
    }
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Half<'a>(&'a [HalfVector]);

#[cfg(target_arch = "x86_64")]
impl Panel<pulp::x86::V4> for Half<'_> {
    #[inline(always)]
    fn vector(self, simd: pulp::x86::V4, k: usize) -> pulp::f32x16 {
        let bits: std::arch::x86_64::__m256i = pulp::cast(self.0[k].0);
        pulp::cast(simd.avx512f._mm512_cvtph_ps(bits))
    }

    #[inline(always)]
    fn len(self) -> usize {
        self.0.len()
    }

    #[inline(always)]
    fn prefetch(self, k: usize) {
        prefetch(self.0.get(k));
    }
}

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
        // Packed on this CPU with the same dispatch, so the widths agree.
        assert_eq!(
            self.panels.width,
            S::F32_LANES,
            "panels packed for another SIMD width"
        );
        let span = self.panels.inputs * self.panels.width;
        match &self.panels.weights {
            Weights::Single(data) => self.run(simd, |p| {
                Single::<S>(S::as_simd_f32s(&data[p * span..][..span]).0)
            }),
            #[cfg(target_arch = "x86_64")]
            Weights::Half(data) => {
                // Half panels are made only at 16 lanes, which only V4 has.
                let v4 = *(&simd as &dyn std::any::Any)
                    .downcast_ref::<pulp::x86::V4>()
                    .expect("f16 panels run on AVX-512");
                let inputs = self.panels.inputs;
                self.run(v4, |p| Half(&data[p * inputs..][..inputs]))
            }
            #[cfg(not(target_arch = "x86_64"))]
            Weights::Half(_) => unreachable!("f16 panels are made only on x86_64"),
        }
    }
}

impl Product<'_> {
    #[inline(always)]
    fn run<S: Simd, P: Panel<S>>(self, simd: S, panel: impl Fn(usize) -> P) {
        let Product {
            panels,
            x,
            rows,
            range,
            y,
        } = self;
        let inputs = panels.inputs;
        let cols = y.len() / rows;
        let first_col = range.start * panels.width;
        let width = |p: usize| panels.columns(p..p + 1).len();
        if rows <= GROUP {
            // Each panel streamed in once, front to back, in a kernel of as many rows as
            // there are: a zero row would cost as much as a real one (at 9 rows, 12 would
            // waste a quarter).
            for p in range {
                let (weights, n) = (panel(p), width(p));
                let y = &mut y[p * panels.width - first_col..];
                macro_rules! sized {
                    ($($g:literal)*) => {
                        match rows {
                            $($g => group::<S, P, $g>(simd, weights, x, inputs, y, cols, n),)*
                            _ => group::<S, P, GROUP>(simd, weights, x, inputs, y, cols, n),
                        }
                    };
                }
                sized!(1 2 3 4 5 6 7 8 9 10 11);
            }
            return;
        }
        // Tiles of two panels (four with AVX-512's 32 registers) by TILE_ROWS rows, every
        // row tile of a group of panels in turn (the group stays in L2 while they read it).
        let step = if S::F32_LANES >= 16 { 4 } else { 2 };
        for p in range.clone().step_by(step) {
            let at = p * panels.width - first_col;
            for first in (0..rows).step_by(TILE_ROWS) {
                let (x, y) = (&x[first * inputs..], &mut y[first * cols + at..]);
                macro_rules! sized {
                    ($v:literal, $w:expr, $n:expr; $($g:literal)*) => {
                        match rows - first {
                            $($g => tile::<S, P, $g, $v>(simd, $w, x, inputs, y, cols, $n),)*
                            _ => tile::<S, P, TILE_ROWS, $v>(simd, $w, x, inputs, y, cols, $n),
                        }
                    };
                }
                let w = |v: usize| panel(p + v);
                let n = |v: usize| width(p + v);
                match (range.end - p).min(step) {
                    4 => sized!(4, [w(0), w(1), w(2), w(3)], [n(0), n(1), n(2), n(3)]; 1 2 3 4 5),
                    3 => sized!(3, [w(0), w(1), w(2)], [n(0), n(1), n(2)]; 1 2 3 4 5),
                    2 => sized!(2, [w(0), w(1)], [n(0), n(1)]; 1 2 3 4 5),
                    _ => sized!(1, [w(0)], [n(0)]; 1 2 3 4 5),
                }
            }
        }
    }
}

/// `G` rows of `x` (each `inputs` long) by one panel, added into the first `n` values of
/// `G` rows of `y`, `cols` apart.
#[inline(always)]
fn group<S: Simd, P: Panel<S>, const G: usize>(
    simd: S,
    weights: P,
    x: &[f32],
    inputs: usize,
    y: &mut [f32],
    cols: usize,
    n: usize,
) {
    let xs: [&[f32]; G] = std::array::from_fn(|g| &x[g * inputs..][..inputs]);
    let mut acc = [simd.splat_f32s(0.0); G];
    for k in 0..inputs {
        weights.prefetch(k + AHEAD);
        let w = weights.vector(simd, k);
        for (a, x) in acc.iter_mut().zip(&xs) {
            *a = simd.mul_add_e_f32s(simd.splat_f32s(x[k]), w, *a);
        }
    }
    for (g, a) in acc.iter().enumerate() {
        let out = &mut y[g * cols..][..n];
        let sum = simd.add_f32s(simd.partial_load_f32s(out), *a);
        simd.partial_store_f32s(out, sum);
    }
}

/// `G` rows of `x` (each `inputs` long) by `V` adjacent panels, added into `G` rows of
/// `y` (`cols` apart): the first `n[v]` values of panel `v`'s columns. No prefetch: with
/// more rows than [`GROUP`] a panel is read by several row tiles, and from the cache after
/// the first; the hardware's prefetcher keeps up with the first.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn tile<S: Simd, P: Panel<S>, const G: usize, const V: usize>(
    simd: S,
    weights: [P; V],
    x: &[f32],
    inputs: usize,
    y: &mut [f32],
    cols: usize,
    n: [usize; V],
) {
    let len = weights[0].len();
    let xs: [&[f32]; G] = std::array::from_fn(|g| &x[g * inputs..][..len]);
    let mut acc = [[simd.splat_f32s(0.0); V]; G];
    for k in 0..len {
        let w = weights.map(|w| w.vector(simd, k));
        for (a, x) in acc.iter_mut().zip(&xs) {
            let x = simd.splat_f32s(x[k]);
            for (a, &w) in a.iter_mut().zip(&w) {
                *a = simd.mul_add_e_f32s(x, w, *a);
            }
        }
    }
    for (g, a) in acc.iter().enumerate() {
        let mut at = g * cols;
        for (a, &n) in a.iter().zip(&n) {
            let out = &mut y[at..][..n];
            let sum = simd.add_f32s(simd.partial_load_f32s(out), *a);
            simd.partial_store_f32s(out, sum);
            at += S::F32_LANES;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every split of the panels, for row counts that leave every size of last group.
    fn check_against_a_plain_product(weight: &[f32], inputs: usize, outputs: usize) {
        let panels = Panels::new(weight, inputs, outputs);
        for rows in [0, 1, 2, 5, 9, 11, 12, 13, 30] {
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

    // 37 outputs: a padded last panel on every SIMD width; more inputs than AHEAD.
    const INPUTS: usize = 70;
    const OUTPUTS: usize = 37;

    #[test]
    fn panels_match_a_plain_product_on_any_split_and_row_count() {
        // Steps of 0.01 are not f16 values: the panels stay f32.
        let weight: Vec<f32> = (0..OUTPUTS * INPUTS)
            .map(|i| ((i * 7919) % 113) as f32 * 0.01 - 0.5)
            .collect();
        assert!(!Panels::new(&weight, INPUTS, OUTPUTS).is_half());
        check_against_a_plain_product(&weight, INPUTS, OUTPUTS);
    }

    #[test]
    fn weights_that_are_f16_values_are_held_as_f16_where_avx512_runs_and_multiply_the_same() {
        // Steps of 1/64 (and one tiny f16 subnormal) are f16 values.
        let mut weight: Vec<f32> = (0..OUTPUTS * INPUTS)
            .map(|i| ((i * 7919) % 113) as f32 / 64.0 - 0.875)
            .collect();
        weight[5] = f16::from_bits(3).to_f32();
        let panels = Panels::new(&weight, INPUTS, OUTPUTS);
        let lanes = Arch::new().dispatch(Lanes);
        assert_eq!(
            panels.is_half(),
            cfg!(target_arch = "x86_64") && lanes == HALF_LANES
        );
        check_against_a_plain_product(&weight, INPUTS, OUTPUTS);
    }
}
