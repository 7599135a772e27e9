//! The fast attention kernels: pass 1's Q/K/V straight from the positions, one encoder
//! pass (the scale-masked multi-head attention written out over only the keys each query
//! sees, then FFN and the next pass's Q/K/V) and CRMF's attention over the scales.

use pulp::{Scalar, Simd};

use crate::matmul::{matmul, Mat, MatMut};
use crate::model::masks::{continuity_weights, information_increment};

use super::simd::{axpy, dot, masked_softmax, softmax};
use super::{Fusion, Plan};

impl Plan {
    /// Pass 1's Q/K/V straight from the positions, for the steps from `first_step` on.
    pub(super) fn embed(&self, first_step: usize, history: &[f32], qkv: &mut [f32]) {
        let width = self.qkv_biased.outputs;
        let (wx, wy) = self.embed_qkv.split_at(width);
        for (s, (row, xy)) in qkv
            .chunks_exact_mut(width)
            .zip(history.chunks_exact(2))
            .enumerate()
        {
            let base = &self.embed_qkv_bias[((first_step + s) % self.l) * width..][..width];
            for (((v, b), a), c) in row.iter_mut().zip(base).zip(wx).zip(wy) {
                *v = b + xy[0] * a + xy[1] * c;
            }
        }
    }

    /// One encoder pass for the steps from `first_step` on (rows of `y [steps, H, D]`):
    /// multi-scale attention `LN(softmax(masked(Q K^T / sqrt(D))) V + Q)` over the K/V of
    /// every step of each step's vehicle in `qkv`, then `FFN(Y) = LN(Linear2(relu(Linear1(Y)))
    /// + Y)` in place, then (passes 1-3) `enc_l2` and the next pass's Q/K/V into `next_qkv`.
    ///
    /// The attention is written out rather than as products of 20 x 20 matrices (too small
    /// for gemm's kernels), over only the keys a query sees: a head at scale h sees every
    /// (h+1)-th step, so most scores are never needed.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub(super) fn pass<S: Simd>(
        &self,
        simd: S,
        first_step: usize,
        qkv: &[f32],
        blocked: &[u8],
        y: &mut [f32],
        hidden: &mut [f32],
        next_qkv: Option<&mut [f32]>,
    ) {
        let (l, d, h) = (self.l, self.d, self.h);
        let width = self.qkv_biased.outputs;
        let scale = (d as f32).sqrt();
        let rows = y.len() / d;
        let mut weights = vec![0.0; l];
        let mut seen = Vec::with_capacity(l);
        // Head by head within each vehicle: one head's Q/K/V rows of a vehicle stay in L1
        // while its queries read them (all heads' rows of a vehicle do not).
        let last_step = first_step + rows / h;
        let mut start = first_step;
        while start < last_step {
            let vehicle = start / l;
            let end = ((vehicle + 1) * l).min(last_step);
            let steps = &qkv[vehicle * l * width..(vehicle + 1) * l * width];
            for head in 0..h {
                let at =
                    |step: usize, part: usize| &steps[step * width + (part * h + head) * d..][..d];
                for s in start..end {
                    let a = s % l;
                    let o = &mut y[((s - first_step) * h + head) * d..][..d];
                    let keys = &blocked[((vehicle * h + head) * l + a) * l..][..l];
                    let q = at(a, 0);
                    seen.clear();
                    seen.extend((0..l).filter(|&b| keys[b] == 0));
                    weights.fill(f32::NEG_INFINITY);
                    scores(simd, q, |b| at(b, 1), &seen, scale, &mut weights);
                    masked_softmax(&mut weights);
                    // The residual is the projected query of the head.
                    mix(simd, q, |b| at(b, 2), &weights, o);
                }
            }
            start = end;
        }
        self.attn_norm.apply(simd, y);
        self.ffn1.product(y, rows, hidden);
        for row in hidden.chunks_exact_mut(self.ffn1.outputs) {
            row.iter_mut()
                .zip(&self.ffn1.bias)
                .for_each(|(v, b)| *v = (*v + b).max(0.0));
        }
        self.ffn2.accumulate(hidden, rows, y);
        self.ffn_norm.apply_shifted(simd, y, &self.ffn2.bias);
        if let Some(qkv) = next_qkv {
            let steps = rows / h;
            // enc_l2's output with a column of ones for `qkv_biased`, written where the
            // FFN's hidden layer was (it is read no more, and its pages are in place).
            let x = &mut hidden[..steps * (d + 1)];
            x.fill(1.0);
            self.enc_l2.apply_strided(y, steps, x, d + 1);
            self.qkv_biased.product(x, steps, qkv);
        }
    }

    /// CRMF: `[F; R_c]` of a group of vehicles into `out [n, (L + H) D]`, from `R_m` in `y`.
    /// Run in the CPU's SIMD width (its element-wise loops vectorise; no sum changes
    /// order).
    #[inline(always)]
    pub(super) fn crmf<S: Simd>(
        &self,
        _: S,
        fusion: &Fusion,
        y: &[f32],
        blocked: &[u8],
        out: &mut [f32],
    ) {
        let (l, d, h) = (self.l, self.d, self.h);
        let n = blocked.len() / (h * l * l);
        let weights = continuity_weights(&information_increment(blocked, l), l); // [n, H, L]
        let scale = (d as f32).sqrt();
        // R_c[i, h] = sum_a w[i, h, a] R_m[i, a, h].
        let mut r_c = vec![0.0; n * h * d];
        for i in 0..n {
            for head in 0..h {
                let acc = &mut r_c[(i * h + head) * d..][..d];
                for a in 0..l {
                    let w = weights[(i * h + head) * l + a];
                    let r = &y[((i * l + a) * h + head) * d..][..d];
                    acc.iter_mut().zip(r).for_each(|(c, v)| *c += w * v);
                }
            }
        }
        let mut q = vec![0.0; n * h * d];
        fusion.w_q.apply(&r_c, n * h, &mut q);
        // score[a, h] = <q, W_K r + b_K> = <W_K^T q, r> + <q, b_K>.
        let mut q_k = vec![0.0; n * h * d];
        matmul(
            MatMut::new(&mut q_k, n * h, d, d),
            Mat::new(&q, n * h, d, d),
            Mat::new(&fusion.w_k, d, d, d),
            false,
        );
        let q_b: Vec<f32> = q
            .chunks_exact(d)
            .map(|q| dot(Scalar, q, &fusion.b_k))
            .collect();
        // Mix the scales of each step by alpha, then W_V once (alpha sums to 1).
        let mut mixed = vec![0.0; n * l * d];
        let mut alpha = vec![0.0; h];
        for i in 0..n {
            for a in 0..l {
                let r = &y[(i * l + a) * h * d..][..h * d];
                let q_k = &q_k[i * h * d..][..h * d];
                head_dots(q_k, r, d, &mut alpha);
                for (s, b) in alpha.iter_mut().zip(&q_b[i * h..]) {
                    *s = (*s + b) / scale;
                }
                softmax(&mut alpha);
                let m = &mut mixed[(i * l + a) * d..][..d];
                for (head, w) in alpha.iter().enumerate() {
                    m.iter_mut()
                        .zip(&r[head * d..][..d])
                        .for_each(|(c, v)| *c += w * v);
                }
            }
        }
        let mut fused = vec![0.0; n * l * d];
        fusion.w_v.apply(&mixed, n * l, &mut fused);
        let width = (l + h) * d;
        for i in 0..n {
            let row = &mut out[i * width..(i + 1) * width];
            row[..l * d].copy_from_slice(&fused[i * l * d..(i + 1) * l * d]);
            row[l * d..].copy_from_slice(&r_c[i * h * d..(i + 1) * h * d]);
        }
    }
}

