//! Training's temporal encoder on plain f32 buffers: everything from the history to
//! `e_temp` (embedding, the four `TempEL` passes, CRMF or the ablations' merge,
//! `enc_l3`/`enc_l4`), forward keeping what the backward pass needs, and a hand-written
//! backward pass giving every encoder weight's gradient from the gradient of `e_temp`.
//!
//! The encoder is per vehicle and holds nearly all of a training step's arithmetic; as a
//! candle graph its hundreds of nodes cost more in bookkeeping than in products. Here the
//! vehicles are split into one chunk per thread, each chunk runs its products through gemm
//! on its own thread, and the chunks' gradients are summed in chunk order, so a step is the
//! same bit for bit on the same thread count. The candle graph ([`crate::model`]) stays
//! the reference; the trainer (f32) computes every step's `e_temp` on this path, and the
//! gradient tests check both against PyTorch autograd.

pub mod attention;
pub mod encoder;
pub mod layers;

use std::collections::HashMap;

use rayon::prelude::*;

use crate::config::Config;
use layers::{Dense, DenseGrad, NormGrad};

/// The encoder's weights, borrowed from tensors by checkpoint name.
#[derive(Clone, Copy, Debug)]
pub struct Weights<'a> {
    pub enc_l1: Dense<'a>,
    pub w_q: Dense<'a>,
    pub w_k: Dense<'a>,
    pub w_v: Dense<'a>,
    /// `TempEL.enc_self_attn.layer_norm`: gamma, beta.
    pub attn_norm: (&'a [f32], &'a [f32]),
    pub ffn1: Dense<'a>,
    pub ffn2: Dense<'a>,
    pub ffn_norm: (&'a [f32], &'a [f32]),
    pub enc_l2: Dense<'a>,
    /// `MultiScaleFus.W_Q`, `W_K`, `W_V` (variant `mtft` only).
    pub fusion: Option<[Dense<'a>; 3]>,
    pub enc_l3: Dense<'a>,
    pub enc_l4: Dense<'a>,
}

/// The dense layers of [`Weights`] by checkpoint prefix, in [`Weights::names`] order.
const DENSE: [&str; 7] = [
    "enc_l1",
    "TempEL.enc_self_attn.W_Q",
    "TempEL.enc_self_attn.W_K",
    "TempEL.enc_self_attn.W_V",
    "TempEL.ffn.Linear1",
    "TempEL.ffn.Linear2",
    "enc_l2",
];
const NORMS: [&str; 2] = ["TempEL.enc_self_attn.layer_norm", "TempEL.ffn.layer_norm"];
const FUSION: [&str; 3] = [
    "MultiScaleFus.W_Q",
    "MultiScaleFus.W_K",
    "MultiScaleFus.W_V",
];
const HEAD: [&str; 2] = ["enc_l3", "enc_l4"];

impl<'a> Weights<'a> {
    /// Every tensor name the encoder uses, `.weight` then `.bias` of each layer.
    pub fn names(config: &Config) -> Vec<String> {
        let fusion: &[&str] = if config.variant.has_crmf() {
            &FUSION
        } else {
            &[]
        };
        DENSE
            .iter()
            .chain(&NORMS)
            .chain(fusion)
            .chain(&HEAD)
            .flat_map(|p| [format!("{p}.weight"), format!("{p}.bias")])
            .collect()
    }

    /// The layers of [`DENSE`], in its order.
    fn dense(&self) -> [Dense<'a>; 7] {
        [
            self.enc_l1,
            self.w_q,
            self.w_k,
            self.w_v,
            self.ffn1,
            self.ffn2,
            self.enc_l2,
        ]
    }

    /// The weights from `get(name)`, which gives each of [`Weights::names`].
    pub fn new(config: &Config, get: impl Fn(&str) -> &'a [f32]) -> Self {
        let dense = |p: &str| Dense {
            weight: get(&format!("{p}.weight")),
            bias: get(&format!("{p}.bias")),
        };
        let norm = |p: &str| (get(&format!("{p}.weight")), get(&format!("{p}.bias")));
        Weights {
            enc_l1: dense(DENSE[0]),
            w_q: dense(DENSE[1]),
            w_k: dense(DENSE[2]),
            w_v: dense(DENSE[3]),
            ffn1: dense(DENSE[4]),
            ffn2: dense(DENSE[5]),
            enc_l2: dense(DENSE[6]),
            attn_norm: norm(NORMS[0]),
            ffn_norm: norm(NORMS[1]),
            fusion: config.variant.has_crmf().then(|| FUSION.map(&dense)),
            enc_l3: dense(HEAD[0]),
            enc_l4: dense(HEAD[1]),
        }
    }
}

