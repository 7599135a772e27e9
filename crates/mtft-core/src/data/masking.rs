//! The missing-data protocol of MODEL.md: hiding steps of the targets' histories.
//!
//! Only target rows (row 0 of each scene) are touched; neighbours keep their real gaps.
//! Every function is seeded through [`SplitMix64`], so a seed fixes the masks on every
//! machine. Scenes are processed in batch order from one stream.
//!
//! ## The released rule (training, validation, and the released test code)
//! Draw `k` uniformly from `int(L*lo) ..= int(L*hi) - 1` (Python's `int`, i.e. floor for
//! these non-negative values; when that range is empty, `k = int(L*lo)`), then hide `k`
//! distinct steps chosen uniformly among all L steps of the target's history (a step that
//! was already missing stays missing). Training and validation use `(lo, hi) = (0.0, 0.9)`.
//! With this rule the released "(0, 30%]" bucket really hides 0..20% at L = 15
//! (k in 0..=3), which is why [`hide_exact`] exists.
//!
//! ## The exact-interval rule (evaluation buckets)
//! For a bucket `(lo, hi]` (e.g. [`BUCKETS`]), the target's total share of missing steps
//! after masking, `m / L` with real gaps included, must lie in `(lo, hi]`. The allowed
//! totals are `m_min = floor(L*lo) + 1 ..= m_max = floor(L*hi)` ([`exact_range`]);
//! `m` is drawn uniformly from `max(m_min, already missing) ..= m_max` and
//! `m - already missing` of the observed steps are hidden, chosen uniformly. A target that
//! already misses more than `m_max` steps cannot be in the bucket: it is left as it is and
//! reported as `None`, and evaluation should leave that scene out of the bucket.
//! Since `hi <= 0.9 < 1`, at least one step always stays observed.

use crate::batch::Batch;
use crate::rng::SplitMix64;

/// The evaluation buckets of the paper: (0, 30%], (30, 60%], (60, 90%].
pub const BUCKETS: [(f64, f64); 3] = [(0.0, 0.3), (0.3, 0.6), (0.6, 0.9)];

/// Training and validation setting of the release.
pub const TRAIN_RANGE: (f64, f64) = (0.0, 0.9);

const EPS: f64 = 1e-9;

fn floor_share(l: usize, share: f64) -> usize {
    // int(L * share), robust to 0.3 * 10 = 2.9999999999999996.
    ((l as f64 * share) + EPS).floor().max(0.0) as usize
}

/// `k` of the released rule.
pub fn draw_hidden_count(rng: &mut SplitMix64, history_len: usize, lo: f64, hi: f64) -> usize {
    let a = floor_share(history_len, lo);
    let b = floor_share(history_len, hi);
    if b <= a + 1 {
        return a.min(history_len);
    }
    (a + rng.below((b - a) as u64) as usize).min(history_len)
}

/// Hides `k` distinct steps chosen uniformly among all steps of `observed` (a partial
/// Fisher-Yates over the step indices). Returns how many were observed before.
pub fn hide_steps(rng: &mut SplitMix64, observed: &mut [u8], k: usize) -> usize {
    let l = observed.len();
    let mut idx: Vec<usize> = (0..l).collect();
    let mut newly = 0;
    for i in 0..k.min(l) {
        let j = i + rng.below((l - i) as u64) as usize;
        idx.swap(i, j);
        if observed[idx[i]] == 1 {
            newly += 1;
        }
        observed[idx[i]] = 0;
    }
    newly
}

/// The released rule on one target row: returns `k`.
pub fn hide_released(rng: &mut SplitMix64, observed: &mut [u8], lo: f64, hi: f64) -> usize {
    let k = draw_hidden_count(rng, observed.len(), lo, hi);
    hide_steps(rng, observed, k);
    k
}

/// Allowed totals of missing steps for the bucket `(lo, hi]` at history length L.
pub fn exact_range(history_len: usize, lo: f64, hi: f64) -> std::ops::RangeInclusive<usize> {
    let m_min = floor_share(history_len, lo) + 1;
    let m_max = floor_share(history_len, hi).min(history_len);
    m_min..=m_max
}

