//! One chunk of vehicles through the encoder, forward and backward.
//!
//! Layout: a pass's per-step buffers (its input, Q, K, V) are `[n * L, width]`; after the
//! attention every buffer is `[n * L * H, D]`, row `(v * L + a) * H + h`, so that the heads
//! of a step lie side by side and `enc_l2`'s merge reads them as one row of `H * D`.

use super::attention::{self, axpy, dot};
use super::layers::{layer_norm, layer_norm_backward, sized, zeroed, Dense, DenseGrad, NormTape};
use super::{Grads, Vehicles, Weights};
use crate::config::Config;
use crate::matmul::{matmul, Mat, MatMut};
use crate::model::encoder::PASSES;

/// leaky_relu's slope after `enc_l3`, as the released model.
const LEAKY_SLOPE: f32 = 0.1;

#[derive(Clone, Copy, Debug)]
pub struct Dims {
    l: usize,
    h: usize,
    d: usize,
    /// Rows flattened into `enc_l3`: L + H with CRMF, L for the ablations.
    rows: usize,
}

impl Dims {
    pub fn new(config: &Config) -> Self {
        Dims {
            l: config.history_len,
            h: config.heads,
            d: config.hidden,
            rows: config.temporal_rows(),
        }
    }
}

#[derive(Debug, Default)]
struct PassTape {
    /// The pass's input `[n L, D]`.
    x: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    probs: Vec<f32>,
    attn_norm: NormTape,
    /// Output of the attention's layer norm, input of the FFN.
    y1: Vec<f32>,
    /// `relu(Linear1(y1))`.
    hidden: Vec<f32>,
    ffn_norm: NormTape,
    /// The pass's output `[n L H, D]` (before that, the attention's `u = ctx + Q`).
    y2: Vec<f32>,
}

#[derive(Debug, Default)]
struct FusionTape {
    /// `R_c [n H, D]` and its projection.
    r_c: Vec<f32>,
    q: Vec<f32>,
    /// Projections of `R_m` (the last pass's output), `[n L H, D]`.
    k: Vec<f32>,
    v: Vec<f32>,
    /// Softmax over the scales, `[n L, H]`.
    alpha: Vec<f32>,
}

/// Working buffers that nothing reads across a step: the FFN's sum before its layer
/// norm, and the backward pass's gradients of activations.
#[derive(Debug, Default)]
struct Scratch {
    z: Vec<f32>,
    d_pre: Vec<f32>,
    d_flat: Vec<f32>,
    d_y2: Vec<f32>,
    d_z: Vec<f32>,
    d_hidden: Vec<f32>,
    d_y1: Vec<f32>,
    d_u: Vec<f32>,
    d_q: Vec<f32>,
    d_k: Vec<f32>,
    d_v: Vec<f32>,
    d_x: Vec<f32>,
    fusion: FusionScratch,
}

/// CRMF's backward buffers: gradients of its Q, K, V and of `R_c`.
#[derive(Debug, Default)]
struct FusionScratch {
    d_q: Vec<f32>,
    d_k: Vec<f32>,
    d_v: Vec<f32>,
    d_r_c: Vec<f32>,
}

/// One chunk's tape. Its buffers are kept from step to step and resized to each batch.
#[derive(Debug, Default)]
pub struct ChunkTape {
    n: usize,
    history: Vec<f32>,
    observed: Vec<u8>,
    continuity: Vec<f32>,
    passes: Vec<PassTape>,
    fusion: FusionTape,
    /// `enc_l3`'s input `[n, rows D]`, its output before the leaky ReLU, and after.
    flat: Vec<f32>,
    pre: Vec<f32>,
    post: Vec<f32>,
    scratch: Scratch,
    /// The chunk's weight gradients from the last [`backward`].
    pub grads: Option<Grads>,
}

