//! One chunk of vehicles through the encoder, forward and backward.
//!
//! Layout: a pass's per-step buffers (its input, Q, K, V) are `[n * L, width]`; after the
//! attention every buffer is `[n * L * H, D]`, row `(v * L + a) * H + h`, so that the heads
//! of a step lie side by side and `enc_l2`'s merge reads them as one row of `H * D`.

use super::attention::{self, axpy, dot};
use super::layers::{layer_norm, layer_norm_backward, Dense, NormTape};
use super::{Grads, Vehicles, Weights};
use crate::config::Config;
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

#[derive(Debug)]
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
    /// The pass's output `[n L H, D]`.
    y2: Vec<f32>,
}

#[derive(Debug)]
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

#[derive(Debug)]
pub struct ChunkTape {
    n: usize,
    history: Vec<f32>,
    observed: Vec<u8>,
    continuity: Vec<f32>,
    passes: Vec<PassTape>,
    fusion: Option<FusionTape>,
    /// `enc_l3`'s input `[n, rows D]`, its output before the leaky ReLU, and after.
    flat: Vec<f32>,
    pre: Vec<f32>,
    post: Vec<f32>,
}

/// `e_temp [n, D]` of a chunk and its tape.
pub fn forward(
    s: Dims,
    w: &Weights,
    scale_mask: &[u8],
    pe: &[f32],
    part: Vehicles,
) -> (Vec<f32>, ChunkTape) {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = part.observed.len() / l;
    let (steps, cells) = (n * l, n * l * h);
    let shape = attention::Shape { n, l, h, d };

    // Embedding: enc_l1 of the zero-filled history, plus PE.
    let mut x = vec![0.0; steps * d];
    w.enc_l1.forward(part.history, steps, 2, &mut x);
    for (r, row) in x.chunks_exact_mut(d).enumerate() {
        for (v, p) in row.iter_mut().zip(&pe[(r % l) * d..][..d]) {
            *v += p;
        }
    }

    let mut passes = Vec::with_capacity(PASSES);
    for pass in 0..PASSES {
        let mut q = vec![0.0; steps * h * d];
        let (mut k, mut v) = (q.clone(), q.clone());
        w.w_q.forward(&x, steps, d, &mut q);
        w.w_k.forward(&x, steps, d, &mut k);
        w.w_v.forward(&x, steps, d, &mut v);
        let mut u = vec![0.0; cells * d];
        let mut probs = vec![0.0; n * h * l * l];
        attention::forward(
            shape,
            &q,
            &k,
            &v,
            scale_mask,
            part.observed,
            &mut u,
            &mut probs,
        );
        let mut y1 = vec![0.0; cells * d];
        let attn_norm = layer_norm(&u, w.attn_norm.0, w.attn_norm.1, &mut y1);
        // FFN: LN(Linear2(relu(Linear1(y1))) + y1).
        let mut hidden = vec![0.0; cells * 2 * d];
        w.ffn1.forward(&y1, cells, d, &mut hidden);
        for v in &mut hidden {
            *v = v.max(0.0);
        }
        let mut z = vec![0.0; cells * d];
        w.ffn2.forward(&hidden, cells, 2 * d, &mut z);
        for (z, y) in z.iter_mut().zip(&y1) {
            *z += y;
        }
        let mut y2 = u; // reuse: u is not needed any more
        let ffn_norm = layer_norm(&z, w.ffn_norm.0, w.ffn_norm.1, &mut y2);
        let next = if pass + 1 < PASSES {
            let mut merged = vec![0.0; steps * d];
            w.enc_l2.forward(&y2, steps, h * d, &mut merged);
            merged
        } else {
            Vec::new()
        };
        passes.push(PassTape {
            x: std::mem::replace(&mut x, next),
            q,
            k,
            v,
            probs,
            attn_norm,
            y1,
            hidden,
            ffn_norm,
            y2,
        });
    }

    let r_m = &passes[PASSES - 1].y2;
    let width = s.rows * d;
    let mut flat = vec![0.0; n * width];
    let fusion = match &w.fusion {
        Some(fus) => Some(fusion_forward(s, fus, r_m, part.continuity, &mut flat)),
        None => {
            // The ablations: enc_l2 merges the last pass too, its L rows flattened.
            w.enc_l2.forward(r_m, steps, h * d, &mut flat);
            None
        }
    };
    let f3 = w.enc_l3.outputs();
    let mut pre = vec![0.0; n * f3];
    w.enc_l3.forward(&flat, n, width, &mut pre);
    let post: Vec<f32> = pre
        .iter()
        .map(|&v| if v > 0.0 { v } else { v * LEAKY_SLOPE })
        .collect();
    let mut e_temp = vec![0.0; n * d];
    w.enc_l4.forward(&post, n, f3, &mut e_temp);
    let tape = ChunkTape {
        n,
        history: part.history.to_vec(),
        observed: part.observed.to_vec(),
        continuity: part.continuity.to_vec(),
        passes,
        fusion,
        flat,
        pre,
        post,
    };
    (e_temp, tape)
}

