//! The inference path: the forward pass (`docs/model.md`) on plain f32 buffers, with the
//! weights rearranged once at load. [`crate::Mtft::predict`] uses it; training, and the
//! f64 gradient checks, use the candle graph in [`crate::model`]. Both compute the same
//! function, and both are checked against the NumPy reference (tests/parity.rs).
//!
//! [`Plan`] (here) holds the rearranged weights and runs the stages; the attention
//! kernels are in `attention`, the dense layer and layer norm in `layers`, the SIMD
//! element-wise kernels in `simd`, and `enc_l3`'s streamed product in [`panels`].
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

mod attention;
mod layers;
pub mod panels;
pub(crate) mod simd;

use std::sync::Mutex;

use candle_nn::VarBuilder;
use pulp::{Arch, Scalar, Simd, WithSimd};
use rayon::prelude::*;

use crate::config::Config;
use crate::matmul::{matmul, Mat, MatMut};
use crate::model::encoder::PASSES;
use crate::model::masks::{observation_mask, scale_mask};
use crate::model::positional_encoding;
use layers::{fill_rows, transpose, values, with_values, Dense, Norm};
use panels::Panels;
use simd::{axpy, dot, leaky, sigmoid, softmax, tanh};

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
    /// The history skip (`Config::history_skip`), its standardisation folded into the
    /// weights: `W_s ((x - mu) / sigma) + b_s = (W_s / sigma) x + (b_s - W_s mu / sigma)`.
    skip: Option<Dense>,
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
            skip: match config.history_skip {
                true => Some(skip_layer(vb, config.skip_inputs(), d)?),
                false => None,
            },
            scratch: Scratch::default(),
        })
    }

    /// One batch: zero-filled `history [N, L, 2]`, `observed [N, L]` (0/1), and the scene
    /// sizes (already checked by the caller). Uses the current rayon pool's threads.
    /// `skip`: the history skip's inputs `[B, F]` ([`crate::model::skip::features`]), for a
    /// model with the skip (and only then).
    ///
    /// # Panics
    /// If `skip` is given for a model without the skip, or missing for one with it.
    pub fn forward(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
        skip: Option<&[f32]>,
    ) -> Output {
        assert_eq!(
            self.skip.is_some(),
            skip.is_some(),
            "the history skip's inputs go with a model that has the skip"
        );
        // On a pool thread, so the parallel parts below fork from a worker (cheap), not
        // from the caller's thread (a wake-up and a sleep each).
        rayon::scope(|_| self.forward_on_pool(history, observed, scene_sizes, skip))
    }

    fn forward_on_pool(
        &self,
        history: &[f32],
        observed: &[u8],
        scene_sizes: &[usize],
        skip: Option<&[f32]>,
    ) -> Output {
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
        let mut v_tar = self.interaction(&e_temp, scene_sizes);
        if let (Some(layer), Some(x)) = (&self.skip, skip) {
            for row in v_tar.chunks_exact_mut(self.d) {
                row.iter_mut().zip(&layer.bias).for_each(|(v, b)| *v += b);
            }
            layer.accumulate(x, scene_sizes.len(), &mut v_tar);
        }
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
                Some(fusion) => Arch::new().dispatch(CrmfJob {
                    plan: self,
                    fusion,
                    y: r_m,
                    blocked,
                    out,
                }),
                None => self.enc_l2.apply(r_m, r_m.len() / (h * d), out),
            });

        let e_temp = self.temporal_head(&flat, n, threads);
        self.scratch.give_back([qkv, next_qkv, y, hidden, flat]);
        e_temp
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

struct CrmfJob<'a> {
    plan: &'a Plan,
    fusion: &'a Fusion,
    y: &'a [f32],
    blocked: &'a [u8],
    out: &'a mut [f32],
}

impl WithSimd for CrmfJob<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) {
        let CrmfJob {
            plan,
            fusion,
            y,
            blocked,
            out,
        } = self;
        plan.crmf(simd, fusion, y, blocked, out);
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

/// `dec_skip` with its fixed standardisation folded in ([`Plan`]'s `skip`).
fn skip_layer(vb: &VarBuilder, inputs: usize, d: usize) -> candle_core::Result<Dense> {
    let mut layer = Dense::load(vb, "dec_skip", inputs, d)?;
    let mean = values(vb, inputs, "dec_skip.input_mean")?;
    let std = values(vb, inputs, "dec_skip.input_std")?;
    for (j, row) in layer.w_t.chunks_exact_mut(d).enumerate() {
        for (k, w) in row.iter_mut().enumerate() {
            *w /= std[j];
            layer.bias[k] -= *w * mean[j];
        }
    }
    Ok(layer)
}
