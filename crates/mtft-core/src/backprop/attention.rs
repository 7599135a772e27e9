//! The encoder's masked multi-scale attention core, forward and backward: per vehicle and
//! head, `softmax(Q K^T / sqrt(D))` over the keys the head sees, then `ctx + Q`.
//!
//! A blocked score is replaced by -1e9, so it gets weight exactly 0 in f32 unless every key
//! of the row is blocked; then the row is uniform over all L keys and constant, so it passes
//! gradient to V only. Written out over the visible keys: the heads' scale masks leave about
//! half of them.

use pulp::{Arch, Simd, WithSimd};

use crate::infer::simd;

/// Shapes of one chunk of vehicles: `Q`, `K`, `V` and the output are `[n * L, H * D]`,
/// row `v * L + a` holding the H heads of step a of vehicle v side by side.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub n: usize,
    pub l: usize,
    pub h: usize,
    pub d: usize,
}

/// One chunk's attention inputs: `Q`, `K`, `V` of every step and what blocks a key.
/// `blocked(v, h, a, b)` is `scale[(h * L + a) * L + b] != 0 || observed[v * L + b] == 0`.
#[derive(Clone, Copy, Debug)]
pub struct Attention<'a> {
    pub shape: Shape,
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub scale_mask: &'a [u8],
    pub observed: &'a [u8],
}

impl Attention<'_> {
    /// `u = ctx + Q` into `u`, the weights `P [n, H, L, L]` into `probs`.
    pub fn forward(&self, u: &mut [f32], probs: &mut [f32]) {
        Arch::new().dispatch(Forward { a: self, u, probs });
    }

    /// Backward of [`Attention::forward`]: `du` in; `dq` (which must hold `du` already: the
    /// residual), `dk` and `dv` (zeroed by the caller) accumulated.
    pub fn backward(&self, probs: &[f32], du: &[f32], grads: Grads) {
        Arch::new().dispatch(Backward {
            a: self,
            probs,
            du,
            grads,
        });
    }
}

/// The gradients [`Attention::backward`] accumulates: of `Q`, `K` and `V`.
#[derive(Debug)]
pub struct Grads<'a> {
    pub dq: &'a mut [f32],
    pub dk: &'a mut [f32],
    pub dv: &'a mut [f32],
}

struct Forward<'a, 'b> {
    a: &'a Attention<'b>,
    u: &'a mut [f32],
    probs: &'a mut [f32],
}

impl WithSimd for Forward<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let Forward { a, u, probs } = self;
        let s = a.shape;
        let (l, hd, d) = (s.l, s.h * s.d, s.d);
        let scale = 1.0 / (d as f32).sqrt();
        u[..s.n * l * hd].copy_from_slice(&a.q[..s.n * l * hd]);
        let mut visible = Vec::with_capacity(l);
        for veh in 0..s.n {
            let rows = veh * l;
            for head in 0..s.h {
                let col = head * d;
                for step in 0..l {
                    visible_keys(s, a.scale_mask, a.observed, veh, head, step, &mut visible);
                    let p = &mut probs[((veh * s.h + head) * l + step) * l..][..l];
                    let q_a = &a.q[(rows + step) * hd + col..][..d];
                    if visible.is_empty() {
                        p.fill(1.0 / l as f32);
                    } else {
                        p.fill(0.0);
                        let mut max = f32::NEG_INFINITY;
                        for &b in &visible {
                            p[b] = simd::dot(simd, q_a, &a.k[(rows + b) * hd + col..][..d]) * scale;
                            max = max.max(p[b]);
                        }
                        let mut sum = 0.0;
                        for &b in &visible {
                            p[b] = (p[b] - max).exp();
                            sum += p[b];
                        }
                        for &b in &visible {
                            p[b] /= sum;
                        }
                    }
                    let u_a = &mut u[(rows + step) * hd + col..][..d];
                    for (b, &w) in p.iter().enumerate() {
                        if w != 0.0 {
                            simd::axpy(simd, w, &a.v[(rows + b) * hd + col..][..d], u_a);
                        }
                    }
                }
            }
        }
    }
}

struct Backward<'a, 'b> {
    a: &'a Attention<'b>,
    probs: &'a [f32],
    du: &'a [f32],
    grads: Grads<'a>,
}

impl WithSimd for Backward<'_, '_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let Backward {
            a,
            probs,
            du,
            grads: Grads { dq, dk, dv },
        } = self;
        let s = a.shape;
        let (l, hd, d) = (s.l, s.h * s.d, s.d);
        let scale = 1.0 / (d as f32).sqrt();
        let mut visible = Vec::with_capacity(l);
        let mut ds = vec![0.0f32; l];
        for veh in 0..s.n {
            let rows = veh * l;
            for head in 0..s.h {
                let col = head * d;
                for step in 0..l {
                    visible_keys(s, a.scale_mask, a.observed, veh, head, step, &mut visible);
                    let p = &probs[((veh * s.h + head) * l + step) * l..][..l];
                    let du_a = &du[(rows + step) * hd + col..][..d];
                    if visible.is_empty() {
                        for b in 0..l {
                            simd::axpy(simd, p[b], du_a, &mut dv[(rows + b) * hd + col..][..d]);
                        }
                        continue;
                    }
                    let mut weighted = 0.0;
                    for &b in &visible {
                        ds[b] = simd::dot(simd, du_a, &a.v[(rows + b) * hd + col..][..d]);
                        weighted += p[b] * ds[b];
                        simd::axpy(simd, p[b], du_a, &mut dv[(rows + b) * hd + col..][..d]);
                    }
                    let q_a = &a.q[(rows + step) * hd + col..][..d];
                    for &b in &visible {
                        let g = p[b] * (ds[b] - weighted) * scale;
                        let k_b = &a.k[(rows + b) * hd + col..][..d];
                        simd::axpy(simd, g, k_b, &mut dq[(rows + step) * hd + col..][..d]);
                        simd::axpy(simd, g, q_a, &mut dk[(rows + b) * hd + col..][..d]);
                    }
                }
            }
        }
    }
}

/// The keys that query step `a` of head `head` of vehicle `veh` sees.
fn visible_keys(
    s: Shape,
    scale_mask: &[u8],
    observed: &[u8],
    veh: usize,
    head: usize,
    a: usize,
    out: &mut Vec<usize>,
) {
    out.clear();
    let mask = &scale_mask[(head * s.l + a) * s.l..][..s.l];
    let seen = &observed[veh * s.l..][..s.l];
    out.extend((0..s.l).filter(|&b| mask[b] == 0 && seen[b] != 0));
}

/// `sum x[i] y[i]` in eight lanes (one AVX register; a single running sum would not
/// vectorise).
pub fn dot(x: &[f32], y: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (xc, yc) = (x.chunks_exact(8), y.chunks_exact(8));
    let tail: f32 = xc
        .remainder()
        .iter()
        .zip(yc.remainder())
        .map(|(a, b)| a * b)
        .sum();
    for (a, b) in xc.zip(yc) {
        for i in 0..8 {
            lanes[i] += a[i] * b[i];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `y += w x`.
pub fn axpy(w: f32, x: &[f32], y: &mut [f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += w * x;
    }
}