/// `e_temp [n, D]` of a chunk; what the backward pass needs is written to `t`.
pub fn forward(
    s: Dims,
    w: &Weights,
    scale_mask: &[u8],
    pe: &[f32],
    part: Vehicles,
    t: &mut ChunkTape,
) -> Vec<f32> {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = part.observed.len() / l;
    let (steps, cells) = (n * l, n * l * h);
    let shape = attention::Shape { n, l, h, d };
    t.n = n;
    for (buf, from) in [
        (&mut t.history, part.history),
        (&mut t.continuity, part.continuity),
    ] {
        buf.clear();
        buf.extend_from_slice(from);
    }
    t.observed.clear();
    t.observed.extend_from_slice(part.observed);
    t.passes.resize_with(PASSES, PassTape::default);

    // Embedding: enc_l1 of the zero-filled history, plus PE.
    let x = sized(&mut t.passes[0].x, steps * d);
    w.enc_l1.forward(&t.history, steps, 2, x);
    for (r, row) in x.chunks_exact_mut(d).enumerate() {
        for (v, p) in row.iter_mut().zip(&pe[(r % l) * d..][..d]) {
            *v += p;
        }
    }

    for pass in 0..PASSES {
        let (done, rest) = t.passes.split_at_mut(pass + 1);
        let p = &mut done[pass];
        w.w_q
            .forward(&p.x, steps, d, sized(&mut p.q, steps * h * d));
        w.w_k
            .forward(&p.x, steps, d, sized(&mut p.k, steps * h * d));
        w.w_v
            .forward(&p.x, steps, d, sized(&mut p.v, steps * h * d));
        let u = sized(&mut p.y2, cells * d);
        let probs = sized(&mut p.probs, n * h * l * l);
        let attn = attention::Attention {
            shape,
            q: &p.q,
            k: &p.k,
            v: &p.v,
            scale_mask,
            observed: &t.observed,
        };
        attn.forward(u, probs);
        let y1 = sized(&mut p.y1, cells * d);
        layer_norm(&p.y2, w.attn_norm.0, w.attn_norm.1, y1, &mut p.attn_norm);
        // FFN: LN(Linear2(relu(Linear1(y1))) + y1).
        let hidden = sized(&mut p.hidden, cells * 2 * d);
        w.ffn1.forward(&p.y1, cells, d, hidden);
        for v in hidden.iter_mut() {
            *v = v.max(0.0);
        }
        let z = sized(&mut t.scratch.z, cells * d);
        w.ffn2.forward(&p.hidden, cells, 2 * d, z);
        for (z, y) in z.iter_mut().zip(&p.y1) {
            *z += y;
        }
        layer_norm(
            &t.scratch.z,
            w.ffn_norm.0,
            w.ffn_norm.1,
            &mut p.y2,
            &mut p.ffn_norm,
        );
        if let Some(next) = rest.first_mut() {
            w.enc_l2
                .forward(&p.y2, steps, h * d, sized(&mut next.x, steps * d));
        }
    }

    let r_m = &t.passes[PASSES - 1].y2;
    let width = s.rows * d;
    let flat = zeroed(&mut t.flat, n * width);
    match &w.fusion {
        Some(fus) => fusion_forward(s, fus, r_m, &t.continuity, flat, &mut t.fusion),
        // The ablations: enc_l2 merges the last pass too, its L rows flattened.
        None => w.enc_l2.forward(r_m, steps, h * d, flat),
    }
    let f3 = w.enc_l3.outputs();
    // Its product lands transposed in a backward buffer that is free until then.
    let pre = sized(&mut t.pre, n * f3);
    w.enc_l3
        .forward_few(&t.flat, n, width, pre, &mut t.scratch.d_pre);
    let post = sized(&mut t.post, n * f3);
    for (o, &v) in post.iter_mut().zip(&t.pre) {
        *o = if v > 0.0 { v } else { v * LEAKY_SLOPE };
    }
    let mut e_temp = vec![0.0; n * d];
    w.enc_l4.forward(&t.post, n, f3, &mut e_temp);
    e_temp
}

