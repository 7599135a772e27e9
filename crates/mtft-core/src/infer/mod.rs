//! The inference path: the forward pass (`docs/model.md`) on plain f32 buffers, with the
//! weights rearranged once at load. [`crate::Mtft::predict`] uses it; training, and the
//! f64 gradient checks, use the candle graph in [`crate::model`]. Both compute the same
//! function, and both are checked against the NumPy reference (tests/parity.rs).
//!
//! Why a second path: at one scene (9 vehicles) candle's per-op tensors (allocation,
//! dispatch, a contiguous copy per head split) and its single-threaded small matrix
//! products cost more than the arithmetic (issue 7). Here:
//! - both threads work even on one scene: the per-step layers (Q/K/V, FFN, `enc_l2`) split
//!   the steps evenly (attention included: Q/K/V are double-buffered, so a pass is one
//!   parallel region), CRMF the vehicles, and `enc_l3`/`enc_l4` split `enc_l3`'s output
//!   columns; the pass runs on a pool worker, so each split is cheap;
//! - `enc_l3` (by far the largest weights, for a few rows at a few scenes) is packed for
//!   streaming ([`crate::infer::panels`]; as f16 when every weight is an f16 value, on AVX-512);
//! - no bias is written into an output before its product: QKV's is a last input row
//!   (`enc_l2`'s output ends in a column of ones), FFN1's is added with the ReLU, FFN2's
//!   with its layer norm;
//! - Q, K and V are one product (`D -> 3HD`), read per head in place, and the encoder's
//!   buffers are laid out `[n, L, H, D]`, so `enc_l2` needs no transpose;
//! - attention is written out (20 x 20 products are too small for gemm) over only the keys
//!   a query sees, in the CPU's SIMD width (pulp's run-time dispatch);
//! - exact rewrites of linear algebra (they change rounding only, at f32 precision):
//!   pass 1's Q/K/V fold `enc_l1` and PE into a `2 -> 3HD` map plus a per-step bias; CRMF
//!   applies `W_K` to the query instead of to the H x L keys (`<q, W k + b> = <W^T q, k> +
//!   <q, b>`), and `W_V` after the mix over scales (the weights `alpha` sum to 1); the
//!   decoder's cell input is its state, so `W_ih + W_hh` is one matrix.

pub mod panels;

use std::sync::Mutex;

use candle_core::{DType, Storage};
use candle_nn::VarBuilder;
use pulp::{Arch, Scalar, Simd, WithSimd};
use rayon::prelude::*;

use crate::config::Config;
use crate::matmul::{matmul, Mat, MatMut};
use crate::model::encoder::PASSES;
use crate::model::masks::{
    continuity_weights, information_increment, observation_mask, scale_mask,
};
use crate::model::nn::LayerNorm;
use crate::model::positional_encoding;
use panels::Panels;

/// The forward pass's outputs, row-major.
#[derive(Clone, Debug)]
pub struct Output {
    /// `[B, T, 2]`, metres in each scene's frame.
    pub prediction: Vec<f32>,
    /// `[N, D]`.
    pub e_temp: Vec<f32>,
    /// `[B, D]`.
    pub v_tar: Vec<f32>,
}

/// `y = x W^T + b` with `W^T [in, out]` stored row-major.
#[derive(Clone, Debug)]
struct Dense {
    w_t: Vec<f32>,
    bias: Vec<f32>,
    inputs: usize,
    outputs: usize,
}

impl Dense {
    fn load(
        vb: &VarBuilder,
        name: &str,
        inputs: usize,
        outputs: usize,
    ) -> candle_core::Result<Self> {
        let w_t = with_values(vb, (outputs, inputs), &format!("{name}.weight"), |w| {
            transpose(w, outputs, inputs)
        })?;
        Ok(Dense {
            w_t,
            bias: values(vb, outputs, &format!("{name}.bias"))?,
            inputs,
            outputs,
        })
    }

    /// Several layers with the same input side by side: `[in, out_1 + out_2 + ...]`.
    fn concat(parts: &[Dense]) -> Dense {
        let inputs = parts[0].inputs;
        let outputs = parts.iter().map(|p| p.outputs).sum();
        let mut w_t = Vec::with_capacity(inputs * outputs);
        for r in 0..inputs {
            for p in parts {
                w_t.extend_from_slice(&p.w_t[r * p.outputs..(r + 1) * p.outputs]);
            }
        }
        Dense {
            w_t,
            bias: parts.iter().flat_map(|p| p.bias.iter().copied()).collect(),
            inputs,
            outputs,
        }
    }