/// The exact-interval rule on one target row: returns the total of missing steps after
/// masking, or `None` (row untouched) when the row cannot be in the bucket.
pub fn hide_exact(rng: &mut SplitMix64, observed: &mut [u8], lo: f64, hi: f64) -> Option<usize> {
    let l = observed.len();
    let range = exact_range(l, lo, hi);
    let already = observed.iter().filter(|&&o| o == 0).count();
    let lo_m = (*range.start()).max(already);
    let hi_m = *range.end();
    if lo_m > hi_m {
        return None;
    }
    let m = lo_m + rng.below((hi_m - lo_m + 1) as u64) as usize;
    let mut visible: Vec<usize> = (0..l).filter(|&i| observed[i] == 1).collect();
    let hide = m - already;
    for i in 0..hide {
        let j = i + rng.below((visible.len() - i) as u64) as usize;
        visible.swap(i, j);
        observed[visible[i]] = 0;
    }
    Some(m)
}

fn target_rows(batch: &Batch) -> Vec<usize> {
    batch.scene_ranges().into_iter().map(|r| r.start).collect()
}

/// The released rule on every scene's target: `k` per scene.
pub fn mask_targets_released(batch: &mut Batch, lo: f64, hi: f64, seed: u64) -> Vec<usize> {
    let l = batch.history_len;
    let mut rng = SplitMix64::named(seed, "mask/released");
    target_rows(batch)
        .into_iter()
        .map(|row| {
            hide_released(
                &mut rng,
                &mut batch.observed[row * l..(row + 1) * l],
                lo,
                hi,
            )
        })
        .collect()
}

/// The exact-interval rule on every scene's target: the total of missing steps per scene,
/// `None` for scenes that cannot be in the bucket (left untouched).
pub fn mask_targets_exact(batch: &mut Batch, lo: f64, hi: f64, seed: u64) -> Vec<Option<usize>> {
    let l = batch.history_len;
    let mut rng = SplitMix64::named(seed, &format!("mask/exact/{lo}/{hi}"));
    target_rows(batch)
        .into_iter()
        .map(|row| {
            hide_exact(
                &mut rng,
                &mut batch.observed[row * l..(row + 1) * l],
                lo,
                hi,
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_range_matches_model_md() {
        let mut rng = SplitMix64::new(1);
        let ks: Vec<usize> = (0..2000)
            .map(|_| draw_hidden_count(&mut rng, 15, 0.0, 0.9))
            .collect();
        assert_eq!(*ks.iter().min().unwrap(), 0);
        assert_eq!(*ks.iter().max().unwrap(), 12); // int(13.5) - 1
        let ks: Vec<usize> = (0..2000)
            .map(|_| draw_hidden_count(&mut rng, 15, 0.0, 0.3))
            .collect();
        assert_eq!(*ks.iter().max().unwrap(), 3); // the released "(0,30%]" is 0..20%
    }

    #[test]
    fn hide_steps_hides_exactly_k_distinct() {
        let mut rng = SplitMix64::new(3);
        for k in 0..=15 {
            let mut o = vec![1u8; 15];
            assert_eq!(hide_steps(&mut rng, &mut o, k), k);
            assert_eq!(o.iter().filter(|&&v| v == 0).count(), k);
        }
    }

    #[test]
    fn exact_rule_lands_in_the_bucket() {
        assert_eq!(exact_range(15, 0.0, 0.3), 1..=4);
        assert_eq!(exact_range(15, 0.3, 0.6), 5..=9);
        assert_eq!(exact_range(15, 0.6, 0.9), 10..=13);
        assert_eq!(exact_range(20, 0.6, 0.9), 13..=18);
        assert_eq!(exact_range(10, 0.0, 0.3), 1..=3);
        let mut rng = SplitMix64::new(5);
        for &(lo, hi) in &BUCKETS {
            for _ in 0..300 {
                let mut o = vec![1u8; 15];
                o[3] = 0; // a real gap counts
                let m = hide_exact(&mut rng, &mut o, lo, hi).unwrap();
                let missing = o.iter().filter(|&&v| v == 0).count();
                assert_eq!(missing, m);
                let share = missing as f64 / 15.0;
                assert!(
                    share > lo && share <= hi + 1e-12,
                    "{share} not in ({lo}, {hi}]"
                );
                assert_eq!(o[3], 0);
            }
        }
        let mut o = vec![0u8; 15];
        o[0] = 1;
        assert_eq!(hide_exact(&mut rng, &mut o, 0.0, 0.3), None);
        assert_eq!(o.iter().filter(|&&v| v == 1).count(), 1);
    }
}
