//! Layer norm and masked softmax as single candle ops with hand-written backward passes.
//!
//! Composed from candle's elementary ops, a layer norm is about ten graph nodes over the
//! encoder's largest tensors and a masked softmax six (the fill, max, subtraction, exp,
//! sum, division); backpropagation then allocates, zeroes and accumulates a gradient for
//! every node. Training time went mostly to that bookkeeping, not to arithmetic. As one
//! op each, a pass over the data computes the output and one more its gradient. Both
//! work in f32 and f64 (the gradient checks), in training and evaluation alike, and
//! compute the same functions as before: torch.nn.LayerNorm (biased variance, eps 1e-5)
//! and the released model's `masked_fill(-1e9)` followed by a softmax.

use candle_core::{
    bail, CpuStorage, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor, WithDType,
};

use rayon::prelude::*;

use crate::matmul::{matmul_on, Mat, MatMut};

/// `LN(x) * weight + bias` over the last axis of `x`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
}

/// Multi-scale attention's core for `q`, `k`, `v` `[N, S, H*D]` as the projections give
/// them (head h in features h*D .. h*D+D-1) and `blocked` u8 `[N, H, S, S]`:
/// `softmax(masked(q k^T / sqrt(D))) v + q` per head, `[N, H, S, D]`. One op instead of
/// the head split's copies, the two batched products of S x S blocks, the softmax and the
/// residual; the vehicles are shared between the threads.
pub fn attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    blocked: &Tensor,
    heads: usize,
) -> Result<Tensor> {
    let (n, s, width) = q.dims3()?;
    if blocked.dims() != [n, heads, s, s] || blocked.dtype() != DType::U8 || width % heads != 0 {
        bail!(
            "attention: mask {:?} {:?} for queries {:?} and {heads} heads",
            blocked.dtype(),
            blocked.dims(),
            q.dims()
        );
    }
    let op = Attention {
        blocked: values::<u8>(blocked)?,
        heads,
        steps: s,
        hidden: width / heads,
    };
    q.contiguous()?
        .apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}

/// `x W^T + b` over the last axis of `x` (any rank), `W [out, in]` as stored: one op
/// instead of a reshape, a product, a broadcast, an addition and a reshape.
pub fn linear(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    x.contiguous()?
        .apply_op3(&weight.contiguous()?, &bias.contiguous()?, LinearOp)
}

/// `softmax(masked(scores * scale))` over the last axis, where `masked` replaces the
/// scores at blocked places (`blocked != 0`, u8 of the same shape) by -1e9: blocked keys
/// get weight 0, and a row with every key blocked is uniform (its scores' gradient is 0).
pub fn masked_softmax(scores: &Tensor, blocked: &Tensor, scale: f64) -> Result<Tensor> {
    if blocked.dims() != scores.dims() || blocked.dtype() != DType::U8 {
        bail!(
            "masked_softmax: mask {:?} {:?} for scores {:?}",
            blocked.dtype(),
            blocked.dims(),
            scores.dims()
        );
    }
    scores
        .contiguous()?
        .apply_op2(&blocked.contiguous()?, MaskedSoftmax { scale })
}

/// The values of a contiguous tensor's storage.
fn slice<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&s.as_slice::<T>()?[start..end]),
        None => bail!("fused op: input not contiguous"),
    }
}

/// A tensor's values as a contiguous vector (gradients arrive in any layout).
fn values<T: WithDType>(t: &Tensor) -> Result<Vec<T>> {
    t.flatten_all()?.to_vec1::<T>()
}

struct LayerNormOp {
    eps: f64,
}

impl LayerNormOp {
    /// Mean and 1 / standard deviation of a row.
    fn moments<T: WithDType>(&self, row: &[T]) -> (T, T) {
        let d = T::from_f64(row.len() as f64);
        let mean = row.iter().fold(T::zero(), |a, &v| a + v) / d;
        let var = row
            .iter()
            .fold(T::zero(), |a, &v| a + (v - mean) * (v - mean))
            / d;
        (mean, T::from_f64(1.0 / (var.to_f64() + self.eps).sqrt()))
    }