    /// The first `n` outputs only.
    fn first_outputs(&self, n: usize) -> Dense {
        Dense {
            w_t: self
                .w_t
                .chunks_exact(self.outputs)
                .flat_map(|row| row[..n].iter().copied())
                .collect(),
            bias: self.bias[..n].to_vec(),
            inputs: self.inputs,
            outputs: n,
        }
    }

    /// `y [rows, out] = x [rows, in] W^T + b`.
    #[inline(always)]
    fn apply(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.apply_strided(x, rows, y, self.outputs);
    }

    /// `y [rows, out] = x [rows, in] W^T`, the bias left out: for a caller that adds it
    /// in a pass over `y` it makes anyway, instead of writing `y` once more first.
    fn product(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.gemm(x, rows, y, self.outputs, false);
    }

    /// `y = x W^T + b` into rows `row_stride` apart (columns past `out` untouched).
    fn apply_strided(&self, x: &[f32], rows: usize, y: &mut [f32], row_stride: usize) {
        for row in y.chunks_mut(row_stride).take(rows) {
            row[..self.outputs].copy_from_slice(&self.bias);
        }
        self.gemm(x, rows, y, row_stride, true);
    }

    /// The bias as one more input row of `W^T`: `[x, 1] W'^T = x W^T + b`, so a product
    /// whose inputs end in a column of ones needs no pass to set the bias first.
    fn bias_as_input(mut self) -> Dense {
        self.w_t.extend_from_slice(&self.bias);
        self.inputs += 1;
        self.bias.iter_mut().for_each(|b| *b = 0.0);
        self
    }

    /// `y += x W^T` (no bias).
    fn accumulate(&self, x: &[f32], rows: usize, y: &mut [f32]) {
        self.gemm(x, rows, y, self.outputs, true);
    }

    /// `x W^T` into (or, `accumulate`, added to) rows of `y` `row_stride` apart.
    fn gemm(&self, x: &[f32], rows: usize, y: &mut [f32], row_stride: usize, accumulate: bool) {
        let (i, o) = (self.inputs, self.outputs);
        matmul(
            MatMut::new(y, rows, o, row_stride),
            Mat::new(x, rows, i, i),
            Mat::new(&self.w_t, i, o, o),
            accumulate,
        );
    }
}

#[derive(Clone, Debug)]
struct Norm {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Norm {
    fn load(vb: &VarBuilder, name: &str, dim: usize) -> candle_core::Result<Self> {
        Ok(Norm {
            weight: values(vb, dim, &format!("{name}.weight"))?,
            bias: values(vb, dim, &format!("{name}.bias"))?,
        })
    }

    /// Layer norm of every row of `x` in place (biased variance, eps 1e-5).
    #[inline(always)]
    fn apply<S: Simd>(&self, simd: S, x: &mut [f32]) {
        let d = self.weight.len();
        for row in x.chunks_exact_mut(d) {
            self.normalize(simd, row);
        }
    }

    /// `LN(x + shift)` of every row, `shift` added to each row just before its norm (one
    /// pass over `x`, not two).
    #[inline(always)]
    fn apply_shifted<S: Simd>(&self, simd: S, x: &mut [f32], shift: &[f32]) {
        let d = self.weight.len();
        for row in x.chunks_exact_mut(d) {
            row.iter_mut().zip(shift).for_each(|(v, s)| *v += s);
            self.normalize(simd, row);
        }
    }