/// CRMF: `R_c`, the fusion over the scales, and `[F; R_c]` per vehicle into `flat`.
fn fusion_forward(
    s: Dims,
    fus: &[Dense; 3],
    r_m: &[f32],
    continuity: &[f32],
    flat: &mut [f32],
    t: &mut FusionTape,
) {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = continuity.len() / (h * l);
    let cells = n * l * h;
    let width = s.rows * d;
    // R_c[v, h] = sum_a w[v, h, a] R_m[v, h, a].
    let r_c = zeroed(&mut t.r_c, n * h * d);
    for veh in 0..n {
        for head in 0..h {
            let out = &mut r_c[(veh * h + head) * d..][..d];
            for a in 0..l {
                let weight = continuity[(veh * h + head) * l + a];
                axpy(weight, &r_m[((veh * l + a) * h + head) * d..][..d], out);
            }
        }
    }
    fus[0].forward(&t.r_c, n * h, d, sized(&mut t.q, n * h * d));
    fus[1].forward(r_m, cells, d, sized(&mut t.k, cells * d));
    fus[2].forward(r_m, cells, d, sized(&mut t.v, cells * d));
    let (r_c, q, k, v) = (&t.r_c, &t.q, &t.k, &t.v);
    let scale = 1.0 / (d as f32).sqrt();
    let alpha = sized(&mut t.alpha, n * l * h);
    for veh in 0..n {
        for a in 0..l {
            let cell = veh * l + a;
            let al = &mut alpha[cell * h..][..h];
            for head in 0..h {
                al[head] = dot(
                    &q[(veh * h + head) * d..][..d],
                    &k[(cell * h + head) * d..][..d],
                ) * scale;
            }
            softmax(al);
            let out = &mut flat[veh * width + a * d..][..d];
            for head in 0..h {
                axpy(al[head], &v[(cell * h + head) * d..][..d], out);
            }
        }
        flat[veh * width + l * d..][..h * d].copy_from_slice(&r_c[veh * h * d..][..h * d]);
    }
}

fn softmax(x: &mut [f32]) {
    let max = x.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    for v in x.iter_mut() {
        *v /= sum;
    }
}