    fn forward<T: WithDType>(&self, x: &[T], w: &[T], b: &[T]) -> Vec<T> {
        let mut y = Vec::with_capacity(x.len());
        for row in x.chunks_exact(w.len()) {
            let (mean, inv) = self.moments(row);
            y.extend(
                row.iter()
                    .zip(w)
                    .zip(b)
                    .map(|((&v, &w), &b)| (v - mean) * inv * w + b),
            );
        }
        y
    }

    /// `(dx, dw, db)` from `x`, `w` and the output's gradient `dy`.
    fn backward<T: WithDType>(&self, x: &[T], w: &[T], dy: &[T]) -> [Vec<T>; 3] {
        let d = w.len();
        let (mut dx, mut dw, mut db) = (
            vec![T::zero(); x.len()],
            vec![T::zero(); d],
            vec![T::zero(); d],
        );
        let mut g = vec![T::zero(); d];
        let mut xhat = vec![T::zero(); d];
        let n = T::from_f64(d as f64);
        for ((row, dy), dx) in x
            .chunks_exact(d)
            .zip(dy.chunks_exact(d))
            .zip(dx.chunks_exact_mut(d))
        {
            let (mean, inv) = self.moments(row);
            let (mut g_mean, mut gx_mean) = (T::zero(), T::zero());
            for j in 0..d {
                xhat[j] = (row[j] - mean) * inv;
                g[j] = dy[j] * w[j];
                dw[j] += dy[j] * xhat[j];
                db[j] += dy[j];
                g_mean += g[j];
                gx_mean += g[j] * xhat[j];
            }
            g_mean = g_mean / n;
            gx_mean = gx_mean / n;
            for j in 0..d {
                dx[j] = inv * (g[j] - g_mean - xhat[j] * gx_mean);
            }
        }
        [dx, dw, db]
    }
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "mtft-layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let y = match s1 {
            CpuStorage::F32(_) => {
                CpuStorage::F32(self.forward::<f32>(slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(self.forward::<f64>(slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?))
            }
            _ => bail!("layer norm: f32 or f64 only"),
        };
        Ok((y, l1.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Grads3> {
        match x.dtype() {
            DType::F32 => grad_tensors(
                self.backward::<f32>(&values(x)?, &values(w)?, &values(dy)?),
                x,
            ),
            DType::F64 => grad_tensors(
                self.backward::<f64>(&values(x)?, &values(w)?, &values(dy)?),
                x,
            ),
            _ => bail!("layer norm: f32 or f64 only"),
        }
    }
}

type Grads3 = (Option<Tensor>, Option<Tensor>, Option<Tensor>);

/// Layer norm's `[dx, dw, db]` as tensors shaped as `x`, `[D]`, `[D]`.
fn grad_tensors<T: WithDType>([dx, dw, db]: [Vec<T>; 3], x: &Tensor) -> Result<Grads3> {
    let d = dw.len();
    Ok((
        Some(Tensor::from_vec(dx, x.shape(), x.device())?),
        Some(Tensor::from_vec(dw, d, x.device())?),
        Some(Tensor::from_vec(db, d, x.device())?),
    ))
}

struct Attention {
    /// `[N, H, S, S]`, 1 = blocked.
    blocked: Vec<u8>,
    heads: usize,
    steps: usize,
    hidden: usize,
}

impl Attention {
    /// The attention weights of query step `a` at head `h` of one vehicle (`q`, `k` its
    /// `[S, H*D]` rows), into `p`.
    fn weights<T: WithDType>(
        &self,
        q: &[T],
        k: &[T],
        keys: &[u8],
        a: usize,
        h: usize,
        p: &mut [T],
    ) {
        let (d, width) = (self.hidden, self.heads * self.hidden);
        let scale = 1.0 / (d as f64).sqrt();
        let qa = &q[a * width + h * d..][..d];
        let mut max = f64::NEG_INFINITY;
        for (b, (p, &key)) in p.iter_mut().zip(keys).enumerate() {
            if key == 0 {
                let kb = &k[b * width + h * d..][..d];
                let score = qa
                    .iter()
                    .zip(kb)
                    .fold(T::zero(), |acc, (&x, &y)| acc + x * y)
                    .to_f64()
                    * scale;
                max = max.max(score);
                *p = T::from_f64(score);
            }
        }
        if max == f64::NEG_INFINITY {
            p.fill(T::from_f64(1.0 / p.len() as f64));
            return;
        }
        let mut sum = 0.0;
        for (p, &key) in p.iter_mut().zip(keys) {
            let e = if key == 0 {
                (p.to_f64() - max).exp()
            } else {
                0.0
            };
            sum += e;
            *p = T::from_f64(e);
        }
        p.iter_mut()
            .for_each(|p| *p = T::from_f64(p.to_f64() / sum));
    }

    /// One vehicle's output `[H, S, D]` from its `q`, `k`, `v` `[S, H*D]`.
    fn forward_one<T: WithDType>(&self, q: &[T], k: &[T], v: &[T], blocked: &[u8], out: &mut [T]) {
        let (s, d, width) = (self.steps, self.hidden, self.heads * self.hidden);
        let mut p = vec![T::zero(); s];
        for h in 0..self.heads {
            for a in 0..s {
                self.weights(q, k, &blocked[(h * s + a) * s..][..s], a, h, &mut p);
                let o = &mut out[(h * s + a) * d..][..d];
                o.copy_from_slice(&q[a * width + h * d..][..d]);
                for (b, &w) in p.iter().enumerate() {
                    if w != T::zero() {
                        let vb = &v[b * width + h * d..][..d];
                        o.iter_mut().zip(vb).for_each(|(o, &x)| *o += w * x);
                    }
                }
            }
        }
    }

    /// One vehicle's `dq`, `dk`, `dv` `[S, H*D]` from its inputs and the output's gradient
    /// `dout [H, S, D]`.
    #[allow(clippy::too_many_arguments)]
    fn backward_one<T: WithDType>(
        &self,
        (q, k, v): (&[T], &[T], &[T]),
        blocked: &[u8],
        dout: &[T],
        dq: &mut [T],
        dk: &mut [T],
        dv: &mut [T],
    ) {
        let (s, d, width) = (self.steps, self.hidden, self.heads * self.hidden);
        let scale = T::from_f64(1.0 / (d as f64).sqrt());
        let (mut p, mut dp) = (vec![T::zero(); s], vec![T::zero(); s]);
        for h in 0..self.heads {
            for a in 0..s {
                let keys = &blocked[(h * s + a) * s..][..s];
                self.weights(q, k, keys, a, h, &mut p);
                let g = &dout[(h * s + a) * d..][..d];
                // The residual, and dv_b += p_b g.
                let at = a * width + h * d;
                dq[at..at + d].iter_mut().zip(g).for_each(|(x, &y)| *x += y);
                for (b, (&w, dp)) in p.iter().zip(dp.iter_mut()).enumerate() {
                    let vb = &v[b * width + h * d..][..d];
                    *dp = g
                        .iter()
                        .zip(vb)
                        .fold(T::zero(), |acc, (&x, &y)| acc + x * y);
                    if w != T::zero() {
                        let dvb = &mut dv[b * width + h * d..][..d];
                        dvb.iter_mut().zip(g).for_each(|(x, &y)| *x += w * y);
                    }
                }
                if keys.iter().all(|&key| key != 0) {
                    continue; // uniform whatever the scores: no gradient through them
                }
                let inner = p
                    .iter()
                    .zip(&dp)
                    .fold(T::zero(), |acc, (&w, &g)| acc + w * g);
                for (b, (&w, &g)) in p.iter().zip(&dp).enumerate() {
                    if w == T::zero() {
                        continue;
                    }
                    let ds = scale * w * (g - inner);
                    let (qa, kb) = (a * width + h * d, b * width + h * d);
                    for j in 0..d {
                        dq[qa + j] += ds * k[kb + j];
                        dk[kb + j] += ds * q[qa + j];
                    }
                }
            }
        }
    }

    fn forward<T: WithDType>(&self, q: &[T], k: &[T], v: &[T]) -> Vec<T> {
        let (s, width) = (self.steps, self.heads * self.hidden);
        let mut out = vec![T::zero(); q.len()];
        out.par_chunks_mut(s * width)
            .zip(
                q.par_chunks(s * width)
                    .zip(k.par_chunks(s * width))
                    .zip(v.par_chunks(s * width)),
            )
            .zip(self.blocked.par_chunks(self.heads * s * s))
            .for_each(|((out, ((q, k), v)), blocked)| self.forward_one(q, k, v, blocked, out));
        out
    }

    fn backward<T: WithDType>(&self, q: &[T], k: &[T], v: &[T], dout: &[T]) -> [Vec<T>; 3] {
        let (s, width) = (self.steps, self.heads * self.hidden);
        let len = s * width;
        let (mut dq, mut dk, mut dv) = (
            vec![T::zero(); q.len()],
            vec![T::zero(); q.len()],
            vec![T::zero(); q.len()],
        );
        dq.par_chunks_mut(len)
            .zip(dk.par_chunks_mut(len).zip(dv.par_chunks_mut(len)))
            .zip(
                q.par_chunks(len)
                    .zip(k.par_chunks(len))
                    .zip(v.par_chunks(len)),
            )
            .zip(
                self.blocked
                    .par_chunks(self.heads * s * s)
                    .zip(dout.par_chunks(len)),
            )
            .for_each(|(((dq, (dk, dv)), ((q, k), v)), (blocked, dout))| {
                self.backward_one((q, k, v), blocked, dout, dq, dk, dv)
            });
        [dq, dk, dv]
    }
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "mtft-attention"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l2.dims() != l1.dims() || l3.dims() != l1.dims() {
            bail!(
                "attention: q {:?}, k {:?}, v {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims()
            );
        }
        let out = match s1 {
            CpuStorage::F32(_) => {
                CpuStorage::F32(self.forward::<f32>(slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(self.forward::<f64>(slice(s1, l1)?, slice(s2, l2)?, slice(s3, l3)?))
            }
            _ => bail!("attention: f32 or f64 only"),
        };
        let n = l1.dims()[0];
        Ok((out, Shape::from((n, self.heads, self.steps, self.hidden))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _out: &Tensor,
        dout: &Tensor,
    ) -> Result<Grads3> {
        match q.dtype() {
            DType::F32 => shaped_like(
                self.backward::<f32>(&values(q)?, &values(k)?, &values(v)?, &values(dout)?),
                q,
            ),
            DType::F64 => shaped_like(
                self.backward::<f64>(&values(q)?, &values(k)?, &values(v)?, &values(dout)?),
                q,
            ),
            _ => bail!("attention: f32 or f64 only"),
        }
    }
}

/// Three gradients shaped as `like`.
fn shaped_like<T: WithDType>([a, b, c]: [Vec<T>; 3], like: &Tensor) -> Result<Grads3> {
    let t = |g| Tensor::from_vec(g, like.shape(), like.device()).map(Some);
    Ok((t(a)?, t(b)?, t(c)?))
}

struct LinearOp;

impl LinearOp {
    /// `y [rows, out]` for `x [rows, in]`, in f64 (the gradient checks) by plain loops.
    fn forward_f64(x: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
        let (out, inputs) = (b.len(), w.len() / b.len());
        let mut y = Vec::with_capacity(x.len() / inputs * out);
        for row in x.chunks_exact(inputs) {
            y.extend(
                w.chunks_exact(inputs)
                    .zip(b)
                    .map(|(w, &b)| b + row.iter().zip(w).map(|(x, w)| x * w).sum::<f64>()),
            );
        }
        y
    }

    fn forward_f32(x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
        let (out, inputs) = (b.len(), w.len() / b.len());
        let rows = x.len() / inputs;
        let mut y = Vec::with_capacity(rows * out);
        for _ in 0..rows {
            y.extend_from_slice(b);
        }
        if rows > 0 {
            matmul_on(
                MatMut::new(&mut y, rows, out, out),
                Mat::new(x, rows, inputs, inputs),
                Mat::new(w, out, inputs, inputs).t(),
                true,
                candle_core::utils::get_num_threads(),
            );
        }
        y
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "mtft-linear"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (w_dims, x_dims) = (l2.dims(), l1.dims());
        let out = l3.shape().elem_count();
        if w_dims.len() != 2 || w_dims[0] != out || x_dims.last() != Some(&w_dims[1]) {
            bail!("linear: x {x_dims:?}, W {w_dims:?}, b [{out}]");
        }
        let y = match s1 {
            CpuStorage::F32(_) => CpuStorage::F32(Self::forward_f32(
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
            )),
            CpuStorage::F64(_) => CpuStorage::F64(Self::forward_f64(
                slice(s1, l1)?,
                slice(s2, l2)?,
                slice(s3, l3)?,
            )),
            _ => bail!("linear: f32 or f64 only"),
        };
        let mut dims = x_dims.to_vec();
        *dims.last_mut().expect("rank >= 1") = out;
        Ok((y, Shape::from(dims)))
    }

    /// `dx = dy W`, `dW = dy^T x`, `db = sum of dy's rows`, as candle products of detached
    /// tensors (no graph of their own).
    fn bwd(&self, x: &Tensor, w: &Tensor, _b: &Tensor, _y: &Tensor, dy: &Tensor) -> Result<Grads3> {
        let (out, inputs) = w.dims2()?;
        let rows = x.elem_count() / inputs;
        let dy = dy.detach().contiguous()?.reshape((rows, out))?;
        let x2 = x.detach().reshape((rows, inputs))?;
        let dx = dy.matmul(&w.detach())?.reshape(x.shape())?;
        let dw = dy.t()?.matmul(&x2)?;
        // (candle's sum over rows was a tenth of the step.)
        let db = match dy.dtype() {
            DType::F32 => column_sums::<f32>(&values(&dy)?, out, dy.device())?,
            DType::F64 => column_sums::<f64>(&values(&dy)?, out, dy.device())?,
            _ => bail!("linear: f32 or f64 only"),
        };
        Ok((Some(dx), Some(dw), Some(db)))
    }
}

/// The sums of the columns of a row-major `[rows, cols]` matrix, as a `[cols]` tensor.
fn column_sums<T: WithDType>(m: &[T], cols: usize, device: &candle_core::Device) -> Result<Tensor> {
    let mut sums = vec![T::zero(); cols];
    for row in m.chunks_exact(cols) {
        sums.iter_mut().zip(row).for_each(|(s, &v)| *s += v);
    }
    Tensor::from_vec(sums, cols, device)
}

struct MaskedSoftmax {
    scale: f64,
}

impl MaskedSoftmax {
    fn forward<T: WithDType>(&self, scores: &[T], blocked: &[u8], len: usize) -> Vec<T> {
        let scale = T::from_f64(self.scale);
        let mut p = vec![T::zero(); scores.len()];
        for ((row, keys), out) in scores
            .chunks_exact(len)
            .zip(blocked.chunks_exact(len))
            .zip(p.chunks_exact_mut(len))
        {
            let max = row
                .iter()
                .zip(keys)
                .filter(|(_, &k)| k == 0)
                .map(|(&s, _)| s * scale)
                .fold(None, |m: Option<T>, s| {
                    Some(m.map_or(s, |m| if s > m { s } else { m }))
                });
            let Some(max) = max else {
                out.fill(T::from_f64(1.0 / len as f64));
                continue;
            };
            let mut sum = T::zero();
            for ((o, &s), &k) in out.iter_mut().zip(row).zip(keys) {
                if k == 0 {
                    *o = T::from_f64((s * scale - max).to_f64().exp());
                    sum += *o;
                }
            }
            out.iter_mut().for_each(|o| *o = *o / sum);
        }
        p
    }

    /// d scores from the output `p` and its gradient: `scale * p (dp - <dp, p>)` where a
    /// key is visible, 0 elsewhere (blocked keys have p = 0; a fully blocked row's uniform
    /// output does not depend on its scores).
    fn backward<T: WithDType>(&self, p: &[T], dp: &[T], blocked: &[u8], len: usize) -> Vec<T> {
        let scale = T::from_f64(self.scale);
        let mut ds = vec![T::zero(); p.len()];
        for (((p, dp), keys), ds) in p
            .chunks_exact(len)
            .zip(dp.chunks_exact(len))
            .zip(blocked.chunks_exact(len))
            .zip(ds.chunks_exact_mut(len))
        {
            if keys.iter().all(|&k| k != 0) {
                continue;
            }
            let inner = p.iter().zip(dp).fold(T::zero(), |a, (&p, &g)| a + p * g);
            for ((d, &p), &g) in ds.iter_mut().zip(p).zip(dp) {
                *d = scale * p * (g - inner);
            }
        }
        ds
    }
}

impl CustomOp2 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "mtft-masked-softmax"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let len = l1.dims().last().copied().unwrap_or(1);
        let blocked = slice::<u8>(s2, l2)?;
        let p = match s1 {
            CpuStorage::F32(_) => {
                CpuStorage::F32(self.forward::<f32>(slice(s1, l1)?, blocked, len))
            }
            CpuStorage::F64(_) => {
                CpuStorage::F64(self.forward::<f64>(slice(s1, l1)?, blocked, len))
            }
            _ => bail!("masked softmax: f32 or f64 only"),
        };
        Ok((p, l1.shape().clone()))
    }

    fn bwd(
        &self,
        scores: &Tensor,
        blocked: &Tensor,
        p: &Tensor,
        dp: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let len = scores.dims().last().copied().unwrap_or(1);
        let keys = values::<u8>(blocked)?;
        let ds = match scores.dtype() {
            DType::F32 => Tensor::from_vec(
                self.backward::<f32>(&values(p)?, &values(dp)?, &keys, len),
                scores.shape(),
                scores.device(),
            ),
            DType::F64 => Tensor::from_vec(
                self.backward::<f64>(&values(p)?, &values(dp)?, &keys, len),
                scores.shape(),
                scores.device(),
            ),
            _ => bail!("masked softmax: f32 or f64 only"),
        }?;
        Ok((Some(ds), None))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The composed ops these replace (candle's, differentiable).
    fn composed_layer_norm(x: &Tensor, w: &Tensor, b: &Tensor) -> Tensor {
        candle_nn::ops::layer_norm_slow(x, w, b, 1e-5).unwrap()
    }

    fn composed_masked_softmax(s: &Tensor, blocked: &Tensor, scale: f64) -> Tensor {
        let fill = Tensor::new(-1e9f64, s.device())
            .unwrap()
            .broadcast_as(s.shape())
            .unwrap();
        let masked = blocked.where_cond(&fill, &(s * scale).unwrap()).unwrap();
        candle_nn::ops::softmax(&masked, candle_core::D::Minus1).unwrap()
    }

    fn close(a: &Tensor, b: &Tensor, tol: f64) {
        let (a, b) = (values::<f64>(a).unwrap(), values::<f64>(b).unwrap());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
        }
    }

    /// The same outputs, and the same gradients of a random weighted sum of them (so that
    /// every output's gradient differs) with respect to `vars`.
    fn same_function_and_gradients(ours: Tensor, theirs: Tensor, vars: &[&Var]) {
        close(&ours, &theirs, 1e-12);
        let r = Tensor::randn(0f64, 1.0, ours.shape(), ours.device()).unwrap();
        let grads = |y: Tensor| (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let (g1, g2) = (grads(ours), grads(theirs));
        for v in vars {
            close(g1.get(v).unwrap(), g2.get(v).unwrap(), 1e-10);
        }
    }

    fn var(mean: f64, std: f64, shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::randn(mean, std, shape, &Device::Cpu).unwrap()).unwrap()
    }

    #[test]
    fn layer_norm_and_its_gradients_match_the_composed_op() {
        let (x, w, b) = (
            var(1.0, 2.0, &[3, 4, 6]),
            var(1.0, 0.3, &[6]),
            var(0.0, 0.3, &[6]),
        );
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        same_function_and_gradients(ours, composed_layer_norm(&x, &w, &b), &[&x, &w, &b]);
    }

    #[test]
    fn linear_and_its_gradients_match_the_composed_op() {
        let (x, w, b) = (
            var(0.0, 1.0, &[2, 3, 4]),
            var(0.0, 1.0, &[5, 4]),
            var(0.0, 1.0, &[5]),
        );
        let theirs = x
            .broadcast_matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        same_function_and_gradients(linear(&x, &w, &b).unwrap(), theirs, &[&x, &w, &b]);
        // f32 goes through gemm.
        let to32 = |t: &Tensor| t.to_dtype(DType::F32).unwrap();
        let y32 = linear(&to32(&x), &to32(&w), &to32(&b)).unwrap();
        close(
            &y32.to_dtype(DType::F64).unwrap(),
            &linear(&x, &w, &b).unwrap(),
            1e-5,
        );
    }

    #[test]
    fn masked_softmax_and_its_gradient_match_the_composed_op() {
        let s = var(0.0, 3.0, &[2, 3, 5]);
        // Row 0 of each group fully blocked, the others partly.
        let mask: Vec<u8> = (0..30)
            .map(|i| u8::from(i % 15 < 5 || i % 3 == 1))
            .collect();
        let blocked = Tensor::from_vec(mask, (2, 3, 5), &Device::Cpu).unwrap();
        let ours = masked_softmax(&s, &blocked, 0.5).unwrap();
        same_function_and_gradients(ours, composed_masked_softmax(&s, &blocked, 0.5), &[&s]);
    }

    #[test]
    fn attention_and_its_gradients_match_the_composed_ops() {
        // N = 2 vehicles, S = 4 steps, H = 2 heads of D = 3; vehicle 1 step 2's queries see
        // nothing at head 1.
        let (n, s, h, d) = (2, 4, 2, 3);
        let (q, k, v) = (
            var(0.0, 1.0, &[n, s, h * d]),
            var(0.0, 1.0, &[n, s, h * d]),
            var(0.0, 1.0, &[n, s, h * d]),
        );
        let mask: Vec<u8> = (0..n * h * s * s)
            .map(|i| u8::from(i % 5 == 1 || (24..28).contains(&(i % 32)) && i >= 32))
            .collect();
        let blocked = Tensor::from_vec(mask, (n, h, s, s), &Device::Cpu).unwrap();
        let ours = attention(&q, &k, &v, &blocked, h).unwrap();
        let split = |x: &Var| {
            x.reshape((n, s, h, d))
                .unwrap()
                .transpose(1, 2)
                .unwrap()
                .contiguous()
                .unwrap()
        };
        let (qh, kh, vh) = (split(&q), split(&k), split(&v));
        let scores = qh.matmul(&kh.t().unwrap()).unwrap();
        let p = composed_masked_softmax(&scores, &blocked, 1.0 / (d as f64).sqrt());
        let theirs = (p.matmul(&vh).unwrap() + qh).unwrap();
        same_function_and_gradients(ours, theirs, &[&q, &k, &v]);
    }
}