    #[inline(always)]
    fn normalize<S: Simd>(&self, simd: S, row: &mut [f32]) {
        let d = self.weight.len();
        let mean = sum(simd, row) / d as f32;
        let var = squared_deviation(simd, row, mean) / d as f32;
        let inv = 1.0 / (var + LayerNorm::EPS).sqrt();
        for ((v, w), b) in row.iter_mut().zip(&self.weight).zip(&self.bias) {
            *v = (*v - mean) * inv * w + b;
        }
    }
}

/// CRMF's `MultiScaleFus` in the rewritten form (module docs).
#[derive(Clone, Debug)]
struct Fusion {
    w_q: Dense,
    /// `W_K [out, in]` as stored: `q W_K` is `W_K^T q`.
    w_k: Vec<f32>,
    b_k: Vec<f32>,
    w_v: Dense,
}

/// Vehicles whose encoder runs at once (see `Plan::forward_on_pool`): above the
/// [`crate::PREDICT_CHUNK_ROWS`] of a chunk of scenes, so that only a scene of
/// hundreds of vehicles is split.
const TEMPORAL_ROWS: usize = 256;

/// The model's weights, arranged for [`Plan::forward`].
#[derive(Clone, Debug)]
pub struct Plan {
    l: usize,
    t: usize,
    d: usize,
    h: usize,
    temporal_rows: usize,
    scale_mask: Vec<u8>,
    /// Pass 1's Q/K/V: `x [2] -> 3HD` (enc_l1 folded in) ...
    embed_qkv: Vec<f32>,
    /// ... plus this per-step term `[L, 3HD]` (PE and the biases).
    embed_qkv_bias: Vec<f32>,
    /// `TempEL.enc_self_attn` W_Q, W_K, W_V side by side, with the bias as a last input
    /// ([`Dense::bias_as_input`]): `D + 1 -> 3HD`.
    qkv_biased: Dense,
    attn_norm: Norm,
    ffn1: Dense,
    ffn2: Dense,
    ffn_norm: Norm,
    enc_l2: Dense,
    fusion: Option<Fusion>,
    /// `enc_l3` packed for streaming ([`Panels`]), and its bias.
    enc_l3: Panels,
    enc_l3_bias: Vec<f32>,
    enc_l4: Dense,
    /// `GlobalSocial` head 0 of W_Q, W_K, W_V side by side: `D -> 3D`.
    social_qkv: Dense,
    social_norm: Norm,
    /// `dec_LT` with `W_ih + W_hh` (its input is its state): `D -> 4D`.
    lstm: Dense,
    dec_l1: Dense,
    dec_l2: Dense,
    dec_l3: Dense,
    scratch: Scratch,
}

/// The large buffers of a forward pass (this and the next pass's Q/K/V, the encoder's
/// output, the FFN's hidden layer, the flattened rows), kept between calls: allocating them
/// afresh each time costs page faults and zeroing (~45 MB at
/// [`crate::PREDICT_CHUNK_ROWS`] vehicles).
#[derive(Debug, Default)]
struct Scratch(Mutex<Vec<[Vec<f32>; 5]>>);

impl Scratch {
    /// A set of buffers (new and empty if every kept set is in use).
    fn take(&self) -> [Vec<f32>; 5] {
        self.0
            .lock()
            .map(|mut kept| kept.pop())
            .ok()
            .flatten()
            .unwrap_or_default()
    }

    fn give_back(&self, buffers: [Vec<f32>; 5]) {
        if let Ok(mut kept) = self.0.lock() {
            kept.push(buffers);
        }
    }
}

impl Clone for Scratch {
    fn clone(&self) -> Self {
        Scratch::default()
    }
}

impl Plan {
    /// From a VarBuilder whose names are the checkpoint keys (any stored dtype).
    pub fn new(vb: &VarBuilder, config: &Config) -> candle_core::Result<Self> {
        let (l, t, d, h) = (
            config.history_len,
            config.future_len,
            config.hidden,
            config.heads,
        );
        let attn = |prefix: &str| -> candle_core::Result<[Dense; 3]> {
            Ok([
                Dense::load(vb, &format!("{prefix}.W_Q"), d, h * d)?,
                Dense::load(vb, &format!("{prefix}.W_K"), d, h * d)?,
                Dense::load(vb, &format!("{prefix}.W_V"), d, h * d)?,
            ])
        };
        let qkv = Dense::concat(&attn("TempEL.enc_self_attn")?);
        let social = attn("GlobalSocial")?.map(|p| p.first_outputs(d));

        // Pass 1: E = x W1^T + b1 + PE, so E W^T + b = x (W1^T W^T) + ((b1 + PE) W^T + b).
        let enc_l1 = Dense::load(vb, "enc_l1", 2, d)?;
        let mut embed_qkv = vec![0.0; 2 * qkv.outputs];
        qkv.accumulate(&enc_l1.w_t, 2, &mut embed_qkv);
        let mut pe = positional_encoding(l, d);
        for row in pe.chunks_exact_mut(d) {
            row.iter_mut().zip(&enc_l1.bias).for_each(|(v, b)| *v += b);
        }
        let mut embed_qkv_bias = vec![0.0; l * qkv.outputs];
        qkv.apply(&pe, l, &mut embed_qkv_bias);

        let fusion = if config.variant.has_crmf() {
            let k = "MultiScaleFus.W_K";
            Some(Fusion {
                w_q: Dense::load(vb, "MultiScaleFus.W_Q", d, d)?,
                w_k: values(vb, (d, d), &format!("{k}.weight"))?,
                b_k: values(vb, d, &format!("{k}.bias"))?,
                w_v: Dense::load(vb, "MultiScaleFus.W_V", d, d)?,
            })
        } else {
            None
        };
        let flat = config.temporal_rows() * d;

        let cell = |name: &str| values(vb, (4 * d, d), &format!("dec_LT.{name}"));
        let w = cell("weight_ih")?
            .iter()
            .zip(cell("weight_hh")?)
            .map(|(a, b)| a + b)
            .collect::<Vec<_>>();
        let bias = |name: &str| values(vb, 4 * d, &format!("dec_LT.{name}"));
        let lstm = Dense {
            w_t: transpose(&w, 4 * d, d),
            bias: bias("bias_ih")?
                .iter()
                .zip(bias("bias_hh")?)
                .map(|(a, b)| a + b)
                .collect(),
            inputs: d,
            outputs: 4 * d,
        };

        Ok(Plan {
            l,
            t,
            d,
            h,
            temporal_rows: config.temporal_rows(),
            scale_mask: scale_mask(h, l, config.variant.has_scale_masks()),
            embed_qkv,
            embed_qkv_bias,
            qkv_biased: qkv.bias_as_input(),
            attn_norm: Norm::load(vb, "TempEL.enc_self_attn.layer_norm", d)?,
            ffn1: Dense::load(vb, "TempEL.ffn.Linear1", d, 2 * d)?,
            ffn2: Dense::load(vb, "TempEL.ffn.Linear2", 2 * d, d)?,
            ffn_norm: Norm::load(vb, "TempEL.ffn.layer_norm", d)?,
            enc_l2: Dense::load(vb, "enc_l2", h * d, d)?,
            fusion,
            // Packed straight from the checkpoint's tensor: at 20 MB, no copy on the way.
            enc_l3: with_values(vb, (flat / 2, flat), "enc_l3.weight", |w| {
                Panels::new(w, flat, flat / 2)
            })?,
            enc_l3_bias: values(vb, flat / 2, "enc_l3.bias")?,
            enc_l4: Dense::load(vb, "enc_l4", flat / 2, d)?,
            social_qkv: Dense::concat(&social),
            social_norm: Norm::load(vb, "GlobalSocial.layer_norm", d)?,
            lstm,
            dec_l1: Dense::load(vb, "dec_l1", d, d / 2)?,
            dec_l2: Dense::load(vb, "dec_l2", d / 2, d / 4)?,
            dec_l3: Dense::load(vb, "dec_l3", d / 4, 2)?,
            scratch: Scratch::default(),
        })
    }