/// Keys scored together: four independent sums keep the FMA units busy where one
/// [`dot`] waits on each of its own additions.
const KEYS: usize = 4;

/// `weights[b] = <q, k_b> / scale` for the keys `seen`: [`dot`]'s values to the bit.
/// With rows a whole number of vectors each sum runs over the vectors in order and is
/// reduced as [`dot`] reduces it, several keys in flight at once; other rows, and the last
/// keys, by [`dot`] itself.
#[inline(always)]
fn scores<'a, S: Simd>(
    simd: S,
    q: &[f32],
    key: impl Fn(usize) -> &'a [f32],
    seen: &[usize],
    scale: f32,
    weights: &mut [f32],
) {
    // Groups of KEYS keys for rows of whole vectors; the rest one by one.
    let grouped = match whole_vectors::<S>(q) {
        true => seen.len() - seen.len() % KEYS,
        false => 0,
    };
    let vectors = S::as_simd_f32s(q).0;
    for group in seen[..grouped].chunks_exact(KEYS) {
        let k: [&[S::f32s]; KEYS] =
            std::array::from_fn(|j| &S::as_simd_f32s(key(group[j])).0[..vectors.len()]);
        let mut acc = [simd.splat_f32s(0.0); KEYS];
        for (c, &q) in vectors.iter().enumerate() {
            for (a, k) in acc.iter_mut().zip(&k) {
                *a = simd.mul_add_e_f32s(q, k[c], *a);
            }
        }
        for (&b, a) in group.iter().zip(acc) {
            weights[b] = simd.reduce_sum_f32s(a) / scale;
        }
    }
    for &b in &seen[grouped..] {
        weights[b] = dot(simd, q, key(b)) / scale;
    }
}