/// Gradients of [`Weights`], same layout.
#[derive(Clone, Debug)]
pub struct Grads {
    pub dense: Vec<DenseGrad>,
    pub norms: Vec<NormGrad>,
    pub fusion: Vec<DenseGrad>,
    pub head: Vec<DenseGrad>,
}

impl Grads {
    pub(crate) fn zeros(w: &Weights) -> Self {
        let z = |d: &Dense| DenseGrad::zeros(d.inputs(), d.outputs());
        Grads {
            dense: w.dense().iter().map(z).collect(),
            norms: vec![NormGrad::zeros(w.attn_norm.0.len()); 2],
            fusion: w.fusion.iter().flatten().map(z).collect(),
            head: [w.enc_l3, w.enc_l4].iter().map(z).collect(),
        }
    }

    fn clear(&mut self) {
        let dense = self
            .dense
            .iter_mut()
            .chain(&mut self.fusion)
            .chain(&mut self.head);
        dense.for_each(DenseGrad::clear);
        self.norms.iter_mut().for_each(NormGrad::clear);
    }

    fn add(&mut self, other: &Grads) {
        for (a, b) in self.dense.iter_mut().zip(&other.dense) {
            a.add(b);
        }
        for (a, b) in self.norms.iter_mut().zip(&other.norms) {
            a.add(b);
        }
        for (a, b) in self
            .fusion
            .iter_mut()
            .chain(&mut self.head)
            .zip(other.fusion.iter().chain(&other.head))
        {
            a.add(b);
        }
    }

    /// [`Grads::named`]'s tensors taken out of `named` (None if one is missing).
    fn take_named(named: &mut HashMap<String, Vec<f32>>) -> Option<Grads> {
        let has_fusion = named.contains_key("MultiScaleFus.W_Q.weight");
        let mut take = |p: &str| -> Option<(Vec<f32>, Vec<f32>)> {
            Some((
                named.remove(&format!("{p}.weight"))?,
                named.remove(&format!("{p}.bias"))?,
            ))
        };
        let mut dense = |names: &[&str]| -> Option<Vec<DenseGrad>> {
            names
                .iter()
                .map(|p| take(p).map(|(weight, bias)| DenseGrad { weight, bias }))
                .collect()
        };
        let fusion = match has_fusion {
            true => dense(&FUSION)?,
            false => Vec::new(),
        };
        let grads = Grads {
            dense: dense(&DENSE)?,
            fusion,
            head: dense(&HEAD)?,
            norms: Vec::new(),
        };
        let norms = NORMS
            .iter()
            .map(|p| {
                let gamma = named.remove(&format!("{p}.weight"))?;
                let beta = named.remove(&format!("{p}.bias"))?;
                Some(NormGrad { gamma, beta })
            })
            .collect::<Option<Vec<_>>>()?;
        Some(Grads { norms, ..grads })
    }

    /// Whether these buffers have the sizes of `w`'s gradients (compared, not allocated:
    /// they are 26 MB at full size).
    fn fits(&self, w: &Weights) -> bool {
        let fits = |g: &[DenseGrad], layers: &[Dense]| {
            g.len() == layers.len()
                && g.iter().zip(layers).all(|(g, l)| {
                    g.weight.len() == l.inputs() * l.outputs() && g.bias.len() == l.outputs()
                })
        };
        let fusion: Vec<Dense> = w.fusion.iter().flatten().copied().collect();
        fits(&self.dense, &w.dense())
            && fits(&self.fusion, &fusion)
            && fits(&self.head, &[w.enc_l3, w.enc_l4])
            && self.norms.len() == 2
            && self.norms.iter().all(|n| {
                n.gamma.len() == w.attn_norm.0.len() && n.beta.len() == w.attn_norm.1.len()
            })
    }

    /// By checkpoint name.
    pub fn named(self) -> Vec<(String, Vec<f32>)> {
        let fusion: &[&str] = if self.fusion.is_empty() { &[] } else { &FUSION };
        let dense = DENSE
            .iter()
            .zip(self.dense)
            .chain(fusion.iter().zip(self.fusion))
            .chain(HEAD.iter().zip(self.head))
            .flat_map(|(p, g)| {
                [
                    (format!("{p}.weight"), g.weight),
                    (format!("{p}.bias"), g.bias),
                ]
            });
        let norms = NORMS.iter().zip(self.norms).flat_map(|(p, g)| {
            [
                (format!("{p}.weight"), g.gamma),
                (format!("{p}.bias"), g.beta),
            ]
        });
        dense.chain(norms).collect()
    }
}