    /// One batch: zero-filled `history [N, L, 2]`, `observed [N, L]` (0/1), and the scene
    /// sizes (already checked by the caller). Uses the current rayon pool's threads.
    pub fn forward(&self, history: &[f32], observed: &[u8], scene_sizes: &[usize]) -> Output {
        // On a pool thread, so the parallel parts below fork from a worker (cheap), not
        // from the caller's thread (a wake-up and a sleep each).
        rayon::scope(|_| self.forward_on_pool(history, observed, scene_sizes))
    }

    fn forward_on_pool(&self, history: &[f32], observed: &[u8], scene_sizes: &[usize]) -> Output {
        // e_temp is per vehicle and the interaction reads only e_temp ([n, D]), so the
        // encoder's buffers (~0.5 MB a vehicle) are sized for a piece of at most
        // TEMPORAL_ROWS vehicles, not for the whole of a scene of thousands.
        let l = self.l;
        let n = observed.len() / l;
        let mut e_temp = Vec::with_capacity(n * self.d);
        for start in (0..n).step_by(TEMPORAL_ROWS) {
            let end = (start + TEMPORAL_ROWS).min(n);
            e_temp.extend(self.temporal(
                &history[start * l * 2..end * l * 2],
                &observed[start * l..end * l],
            ));
        }
        let v_tar = self.interaction(&e_temp, scene_sizes);
        let prediction = self.decoder(&v_tar, scene_sizes.len());
        Output {
            prediction,
            e_temp,
            v_tar,
        }
    }

