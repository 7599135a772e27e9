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

use crate::matmul::{matmul_on, Mat, MatMut};

/// `LN(x) * weight + bias` over the last axis of `x`.
pub fn layer_norm(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        LayerNormOp { eps },
    )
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
        let db = dy.sum(0)?;
        Ok((Some(dx), Some(dw), Some(db)))
    }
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

    #[test]
    fn layer_norm_and_its_gradients_match_the_composed_op() {
        let dev = Device::Cpu;
        let x =
            Var::from_tensor(&(Tensor::randn(0f64, 2.0, (3, 4, 6), &dev).unwrap() + 1.0).unwrap())
                .unwrap();
        let w = Var::from_tensor(&Tensor::randn(1f64, 0.3, 6, &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f64, 0.3, 6, &dev).unwrap()).unwrap();
        // A weighted sum, so that every output's gradient differs.
        let r = Tensor::randn(0f64, 1.0, (3, 4, 6), &dev).unwrap();
        let ours = layer_norm(&x, &w, &b, 1e-5).unwrap();
        let theirs = composed_layer_norm(&x, &w, &b);
        close(&ours, &theirs, 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&x, &w, &b] {
            close(g1.get(v).unwrap(), g2.get(v).unwrap(), 1e-10);
        }
    }

    #[test]
    fn linear_and_its_gradients_match_the_composed_op() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 3, 4), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (5, 4), &dev).unwrap()).unwrap();
        let b = Var::from_tensor(&Tensor::randn(0f64, 1.0, 5, &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f64, 1.0, (2, 3, 5), &dev).unwrap();
        let ours = linear(&x, &w, &b).unwrap();
        let theirs = x
            .broadcast_matmul(&w.t().unwrap())
            .unwrap()
            .broadcast_add(&b)
            .unwrap();
        close(&ours, &theirs, 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&x, &w, &b] {
            close(g1.get(v).unwrap(), g2.get(v).unwrap(), 1e-10);
        }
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
        let dev = Device::Cpu;
        let s = Var::from_tensor(&Tensor::randn(0f64, 3.0, (2, 3, 5), &dev).unwrap()).unwrap();
        // Row 0 of each group fully blocked, the others partly.
        let mut mask = vec![0u8; 30];
        for (i, m) in mask.iter_mut().enumerate() {
            *m = u8::from(i % 15 < 5 || i % 3 == 1);
        }
        let blocked = Tensor::from_vec(mask, (2, 3, 5), &dev).unwrap();
        let r = Tensor::randn(0f64, 1.0, (2, 3, 5), &dev).unwrap();
        let ours = masked_softmax(&s, &blocked, 0.5).unwrap();
        let theirs = composed_masked_softmax(&s, &blocked, 0.5);
        close(&ours, &theirs, 1e-12);
        let g1 = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (theirs * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        close(g1.get(&s).unwrap(), g2.get(&s).unwrap(), 1e-10);
    }
}