/// CRMF: `R_c`, the fusion over the scales, and `[F; R_c]` per vehicle into `flat`.
fn fusion_forward(
    s: Dims,
    fus: &[Dense; 3],
    r_m: &[f32],
    continuity: &[f32],
    flat: &mut [f32],
) -> FusionTape {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = continuity.len() / (h * l);
    let cells = n * l * h;
    let width = s.rows * d;
    // R_c[v, h] = sum_a w[v, h, a] R_m[v, h, a].
    let mut r_c = vec![0.0; n * h * d];
    for veh in 0..n {
        for head in 0..h {
            let out = &mut r_c[(veh * h + head) * d..][..d];
            for a in 0..l {
                let weight = continuity[(veh * h + head) * l + a];
                axpy(weight, &r_m[((veh * l + a) * h + head) * d..][..d], out);
            }
        }
    }
    let mut q = vec![0.0; n * h * d];
    fus[0].forward(&r_c, n * h, d, &mut q);
    let mut k = vec![0.0; cells * d];
    let mut v = vec![0.0; cells * d];
    fus[1].forward(r_m, cells, d, &mut k);
    fus[2].forward(r_m, cells, d, &mut v);
    let scale = 1.0 / (d as f32).sqrt();
    let mut alpha = vec![0.0; n * l * h];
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
    FusionTape {
        r_c,
        q,
        k,
        v,
        alpha,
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

/// Adds the chunk's gradients, from `d_e [n, D]`, into `g`.
pub fn backward(
    s: Dims,
    w: &Weights,
    scale_mask: &[u8],
    t: &ChunkTape,
    d_e: &[f32],
    g: &mut Grads,
) {
    let (l, h, d) = (s.l, s.h, s.d);
    let n = t.n;
    let (steps, cells) = (n * l, n * l * h);
    let shape = attention::Shape { n, l, h, d };
    let width = s.rows * d;
    let f3 = w.enc_l3.outputs();

    // enc_l4, the leaky ReLU, enc_l3.
    g.head[1].accumulate(&t.post, f3, d_e, n);
    let mut d_pre = vec![0.0; n * f3];
    w.enc_l4.backward_input(d_e, n, &mut d_pre, false);
    for (dp, &p) in d_pre.iter_mut().zip(&t.pre) {
        if p <= 0.0 {
            *dp *= LEAKY_SLOPE;
        }
    }
    g.head[0].accumulate(&t.flat, width, &d_pre, n);
    let mut d_flat = vec![0.0; n * width];
    w.enc_l3.backward_input(&d_pre, n, &mut d_flat, false);
    drop(d_pre);

    let last = &t.passes[PASSES - 1];
    let mut d_y2 = vec![0.0; cells * d];
    match (&w.fusion, &t.fusion) {
        (Some(fus), Some(ft)) => {
            fusion_backward(s, fus, ft, &last.y2, &t.continuity, &d_flat, &mut d_y2, g)
        }
        _ => {
            g.dense[6].accumulate(&last.y2, h * d, &d_flat, steps);
            w.enc_l2.backward_input(&d_flat, steps, &mut d_y2, false);
        }
    }
    drop(d_flat);

    let mut d_z = vec![0.0; cells * d];
    let mut d_hidden = vec![0.0; cells * 2 * d];
    let mut d_y1 = vec![0.0; cells * d];
    let mut d_u = vec![0.0; cells * d];
    let mut d_k = vec![0.0; steps * h * d];
    let mut d_v = vec![0.0; steps * h * d];
    let mut d_x = vec![0.0; steps * d];
    for pass in (0..PASSES).rev() {
        let p = &t.passes[pass];
        // FFN: y2 = LN(z), z = Linear2(relu(Linear1(y1))) + y1.
        let (ng, rest) = g.norms.split_at_mut(1);
        let ffn_norm = &mut rest[0];
        layer_norm_backward(
            &p.ffn_norm,
            w.ffn_norm.0,
            &d_y2,
            &mut d_z,
            &mut ffn_norm.gamma,
            &mut ffn_norm.beta,
        );
        g.dense[5].accumulate(&p.hidden, 2 * d, &d_z, cells);
        w.ffn2.backward_input(&d_z, cells, &mut d_hidden, false);
        for (dh, &hv) in d_hidden.iter_mut().zip(&p.hidden) {
            if hv <= 0.0 {
                *dh = 0.0;
            }
        }
        g.dense[4].accumulate(&p.y1, d, &d_hidden, cells);
        d_y1.copy_from_slice(&d_z);
        w.ffn1.backward_input(&d_hidden, cells, &mut d_y1, true);
        // Attention: y1 = LN(u), u = ctx + Q.
        let attn_norm = &mut ng[0];
        layer_norm_backward(
            &p.attn_norm,
            w.attn_norm.0,
            &d_y1,
            &mut d_u,
            &mut attn_norm.gamma,
            &mut attn_norm.beta,
        );
        let mut d_q = d_u.clone();
        d_k.fill(0.0);
        d_v.fill(0.0);
        attention::backward(
            shape,
            &p.q,
            &p.k,
            &p.v,
            &p.probs,
            scale_mask,
            &t.observed,
            &d_u,
            &mut d_q,
            &mut d_k,
            &mut d_v,
        );
        g.dense[1].accumulate(&p.x, d, &d_q, steps);
        g.dense[2].accumulate(&p.x, d, &d_k, steps);
        g.dense[3].accumulate(&p.x, d, &d_v, steps);
        w.w_q.backward_input(&d_q, steps, &mut d_x, false);
        w.w_k.backward_input(&d_k, steps, &mut d_x, true);
        w.w_v.backward_input(&d_v, steps, &mut d_x, true);
        if pass > 0 {
            // x = enc_l2(previous pass's output).
            let prev = &t.passes[pass - 1];
            g.dense[6].accumulate(&prev.y2, h * d, &d_x, steps);
            w.enc_l2.backward_input(&d_x, steps, &mut d_y2, false);
        } else {
            g.dense[0].accumulate(&t.history, 2, &d_x, steps);
        }
    }
}

/// CRMF's backward pass: `d_flat` in, `d_r_m` (the last pass's output) written.
#[allow(clippy::too_many_arguments)]
fn fusion_backward(
    s: Dims,
    fus: &[Dense; 3],
    t: &FusionTape,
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
    let mut d_q = vec![0.0; n * h * d];
    let mut d_k = vec![0.0; cells * d];
    let mut d_v = vec![0.0; cells * d];
    let mut d_r_c = vec![0.0; n * h * d];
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
    g.fusion[0].accumulate(&t.r_c, d, &d_q, n * h);
    fus[0].backward_input(&d_q, n * h, &mut d_r_c, true);
    g.fusion[1].accumulate(r_m, d, &d_k, cells);
    g.fusion[2].accumulate(r_m, d, &d_v, cells);
    fus[1].backward_input(&d_k, cells, d_r_m, false);
    fus[2].backward_input(&d_v, cells, d_r_m, true);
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