    /// `e_temp [n, D]` of the vehicles of `history [n, L, 2]`: embedding, the encoder
    /// passes, CRMF (or the ablations' merge), `enc_l3` and `enc_l4`.
    fn temporal(&self, history: &[f32], observed: &[u8]) -> Vec<f32> {
        let (l, d, h) = (self.l, self.d, self.h);
        let n = observed.len() / l;
        let steps = n * l;
        let threads = rayon::current_num_threads().clamp(1, n);
        // A pass is per step once its Q/K/V are known: each thread takes a share of the
        // steps (evenly, even on one scene), reads the K/V of every step of their vehicles
        // and writes the next pass's Q/K/V into the other buffer. CRMF splits the vehicles.
        let vehicles = n.div_ceil(threads);
        let part = steps.div_ceil(threads);
        let width = self.qkv_biased.outputs;
        let blocked = observation_mask(&self.scale_mask, observed, h, l);
        let [mut qkv, mut next_qkv, mut y, mut hidden, mut flat] = self.scratch.take();
        // Every value of these is written before it is read.
        let flat_width = self.temporal_rows * d;
        qkv.resize(steps * width, 0.0);
        next_qkv.resize(steps * width, 0.0);
        y.resize(steps * h * d, 0.0); // [n, L, H, D]
        hidden.resize(steps * h * 2 * d, 0.0);
        flat.resize(n * flat_width, 0.0);

        qkv.par_chunks_mut(part * width)
            .zip(history.par_chunks(part * 2))
            .enumerate()
            .for_each(|(p, (qkv, history))| self.embed(p * part, history, qkv));
        for pass in 0..PASSES {
            let merge = pass + 1 < PASSES;
            let (current, blocked) = (&qkv, &blocked);
            y.par_chunks_mut(part * h * d)
                .zip(hidden.par_chunks_mut(part * h * 2 * d))
                .zip(next_qkv.par_chunks_mut(part * width))
                .enumerate()
                .for_each(|(p, ((y, hidden), next))| {
                    Arch::new().dispatch(PassJob {
                        plan: self,
                        first_step: p * part,
                        qkv: current,
                        blocked,
                        y,
                        hidden,
                        next_qkv: merge.then_some(next),
                    })
                });
            std::mem::swap(&mut qkv, &mut next_qkv);
        }

        flat.par_chunks_mut(vehicles * flat_width)
            .zip(y.par_chunks(vehicles * l * h * d))
            .zip(blocked.par_chunks(vehicles * h * l * l))
            .for_each(|((out, r_m), blocked)| match &self.fusion {
                Some(fusion) => self.crmf(fusion, r_m, blocked, out),
                None => self.enc_l2.apply(r_m, r_m.len() / (h * d), out),
            });

        let e_temp = self.temporal_head(&flat, n, threads);
        self.scratch.give_back([qkv, next_qkv, y, hidden, flat]);
        e_temp
    }