/// Whether `row` is a whole number of SIMD vectors (none left over), which the grouped
/// kernels below take.
#[inline(always)]
fn whole_vectors<S: Simd>(row: &[f32]) -> bool {
    row.len() % S::F32_LANES == 0
}

/// `o = q + sum_b weights[b] v_b` over the keys of non-zero weight, in order of b: with
/// rows a multiple of 8 (or 4) vectors, [`axpy`]'s sums to the bit, each group of output
/// vectors held in registers over all the keys instead of read and written back for each.
#[inline(always)]
fn mix<'a, S: Simd>(
    simd: S,
    q: &[f32],
    value: impl Fn(usize) -> &'a [f32] + Copy,
    weights: &[f32],
    o: &mut [f32],
) {
    let vectors = q.len() / S::F32_LANES;
    if whole_vectors::<S>(q) && vectors % 8 == 0 {
        return mix_in::<S, 8>(simd, q, value, weights, o);
    }
    if whole_vectors::<S>(q) && vectors % 4 == 0 {
        return mix_in::<S, 4>(simd, q, value, weights, o);
    }
    // A row shorter than a vector, or with a tail, or of another number of vectors.
    o.copy_from_slice(q);
    for (b, &w) in weights.iter().enumerate() {
        if w != 0.0 {
            axpy(simd, w, value(b), o);
        }
    }
}

/// [`mix`] in groups of `G` vectors (`G` dividing the row's vectors).
#[inline(always)]
fn mix_in<'a, S: Simd, const G: usize>(
    simd: S,
    q: &[f32],
    value: impl Fn(usize) -> &'a [f32],
    weights: &[f32],
    o: &mut [f32],
) {
    let q = S::as_simd_f32s(q).0;
    let o = S::as_mut_simd_f32s(o).0;
    for (g, (o, q)) in o.chunks_exact_mut(G).zip(q.chunks_exact(G)).enumerate() {
        let mut acc: [S::f32s; G] = std::array::from_fn(|j| q[j]);
        for (b, &w) in weights.iter().enumerate() {
            if w != 0.0 {
                let w = simd.splat_f32s(w);
                let v = &S::as_simd_f32s(value(b)).0[g * G..][..G];
                for j in 0..G {
                    acc[j] = simd.mul_add_e_f32s(w, v[j], acc[j]);
                }
            }
        }
        o.copy_from_slice(&acc);
    }
}