/// The chunk's weight gradients, from `d_e [n, D]`, into `t.grads`.
pub fn backward(s: Dims, w: &Weights, scale_mask: &[u8], t: &mut ChunkTape, d_e: &[f32]) {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = t.n;
    let (steps, cells) = (n * l, n * l * h);
    let shape = attention::Shape { n, l, h, d };
    let width = s.rows * d;
    let f3 = w.enc_l3.outputs();
    let g = t.grads.get_or_insert_with(|| Grads::zeros(w));
    g.clear();
    let sc = &mut t.scratch;

    // enc_l4, the leaky ReLU, enc_l3.
    g.head[1].accumulate(&t.post, f3, d_e, n);
    let d_pre = sized(&mut sc.d_pre, n * f3);
    w.enc_l4.backward_input(d_e, n, d_pre, false);
    for (dp, &p) in d_pre.iter_mut().zip(&t.pre) {
        if p <= 0.0 {
            *dp *= LEAKY_SLOPE;
        }
    }
    g.head[0].accumulate(&t.flat, width, &sc.d_pre, n);
    let d_flat = sized(&mut sc.d_flat, n * width);
    w.enc_l3.backward_input(&sc.d_pre, n, d_flat, false);

    let last = &t.passes[PASSES - 1];
    let d_y2 = sized(&mut sc.d_y2, cells * d);
    match &w.fusion {
        Some(fus) => {
            let tapes = (&t.fusion, &mut sc.fusion);
            fusion_backward(s, fus, tapes, &last.y2, &t.continuity, &sc.d_flat, d_y2, g)
        }
        None => {
            g.dense[6].accumulate(&last.y2, h * d, &sc.d_flat, steps);
            w.enc_l2.backward_input(&sc.d_flat, steps, d_y2, false);
        }
    }

    sized(&mut sc.d_z, cells * d);
    sized(&mut sc.d_hidden, cells * 2 * d);
    sized(&mut sc.d_y1, cells * d);
    sized(&mut sc.d_u, cells * d);
    sized(&mut sc.d_q, steps * h * d);
    sized(&mut sc.d_k, steps * h * d);
    sized(&mut sc.d_v, steps * h * d);
    sized(&mut sc.d_x, steps * d);
    for pass in (0..PASSES).rev() {
        let p = &t.passes[pass];
        // FFN: y2 = LN(z), z = Linear2(relu(Linear1(y1))) + y1.
        let [attn_norm, ffn_norm] = &mut g.norms[..] else {
            unreachable!("two layer norms")
        };
        layer_norm_backward(&p.ffn_norm, w.ffn_norm.0, &sc.d_y2, &mut sc.d_z, ffn_norm);
        g.dense[5].accumulate(&p.hidden, 2 * d, &sc.d_z, cells);
        w.ffn2
            .backward_input(&sc.d_z, cells, &mut sc.d_hidden, false);
        // Written as a select, not a conditional store, so that it vectorises.
        for (dh, &hv) in sc.d_hidden.iter_mut().zip(&p.hidden) {
            *dh = if hv > 0.0 { *dh } else { 0.0 };
        }
        g.dense[4].accumulate(&p.y1, d, &sc.d_hidden, cells);
        sc.d_y1.copy_from_slice(&sc.d_z);
        w.ffn1
            .backward_input(&sc.d_hidden, cells, &mut sc.d_y1, true);
        // Attention: y1 = LN(u), u = ctx + Q.
        layer_norm_backward(
            &p.attn_norm,
            w.attn_norm.0,
            &sc.d_y1,
            &mut sc.d_u,
            attn_norm,
        );
        sc.d_q.copy_from_slice(&sc.d_u);
        sc.d_k.fill(0.0);
        sc.d_v.fill(0.0);
        let attn = attention::Attention {
            shape,
            q: &p.q,
            k: &p.k,
            v: &p.v,
            scale_mask,
            observed: &t.observed,
        };
        let grads = attention::Grads {
            dq: &mut sc.d_q,
            dk: &mut sc.d_k,
            dv: &mut sc.d_v,
        };
        attn.backward(&p.probs, &sc.d_u, grads);
        g.dense[1].accumulate(&p.x, d, &sc.d_q, steps);
        g.dense[2].accumulate(&p.x, d, &sc.d_k, steps);
        g.dense[3].accumulate(&p.x, d, &sc.d_v, steps);
        if pass > 0 {
            w.w_q.backward_input(&sc.d_q, steps, &mut sc.d_x, false);
            w.w_k.backward_input(&sc.d_k, steps, &mut sc.d_x, true);
            w.w_v.backward_input(&sc.d_v, steps, &mut sc.d_x, true);
            // x = enc_l2(previous pass's output).
            let prev = &t.passes[pass - 1];
            g.dense[6].accumulate(&prev.y2, h * d, &sc.d_x, steps);
            w.enc_l2.backward_input(&sc.d_x, steps, &mut sc.d_y2, false);
        } else {
            let projections = [(w.w_q, &sc.d_q), (w.w_k, &sc.d_k), (w.w_v, &sc.d_v)];
            embedding_backward(&t.history, steps, projections, &mut g.dense[0]);
        }
    }
}