    /// Pass 1's Q/K/V straight from the positions, for the steps from `first_step` on.
    fn embed(&self, first_step: usize, history: &[f32], qkv: &mut [f32]) {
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
    fn pass<S: Simd>(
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
        for (s, heads) in (first_step..).zip(y.chunks_exact_mut(h * d)) {
            let (vehicle, a) = (s / l, s % l);
            let steps = &qkv[vehicle * l * width..(vehicle + 1) * l * width];
            for (head, o) in heads.chunks_exact_mut(d).enumerate() {
                let at =
                    |step: usize, part: usize| &steps[step * width + (part * h + head) * d..][..d];
                let keys = &blocked[((vehicle * h + head) * l + a) * l..][..l];
                let q = at(a, 0);
                for ((b, w), &k) in weights.iter_mut().enumerate().zip(keys) {
                    *w = if k == 0 {
                        dot(simd, q, at(b, 1)) / scale
                    } else {
                        f32::NEG_INFINITY
                    };
                }
                masked_softmax(&mut weights);
                // The residual is the projected query of the head.
                o.copy_from_slice(q);
                for (b, &w) in weights.iter().enumerate() {
                    if w != 0.0 {
                        axpy(simd, w, at(b, 2), o);
                    }
                }
            }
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
            // enc_l2's output with a column of ones for `qkv_biased`.
            let mut x = vec![1.0; steps * (d + 1)];
            self.enc_l2.apply_strided(y, steps, &mut x, d + 1);
            self.qkv_biased.product(&x, steps, qkv);
        }
    }

    /// CRMF: `[F; R_c]` of a group of vehicles into `out [n, (L + H) D]`, from `R_m` in `y`.
    fn crmf(&self, fusion: &Fusion, y: &[f32], blocked: &[u8], out: &mut [f32]) {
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
                for (head, s) in alpha.iter_mut().enumerate() {
                    let k = (i * h + head) * d;
                    *s = (dot(Scalar, &q_k[k..k + d], &r[head * d..][..d]) + q_b[i * h + head])
                        / scale;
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

    /// `e_temp = enc_l4(leaky(enc_l3(flat)))`, `[n, D]`, with `enc_l3`'s output panels
    /// (and the matching rows of `enc_l4`) split between the threads.
    fn temporal_head(&self, flat: &[f32], n: usize, threads: usize) -> Vec<f32> {
        let (l3, l4) = (&self.enc_l3, &self.enc_l4);
        let share = l3.panels().div_ceil(threads);
        let parts: Vec<Vec<f32>> = (0..l3.panels().div_ceil(share))
            .into_par_iter()
            .map(|p| {
                let panels = p * share..((p + 1) * share).min(l3.panels());
                let cols = l3.columns(panels.clone());
                let w = cols.len();
                let mut hidden = vec![0.0; n * w];
                fill_rows(&mut hidden, &self.enc_l3_bias[cols.clone()], n);
                l3.accumulate(flat, n, panels, &mut hidden);
                hidden.iter_mut().for_each(|v| *v = leaky(*v));
                let mut e = vec![0.0; n * l4.outputs];
                matmul(
                    MatMut::new(&mut e, n, l4.outputs, l4.outputs),
                    Mat::new(&hidden, n, w, w),
                    Mat::new(
                        &l4.w_t[cols.start * l4.outputs..],
                        w,
                        l4.outputs,
                        l4.outputs,
                    ),
                    false,
                );
                e
            })
            .collect();
        let mut e_temp = vec![0.0; n * l4.outputs];
        fill_rows(&mut e_temp, &l4.bias, n);
        for part in parts {
            e_temp.iter_mut().zip(part).for_each(|(e, p)| *e += p);
        }
        e_temp
    }

    /// `GlobalSocial`, head 0 at each target over its scene's vehicles: `v_tar [B, D]`.
    fn interaction(&self, e_temp: &[f32], scene_sizes: &[usize]) -> Vec<f32> {
        let d = self.d;
        let n = e_temp.len() / d;
        let mut qkv = vec![0.0; n * 3 * d];
        self.social_qkv.apply(e_temp, n, &mut qkv);
        let scale = (d as f32).sqrt();
        let mut v_tar = vec![0.0; scene_sizes.len() * d];
        let mut start = 0;
        for (s, &size) in scene_sizes.iter().enumerate() {
            let rows = &qkv[start * 3 * d..(start + size) * 3 * d];
            let q = &rows[..d];
            let mut weights: Vec<f32> = rows
                .chunks_exact(3 * d)
                .map(|r| dot(Scalar, q, &r[d..2 * d]) / scale)
                .collect();
            softmax(&mut weights);
            let out = &mut v_tar[s * d..(s + 1) * d];
            out.copy_from_slice(q);
            for (w, r) in weights.iter().zip(rows.chunks_exact(3 * d)) {
                out.iter_mut()
                    .zip(&r[2 * d..])
                    .for_each(|(o, v)| *o += w * v);
            }
            start += size;
        }
        Arch::new().dispatch(NormJob {
            norm: &self.social_norm,
            x: &mut v_tar,
        });
        v_tar
    }

    /// The LSTM unrolled T steps from `h = c = v_tar`, then the MLP: `[B, T, 2]`.
    fn decoder(&self, v_tar: &[f32], b: usize) -> Vec<f32> {
        let t = self.t;
        let states = Arch::new().dispatch(LstmJob {
            plan: self,
            v_tar,
            b,
        }); // [B, T, D]
        let rows = b * t;
        let mut x1 = vec![0.0; rows * self.dec_l1.outputs];
        self.dec_l1.apply(&states, rows, &mut x1);
        x1.iter_mut().for_each(|v| *v = leaky(*v));
        let mut x2 = vec![0.0; rows * self.dec_l2.outputs];
        self.dec_l2.apply(&x1, rows, &mut x2);
        x2.iter_mut().for_each(|v| *v = leaky(*v));
        let mut out = vec![0.0; rows * 2];
        self.dec_l3.apply(&x2, rows, &mut out);
        out
    }

    /// The LSTM's hidden states `[B, T, D]`. At a few scenes the gate products are
    /// written as SIMD row updates (gemm's kernels want more rows), and the gates'
    /// sigmoid and tanh use [`exp`] so that they vectorise too.
    #[inline(always)]
    fn lstm_states<S: Simd>(&self, simd: S, v_tar: &[f32], b: usize) -> Vec<f32> {
        let (d, t) = (self.d, self.t);
        let (mut h, mut c) = (v_tar.to_vec(), v_tar.to_vec());
        let mut gates = vec![0.0; b * 4 * d];
        let mut states = vec![0.0; b * t * d];
        for step in 0..t {
            if b <= FEW_SCENES {
                fill_rows(&mut gates, &self.lstm.bias, b);
                for (g, h) in gates.chunks_exact_mut(4 * d).zip(h.chunks_exact(d)) {
                    for (&x, w) in h.iter().zip(self.lstm.w_t.chunks_exact(4 * d)) {
                        axpy(simd, x, w, g);
                    }
                }
            } else {
                self.lstm.apply(&h, b, &mut gates);
            }
            for (r, g) in gates.chunks_exact(4 * d).enumerate() {
                let (h, c) = (&mut h[r * d..(r + 1) * d], &mut c[r * d..(r + 1) * d]);
                let (i, rest) = g.split_at(d);
                let (f, rest) = rest.split_at(d);
                let (cand, o) = rest.split_at(d);
                for j in 0..d {
                    c[j] = sigmoid(f[j]) * c[j] + sigmoid(i[j]) * tanh(cand[j]);
                    h[j] = sigmoid(o[j]) * tanh(c[j]);
                }
                states[(r * t + step) * d..][..d].copy_from_slice(h);
            }
        }
        states
    }
}

/// Up to this many scenes the decoder's gate products are SIMD row updates, not gemm.
const FEW_SCENES: usize = 4;

/// The loops that are not matrix products run compiled for the best SIMD extension this
/// CPU has (AVX-512, AVX2 or none), picked at run time by pulp: one binary suits all.
struct PassJob<'a> {
    plan: &'a Plan,
    first_step: usize,
    qkv: &'a [f32],
    blocked: &'a [u8],
    y: &'a mut [f32],
    hidden: &'a mut [f32],
    next_qkv: Option<&'a mut [f32]>,
}

impl WithSimd for PassJob<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let PassJob {
            plan,
            first_step,
            qkv,
            blocked,
            y,
            hidden,
            next_qkv,
        } = self;
        plan.pass(simd, first_step, qkv, blocked, y, hidden, next_qkv);
    }
}

struct LstmJob<'a> {
    plan: &'a Plan,
    v_tar: &'a [f32],
    b: usize,
}