/// `out[g] = <a_g, b_g>` for the `d`-long rows g of `a` and `b`, each summed in order
/// as [`dot`] sums on [`Scalar`] (so the same values), four rows at a time so that four
/// sums are in flight rather than one.
#[inline(always)]
fn head_dots(a: &[f32], b: &[f32], d: usize, out: &mut [f32]) {
    let mut groups = out.chunks_exact_mut(4);
    let mut g = 0;
    for o in &mut groups {
        let (a, b) = (&a[g * d..][..4 * d], &b[g * d..][..4 * d]);
        let mut acc = [0.0f32; 4];
        for c in 0..d {
            for (j, acc) in acc.iter_mut().enumerate() {
                *acc += a[j * d + c] * b[j * d + c];
            }
        }
        o.copy_from_slice(&acc);
        g += 4;
    }
    for (j, o) in groups.into_remainder().iter_mut().enumerate() {
        let at = (g + j) * d;
        *o = dot(Scalar, &a[at..at + d], &b[at..at + d]);
    }
}

#[cfg(test)]
mod tests {
    use pulp::{Arch, WithSimd};

    use super::*;

    /// Rows of `d` values, none of them round: each product and partial sum rounds.
    fn rows(n: usize, d: usize, seed: usize) -> Vec<f32> {
        (0..n * d)
            .map(|i| ((i * 7919 + seed * 104_729) % 1999) as f32 / 997.0 - 1.0)
            .collect()
    }

    /// What the kernels are rewrites of: one [`dot`] per key, one [`axpy`] per value.
    struct Check(usize);

    impl WithSimd for Check {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: Simd>(self, simd: S) {
            let (d, l) = (self.0, 11);
            let (q, k, v) = (rows(1, d, 1), rows(l, d, 2), rows(l, d, 3));
            // Two groups of four and none left, one group and three left, one key.
            let seen = [0, 1, 3, 4, 5, 7, 8, 10];
            for seen in [&seen[..], &seen[..7], &seen[..1]] {
                let mut got = vec![f32::NEG_INFINITY; l];
                scores(simd, &q, |b| row(&k, d, b), seen, 3.0, &mut got);
                let mut want = vec![f32::NEG_INFINITY; l];
                for &b in seen {
                    want[b] = dot(simd, &q, row(&k, d, b)) / 3.0;
                }
                assert_eq!(bits(&got), bits(&want), "scores, d = {d}, keys {seen:?}");
            }
            let weights: Vec<f32> = (0..l)
                .map(|b| {
                    if b % 3 == 1 {
                        0.0
                    } else {
                        0.1 + b as f32 / 7.0
                    }
                })
                .collect();
            let mut got = vec![0.0; d];
            mix(simd, &q, |b| row(&v, d, b), &weights, &mut got);
            let mut want = q.clone();
            for (b, &w) in weights.iter().enumerate() {
                if w != 0.0 {
                    axpy(simd, w, row(&v, d, b), &mut want);
                }
            }
            assert_eq!(bits(&got), bits(&want), "mix, d = {d}");
        }
    }

    fn row(m: &[f32], d: usize, b: usize) -> &[f32] {
        &m[b * d..(b + 1) * d]
    }

    fn bits(x: &[f32]) -> Vec<u32> {
        x.iter().map(|v| v.to_bits()).collect()
    }

    #[test]
    fn the_attention_kernels_give_dot_and_axpy_to_the_bit() {
        // 128: 8 vectors (AVX-512) or 16 (AVX2), mixed in groups of 8; 64: in groups of 4
        // on AVX-512; 48: 3 vectors on AVX-512, 6 on AVX2, the plain fallback of `mix`; 8
        // and 20: shorter than an AVX-512 vector, or with a tail.
        for d in [128, 64, 48, 8, 20] {
            Arch::new().dispatch(Check(d));
            Check(d).with_simd(Scalar);
        }
    }

    #[test]
    fn head_dots_are_scalar_dots_to_the_bit() {
        let d = 37;
        for heads in [1, 4, 5, 9] {
            let (a, b) = (rows(heads, d, 4), rows(heads, d, 5));
            let mut got = vec![0.0; heads];
            head_dots(&a, &b, d, &mut got);
            let want: Vec<f32> = (0..heads)
                .map(|g| dot(Scalar, &a[g * d..][..d], &b[g * d..][..d]))
                .collect();
            assert_eq!(bits(&got), bits(&want), "{heads} heads");
        }
    }
}