/// `enc_l1`'s gradient from the gradients `dP` of pass 1's projections `P = x W_P^T + b_P`,
/// `x = enc_l1(history) + PE`. Its weights see only `dx^T [history, 1]`, and
/// `dx = sum_P dP W_P`, so that is `sum_P W_P^T (dP^T [history, 1])`: products with 3
/// columns instead of forming `dx`, three full-size products that nothing else reads.
fn embedding_backward(
    history: &[f32],
    steps: usize,
    projections: [(Dense, &Vec<f32>); 3],
    grad: &mut DenseGrad,
) {
    let d = grad.bias.len();
    let mut inputs = Vec::with_capacity(steps * 3);
    for xy in history.chunks_exact(2) {
        inputs.extend_from_slice(&[xy[0], xy[1], 1.0]);
    }
    let mut total = vec![0.0; d * 3];
    let mut by_output = Vec::new();
    for (layer, dp) in projections {
        let o = layer.outputs();
        let m = sized(&mut by_output, o * 3);
        matmul(
            MatMut::new(m, o, 3, 3),
            Mat::new(dp, steps, o, o).t(),
            Mat::new(&inputs, steps, 3, 3),
            false,
        );
        matmul(
            MatMut::new(&mut total, d, 3, 3),
            Mat::new(layer.weight, o, d, d).t(),
            Mat::new(&by_output, o, 3, 3),
            true,
        );
    }
    for (j, g) in total.chunks_exact(3).enumerate() {
        grad.weight[j * 2] += g[0];
        grad.weight[j * 2 + 1] += g[1];
        grad.bias[j] += g[2];
    }
}

/// CRMF's backward pass: `d_flat` in, `d_r_m` (the last pass's output) written.
#[allow(clippy::too_many_arguments)]
fn fusion_backward(
    s: Dims,
    fus: &[Dense; 3],
    (t, sc): (&FusionTape, &mut FusionScratch),
    r_m: &[f32],
    continuity: &[f32],
    d_flat: &[f32],
    d_r_m: &mut [f32],
    g: &mut Grads,
) {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = continuity.len() / (h * l);
    let cells = n * l * h;
    let width = s.rows * d;
    let scale = 1.0 / (d as f32).sqrt();
    let d_q = zeroed(&mut sc.d_q, n * h * d);
    let d_k = zeroed(&mut sc.d_k, cells * d);
    let d_v = zeroed(&mut sc.d_v, cells * d);
    let d_r_c = sized(&mut sc.d_r_c, n * h * d);
    let mut d_alpha = vec![0.0; h];
    for veh in 0..n {
        for a in 0..l {
            let cell = veh * l + a;
            let d_f = &d_flat[veh * width + a * d..][..d];
            let al = &t.alpha[cell * h..][..h];
            let mut weighted = 0.0;
            for head in 0..h {
                let row = (cell * h + head) * d;
                d_alpha[head] = dot(d_f, &t.v[row..][..d]);
                weighted += al[head] * d_alpha[head];
                axpy(al[head], d_f, &mut d_v[row..][..d]);
            }
            for head in 0..h {
                let row = (cell * h + head) * d;
                let ds = al[head] * (d_alpha[head] - weighted) * scale;
                axpy(ds, &t.k[row..][..d], &mut d_q[(veh * h + head) * d..][..d]);
                axpy(ds, &t.q[(veh * h + head) * d..][..d], &mut d_k[row..][..d]);
            }
        }
        d_r_c[veh * h * d..][..h * d].copy_from_slice(&d_flat[veh * width + l * d..][..h * d]);
    }
    g.fusion[0].accumulate(&t.r_c, d, d_q, n * h);
    fus[0].backward_input(d_q, n * h, d_r_c, true);
    g.fusion[1].accumulate(r_m, d, d_k, cells);
    g.fusion[2].accumulate(r_m, d, d_v, cells);
    fus[1].backward_input(d_k, cells, d_r_m, false);
    fus[2].backward_input(d_v, cells, d_r_m, true);
    // R_c's weighted sum over the steps.
    for veh in 0..n {
        for head in 0..h {
            let d_rc = &d_r_c[(veh * h + head) * d..][..d];
            for a in 0..l {
                let weight = continuity[(veh * h + head) * l + a];
                axpy(
                    weight,
                    d_rc,
                    &mut d_r_m[((veh * l + a) * h + head) * d..][..d],
                );
            }
        }
    }
}
