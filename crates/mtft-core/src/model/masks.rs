//! Scale masks, observation masks and the information increment (paper: MAH and CRMF;
//! `docs/model.md`, masks). All masks use the released model's convention: 1 = blocked.
//!
//! They are plain data computed once per batch (the scale mask once per L) and turned
//! into tensors once, then shared by the four encoder passes and CRMF.

use candle_core::{Device, Result, Tensor};

/// `S[h, a, b]` (`[H, L, L]`): 0 where `a - b` is divisible by `h + 1`, else 1; head h
/// attends to every (h+1)-th step. With `enabled = false` (the V-TF ablation) every
/// head sees every step.
pub fn scale_mask(heads: usize, len: usize, enabled: bool) -> Vec<u8> {
    let mut s = vec![0u8; heads * len * len];
    if enabled {
        for h in 0..heads {
            for a in 0..len {
                for b in 0..len {
                    s[(h * len + a) * len + b] = u8::from(a.abs_diff(b) % (h + 1) != 0);
                }
            }
        }
    }
    s
}

/// `O[n, h, a, b] = max(S[h, a, b], 1 - observed[n, b])` (`[N, H, L, L]`): a missing step
/// is blocked as a key for every head and every query row; query rows are never blocked.
pub fn observation_mask(scale: &[u8], observed: &[u8], heads: usize, len: usize) -> Vec<u8> {
    let n = observed.len() / len;
    let mut o = Vec::with_capacity(n * heads * len * len);
    for row in observed.chunks_exact(len) {
        for s_h in scale.chunks_exact(len * len) {
            for s_a in s_h.chunks_exact(len) {
                o.extend(
                    s_a.iter()
                        .zip(row)
                        .map(|(&s, &obs)| s.max(u8::from(obs == 0))),
                );
            }
        }
    }
    o
}

/// The information increment `Delta[n, h, a] = sum_b (1 - O[n, h, a, b])` (`[N, H, L]`):
/// how many observed steps query step a sees at scale h.
pub fn information_increment(obs_mask: &[u8], len: usize) -> Vec<u32> {
    obs_mask
        .chunks_exact(len)
        .map(|keys| keys.iter().filter(|&&m| m == 0).count() as u32)
        .collect()
}

/// CRMF's aggregation weights `w = softmax over a of Delta` (`[N, H, L]`), computed in
/// f64: steps that see more observed steps weigh more.
pub fn continuity_weights(delta: &[u32], len: usize) -> Vec<f32> {
    let mut w = Vec::with_capacity(delta.len());
    for row in delta.chunks_exact(len) {
        let max = row.iter().copied().max().unwrap_or(0) as f64;
        let e: Vec<f64> = row.iter().map(|&d| (d as f64 - max).exp()).collect();
        let sum: f64 = e.iter().sum();
        w.extend(e.iter().map(|v| (v / sum) as f32));
    }
    w
}

/// The masks of one batch, as tensors.
#[derive(Clone, Debug)]
pub struct BatchMasks {
    /// Observation mask, u8 `[N, H, L, L]`, 1 = blocked.
    pub observation: Tensor,
    /// Continuity weights, f32 `[N, H, 1, L]` (ready to multiply `R_m [N, H, L, D]`).
    pub continuity: Tensor,
}

impl BatchMasks {
    pub fn new(
        scale: &[u8],
        observed: &[u8],
        heads: usize,
        len: usize,
        device: &Device,
    ) -> Result<Self> {
        let n = observed.len() / len;
        let o = observation_mask(scale, observed, heads, len);
        let w = continuity_weights(&information_increment(&o, len), len);
        Ok(BatchMasks {
            observation: Tensor::from_vec(o, (n, heads, len, len), device)?,
            continuity: Tensor::from_vec(w, (n, heads, 1, len), device)?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scale_mask_by_hand() {
        // H = 3, L = 4. Head 0 sees everything; head 1 every 2nd step; head 2 every 3rd.
        let s = scale_mask(3, 4, true);
        #[rustfmt::skip]
        let expected = [
            0,0,0,0, 0,0,0,0, 0,0,0,0, 0,0,0,0,
            0,1,0,1, 1,0,1,0, 0,1,0,1, 1,0,1,0,
            0,1,1,0, 1,0,1,1, 1,1,0,1, 0,1,1,0,
        ];
        assert_eq!(s, expected);
        assert!(scale_mask(3, 4, false).iter().all(|&v| v == 0));
    }

    #[test]
    fn observation_mask_blocks_missing_keys_for_every_head_and_query() {
        // H = 2, L = 3; step 1 missing. Head 1 blocks odd distances.
        let s = scale_mask(2, 3, true);
        let o = observation_mask(&s, &[1, 0, 1], 2, 3);
        #[rustfmt::skip]
        let expected = [
            0,1,0, 0,1,0, 0,1,0,   // head 0: only the missing key is blocked
            0,1,0, 1,1,1, 0,1,0,   // head 1: query 1 sees neither 0, 2 (odd) nor 1 (missing)
        ];
        assert_eq!(o, expected);
    }

    #[test]
    fn information_increment_and_weights_by_hand() {
        let s = scale_mask(2, 3, true);
        let o = observation_mask(&s, &[1, 0, 1], 2, 3);
        let delta = information_increment(&o, 3);
        assert_eq!(delta, vec![2, 2, 2, 2, 0, 2]);
        let w = continuity_weights(&delta, 3);
        // Head 0: uniform. Head 1: e^2 / (2 e^2 + 1) for steps 0 and 2, 1 / (2 e^2 + 1) for 1.
        let e2 = (2.0f64).exp();
        let expected = [
            1.0 / 3.0,
            1.0 / 3.0,
            1.0 / 3.0,
            e2 / (2.0 * e2 + 1.0),
            1.0 / (2.0 * e2 + 1.0),
            e2 / (2.0 * e2 + 1.0),
        ];
        for (a, b) in w.iter().zip(expected) {
            assert!((*a as f64 - b).abs() < 1e-7, "{w:?}");
        }
    }

    #[test]
    fn a_step_missing_for_all_heads_and_a_row_with_no_visible_key() {
        // All steps missing: every key blocked, Delta = 0 everywhere, weights uniform.
        let s = scale_mask(5, 4, true);
        let o = observation_mask(&s, &[0, 0, 0, 0], 5, 4);
        assert!(o.iter().all(|&m| m == 1));
        let delta = information_increment(&o, 4);
        assert!(delta.iter().all(|&d| d == 0));
        assert!(continuity_weights(&delta, 4)
            .iter()
            .all(|&w| (w - 0.25).abs() < 1e-7));
        // Only step 3 observed: at head 1 the query rows 0 and 2 (odd distance) see nothing.
        let o = observation_mask(&s, &[0, 0, 0, 1], 5, 4);
        let delta = information_increment(&o, 4);
        assert_eq!(&delta[4..8], &[0, 1, 0, 1]);
    }
}