impl WithSimd for LstmJob<'_> {
    type Output = Vec<f32>;
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Vec<f32> {
        self.plan.lstm_states(simd, self.v_tar, self.b)
    }
}

struct NormJob<'a> {
    norm: &'a Norm,
    x: &'a mut [f32],
}

impl WithSimd for NormJob<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        self.norm.apply(simd, self.x);
    }
}

/// A stored tensor as f32 values, row-major.
fn values<S: Into<candle_core::Shape>>(
    vb: &VarBuilder,
    shape: S,
    name: &str,
) -> candle_core::Result<Vec<f32>> {
    with_values(vb, shape, name, <[f32]>::to_vec)
}

/// `f` of a checkpoint tensor's values, read in place where the tensor is already f32 on
/// the CPU (the big ones are tens of MB; a transient copy adds to the peak memory).
fn with_values<S: Into<candle_core::Shape>, R>(
    vb: &VarBuilder,
    shape: S,
    name: &str,
    f: impl FnOnce(&[f32]) -> R,
) -> candle_core::Result<R> {
    let tensor = vb.get(shape, name)?.to_dtype(DType::F32)?.contiguous()?;
    {
        let (storage, layout) = tensor.storage_and_layout();
        if let (Storage::Cpu(cpu), Some((start, end))) = (&*storage, layout.contiguous_offsets()) {
            return Ok(f(&cpu.as_slice::<f32>()?[start..end]));
        }
    } // (the storage's lock is released before the copy below takes it again)
    Ok(f(&tensor.flatten_all()?.to_vec1::<f32>()?))
}

/// `[rows, cols]` -> `[cols, rows]`.
fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; w.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
    t
}

/// Every row of `y [rows, bias.len()]` set to `bias`.
#[inline(always)]
fn fill_rows(y: &mut [f32], bias: &[f32], rows: usize) {
    for row in y[..rows * bias.len()].chunks_exact_mut(bias.len()) {
        row.copy_from_slice(bias);
    }
}

/// Softmax over a row whose blocked keys hold -inf: they get weight 0, and a row with
/// every key blocked is uniform (the released -1e9 fill gives exactly this).
#[inline(always)]
fn masked_softmax(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if max == f32::NEG_INFINITY {
        row.fill(1.0 / row.len() as f32);
        return;
    }
    let mut sum = 0.0;
    for v in row.iter_mut() {
        // exp(-inf) is 0: skip the call for blocked keys, most of them at coarse scales.
        *v = if *v == f32::NEG_INFINITY {
            0.0
        } else {
            (*v - max).exp()
        };
        sum += *v;
    }
    row.iter_mut().for_each(|v| *v /= sum);
}

#[inline(always)]
fn softmax(x: &mut [f32]) {
    let max = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0;
    for v in x.iter_mut() {
        *v = (*v - max).exp();
        sum += *v;
    }
    x.iter_mut().for_each(|v| *v /= sum);
}

/// `sum x_i`, in the CPU's SIMD width.
#[inline(always)]
fn sum<S: Simd>(simd: S, x: &[f32]) -> f32 {
    let (head, tail) = S::as_simd_f32s(x);
    let acc = head
        .iter()
        .fold(simd.splat_f32s(0.0), |acc, &v| simd.add_f32s(acc, v));
    simd.reduce_sum_f32s(acc) + tail.iter().sum::<f32>()
}

