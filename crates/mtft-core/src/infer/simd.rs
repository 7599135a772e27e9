//! Element-wise kernels of the fast engine in the CPU's SIMD width (pulp picks AVX-512,
//! AVX2 or scalar code at run time) and the scalar functions they share with it.

use pulp::Simd;

/// Softmax over a row whose blocked keys hold -inf: they get weight 0, and a row with
/// every key blocked is uniform (the released -1e9 fill gives exactly this).
#[inline(always)]
pub(super) fn masked_softmax(row: &mut [f32]) {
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
pub(super) fn softmax(x: &mut [f32]) {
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
pub(crate) fn sum<S: Simd>(simd: S, x: &[f32]) -> f32 {
    let (head, tail) = S::as_simd_f32s(x);
    let acc = head
        .iter()
        .fold(simd.splat_f32s(0.0), |acc, &v| simd.add_f32s(acc, v));
    simd.reduce_sum_f32s(acc) + tail.iter().sum::<f32>()
}

/// `sum (x_i - mean)^2`.
#[inline(always)]
pub(crate) fn squared_deviation<S: Simd>(simd: S, x: &[f32], mean: f32) -> f32 {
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
pub(crate) fn dot<S: Simd>(simd: S, a: &[f32], b: &[f32]) -> f32 {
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
pub(crate) fn axpy<S: Simd>(simd: S, w: f32, x: &[f32], y: &mut [f32]) {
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

pub(super) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x))
}

#[inline(always)]
pub(super) fn tanh(x: f32) -> f32 {
    1.0 - 2.0 / (exp(2.0 * x) + 1.0)
}

/// `e^x` in plain f32 operations (Cephes' expf: x = k ln 2 + r, a degree-5 polynomial
/// for e^r, 2^k from the exponent bits), so loops over it vectorise; within 2 ulp of the
/// exact value, and saturating to 0 or f32::MAX outside (-87, 88).
#[inline(always)]
pub(super) fn exp(x: f32) -> f32 {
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

pub(super) fn leaky(x: f32) -> f32 {
    if x >= 0.0 {
        x
    } else {
        0.1 * x
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::infer::layers::transpose;
    use pulp::Scalar;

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