/// A batch's vehicles as the encoder sees them, row-major: the zero-filled history
/// `[N, L, 2]`, the observed flags `[N, L]` and CRMF's continuity weights `[N, H, L]`.
#[derive(Clone, Copy, Debug)]
pub struct Vehicles<'a> {
    pub history: &'a [f32],
    pub observed: &'a [u8],
    pub continuity: &'a [f32],
}

/// What [`backward`] needs of a [`forward`]: one tape per chunk of vehicles. A trainer
/// keeps one from step to step, so that its buffers are allocated once.
#[derive(Debug, Default)]
pub struct Tape {
    chunks: Vec<(usize, encoder::ChunkTape)>,
    /// Gradient buffers handed back after the optimiser step ([`Tape::recycle`]).
    spare: Option<Grads>,
}

impl Tape {
    /// Takes the encoder's gradients back out of `grads` once the optimiser has used them,
    /// so that the next [`backward`] writes into these buffers: fresh ones of this size
    /// (26 MB at full size) cost a page fault and a zeroing per page on every step.
    pub fn recycle(&mut self, grads: &mut HashMap<String, Vec<f32>>) {
        self.spare = Grads::take_named(grads);
    }
}

/// `e_temp [N, D]` of every vehicle; what [`backward`] needs goes to `tape`. The vehicles
/// are split into `chunks` contiguous chunks (one per thread of the current rayon pool,
/// say), which run in parallel.
pub fn forward(
    config: &Config,
    w: &Weights,
    scale_mask: &[u8],
    vehicles: Vehicles,
    chunks: usize,
    tape: &mut Tape,
) -> Vec<f32> {
    let (l, h, d) = (config.history_len, config.heads, config.hidden);
    let n = vehicles.observed.len() / l;
    if n == 0 {
        tape.chunks.clear();
        return Vec::new();
    }
    let bounds = split(n, chunks);
    let pe = crate::model::positional_encoding(l, d);
    let dims = encoder::Dims::new(config);
    tape.chunks.resize_with(bounds.len(), Default::default);
    let done: Vec<Vec<f32>> = tape
        .chunks
        .par_iter_mut()
        .zip(&bounds)
        .map(|((count, chunk), &(start, len))| {
            *count = len;
            let part = Vehicles {
                history: &vehicles.history[start * l * 2..(start + len) * l * 2],
                observed: &vehicles.observed[start * l..(start + len) * l],
                continuity: &vehicles.continuity[start * h * l..(start + len) * h * l],
            };
            encoder::forward(dims, w, scale_mask, &pe, part, chunk)
        })
        .collect();
    done.concat()
}

/// Every encoder weight's gradient, by checkpoint name, from `d_e_temp [N, D]`, the loss's
/// gradient with respect to [`forward`]'s output.
pub fn backward(
    config: &Config,
    w: &Weights,
    scale_mask: &[u8],
    tape: &mut Tape,
    d_e_temp: &[f32],
) -> Vec<(String, Vec<f32>)> {
    let d = config.hidden;
    let dims = encoder::Dims::new(config);
    let mut starts = Vec::with_capacity(tape.chunks.len());
    let mut at = 0;
    for (len, _) in &tape.chunks {
        starts.push(at);
        at += len;
    }
    if let (Some(spare), Some((_, first))) = (tape.spare.take(), tape.chunks.first_mut()) {
        if first.grads.is_none() && spare.fits(w) {
            first.grads = Some(spare);
        }
    }
    tape.chunks
        .par_iter_mut()
        .zip(&starts)
        .for_each(|((len, chunk), &start)| {
            let d_e = &d_e_temp[start * d..(start + *len) * d];
            encoder::backward(dims, w, scale_mask, chunk, d_e);
        });
    // Summed in chunk order; the first chunk's gradients are taken (its next backward
    // allocates afresh), the others' buffers stay for the next step.
    let mut chunks = tape.chunks.iter_mut().map(|(_, c)| &mut c.grads);
    let mut total = match chunks.next().and_then(Option::take) {
        Some(g) => g,
        None => Grads::zeros(w),
    };
    for g in chunks.flatten() {
        total.add(g);
    }
    total.named()
}

/// `n` items in `chunks` contiguous (start, len) pieces, none empty.
fn split(n: usize, chunks: usize) -> Vec<(usize, usize)> {
    let chunks = chunks.clamp(1, n.max(1));
    let mut out = Vec::with_capacity(chunks);
    let mut start = 0;
    for c in 0..chunks {
        let len = (n - start) / (chunks - c);
        out.push((start, len));
        start += len;
    }
    out
}