/// `sum (x_i - mean)^2`.
#[inline(always)]
fn squared_deviation<S: Simd>(simd: S, x: &[f32], mean: f32) -> f32 {
    let (head, tail) = S::as_simd_f32s(x);
    let m = simd.splat_f32s(mean);
    let acc = head.iter().fold(simd.splat_f32s(0.0), |acc, &v| {
        let dev = simd.sub_f32s(v, m);
        simd.mul_add_e_f32s(dev, dev, acc)
    });
    simd.reduce_sum_f32s(acc) + tail.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>()
}

/// A dot product, in the CPU's SIMD width.
#[inline(always)]
fn dot<S: Simd>(simd: S, a: &[f32], b: &[f32]) -> f32 {
    let (ha, ta) = S::as_simd_f32s(a);
    let (hb, tb) = S::as_simd_f32s(b);
    let acc = ha
        .iter()
        .zip(hb)
        .fold(simd.splat_f32s(0.0), |acc, (&x, &y)| {
            simd.mul_add_e_f32s(x, y, acc)
        });
    simd.reduce_sum_f32s(acc) + ta.iter().zip(tb).map(|(x, y)| x * y).sum::<f32>()
}

/// `y += w x`.
#[inline(always)]
fn axpy<S: Simd>(simd: S, w: f32, x: &[f32], y: &mut [f32]) {
    let (hx, tx) = S::as_simd_f32s(x);
    let (hy, ty) = S::as_mut_simd_f32s(y);
    let w_s = simd.splat_f32s(w);
    for (y, &x) in hy.iter_mut().zip(hx) {
        *y = simd.mul_add_e_f32s(w_s, x, *y);
    }
    for (y, x) in ty.iter_mut().zip(tx) {
        *y += w * x;
    }
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// `e^x` in plain f32 operations (Cephes' expf: x = k ln 2 + r, a degree-5 polynomial
/// for e^r, 2^k from the exponent bits), so loops over it vectorise; within 2 ulp of the
/// exact value, and saturating to 0 or f32::MAX outside (-87, 88).
#[inline(always)]
fn exp(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    // Round x / ln 2 to the nearest integer with the 1.5 * 2^23 trick (no libm call).
    const ROUND: f32 = 12_582_912.0;
    let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - k * 0.693_359_4 - k * -2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let e_r = 1.0 + r + r * r * p;
    e_r * f32::from_bits(((k as i32 + 127) << 23) as u32)
}

fn leaky(x: f32) -> f32 {
    if x >= 0.0 {
        x
    } else {
        0.1 * x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn masked_softmax_ignores_blocked_keys_and_a_fully_blocked_row_is_uniform() {
        let inf = f32::NEG_INFINITY;
        let mut row = [1.0, inf, 3.0, inf];
        masked_softmax(&mut row);
        let e = 1.0f32 / (1.0 + 2f32.exp());
        assert!((row[0] - e).abs() < 1e-6 && row[1] == 0.0 && row[3] == 0.0);
        assert!((row[2] - (1.0 - e)).abs() < 1e-6);
        let mut row = [inf, inf];
        masked_softmax(&mut row);
        assert_eq!(row, [0.5, 0.5]);
    }

    #[test]
    fn exp_sigmoid_and_tanh_match_the_standard_library() {
        for i in -2000..=2000 {
            let x = i as f32 * 0.045; // -90 .. 90
            let want = (x as f64).exp();
            if (-87.0..=88.0).contains(&x) {
                let rel = ((exp(x) as f64 - want) / want).abs();
                assert!(rel < 3e-7, "exp({x}) = {} vs {want}", exp(x));
            }
            assert!((sigmoid(x) as f64 - 1.0 / (1.0 + (-x as f64).exp())).abs() < 2e-7);
            assert!(
                (tanh(x) as f64 - (x as f64).tanh()).abs() < 2e-7,
                "tanh({x})"
            );
        }
        assert_eq!(exp(-1000.0), exp(-87.0));
        assert!(exp(1000.0).is_finite());
    }

    #[test]
    fn dot_and_transpose_by_hand() {
        let a: Vec<f32> = (0..19).map(|v| v as f32).collect();
        let want: f32 = a.iter().map(|v| v * v).sum();
        assert_eq!(dot(Scalar, &a, &a), want);
        assert_eq!(
            transpose(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 2, 3),
            [1.0, 4.0, 2.0, 5.0, 3.0, 6.0]
        );
    }
}
