//! The release's missing-data protocol (`docs/model.md`): hiding steps of the targets'
//! histories.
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
//!
//! ## Hiding patterns ([`HidePattern`])
//! The rules above say how many steps are hidden; the pattern says which. Real
//! occlusions hide runs of steps, often the latest ones (a vehicle goes behind a truck and
//! is still behind it at the prediction time), so besides the released choice there are
//! runs. With `k` steps to hide (released rule) among all L:
//! * `uniform` (the release): `k` distinct steps uniformly among all L ([`hide_steps`]).
//!   This is the released draw, unchanged, so its masks are the release's; with real gaps
//!   on top it may hide every observed step, as the release does.
//! * `contiguous`: the `k` consecutive steps `s .. s+k`, `s` uniform among the starts
//!   `0 ..= L-k` that leave at least one observed step outside the run.
//! * `trailing`: the last `k` steps `L-k .. L`, the run that hides the prediction time.
//! * `leading`: the first `k` steps `0 .. k`, a vehicle that came into view: most real
//!   gaps of Argoverse's tracks are of this kind. Not part of `mix`.
//! * `mix`: per scene, one of the first three, uniformly: after the count is drawn, one more
//!   draw from the same stream picks the pattern, which then places the hidden steps.
//!
//! The run patterns always keep one observed step of the target: when no start leaves
//! one (real gaps plus a long run), the run is shortened, one step at a time, until one
//! does (`trailing`: it stops just after the earliest observed step, `leading` just
//! before the latest). A complete history
//! is never shortened, since `k <= int(0.9 L) - 1 < L`.
//!
//! With the exact-interval rule, `h = m - already missing` of the observed steps are
//! hidden: `uniform` chooses them uniformly (as above), `contiguous` takes `h`
//! consecutive ones in the order of the observed steps (the first uniform among the
//! possible places), `trailing` the last `h` observed steps, `leading` the first `h`. So after hiding, the steps
//! from the first to the last one hidden are all missing: one run, real gaps inside it
//! included. `m < L` keeps at least one step observed.
//!
//! After hiding, a scene is re-centred on its target's last observed position (the
//! default in training and evaluation): see [`super::origin`].

use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::batch::Batch;
use crate::error::{Error, Result};
use crate::rng::SplitMix64;

/// The evaluation buckets of the paper: (0, 30%], (30, 60%], (60, 90%].
pub const BUCKETS: [(f64, f64); 3] = [(0.0, 0.3), (0.3, 0.6), (0.6, 0.9)];

/// Training and validation setting of the release.
pub const TRAIN_RANGE: (f64, f64) = (0.0, 0.9);

const EPS: f64 = 1e-9;

/// Which steps of a target are hidden (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HidePattern {
    /// Distinct steps uniformly among all L: the release.
    #[default]
    Uniform,
    /// One run of consecutive steps at a uniformly drawn place.
    Contiguous,
    /// The last steps of the history.
    Trailing,
    /// The first steps of the history: a vehicle that came into view (most real gaps).
    Leading,
    /// One of the three per scene, uniformly.
    Mix,
}

impl HidePattern {
    pub fn name(self) -> &'static str {
        match self {
            HidePattern::Uniform => "uniform",
            HidePattern::Contiguous => "contiguous",
            HidePattern::Trailing => "trailing",
            HidePattern::Leading => "leading",
            HidePattern::Mix => "mix",
        }
    }

    /// One sentence for reports.
    pub fn description(self) -> &'static str {
        match self {
            HidePattern::Uniform => {
                "the hidden steps are drawn uniformly among the history (the release)"
            }
            HidePattern::Contiguous => {
                "the hidden steps are one run of consecutive steps at a uniformly drawn place"
            }
            HidePattern::Trailing => {
                "the hidden steps are the last ones of the history (the prediction time included)"
            }
            HidePattern::Leading => {
                "the hidden steps are the first ones of the history (a vehicle coming into view)"
            }
            HidePattern::Mix => "per scene one of uniform, contiguous and trailing, uniformly",
        }
    }

    /// The pattern used for one scene: `mix` draws one of the others.
    fn resolve(self, rng: &mut SplitMix64) -> HidePattern {
        match self {
            HidePattern::Mix => [
                HidePattern::Uniform,
                HidePattern::Contiguous,
                HidePattern::Trailing,
            ][rng.below(3) as usize],
            p => p,
        }
    }
}

impl std::fmt::Display for HidePattern {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for HidePattern {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "uniform" | "released" => Ok(HidePattern::Uniform),
            "contiguous" | "run" => Ok(HidePattern::Contiguous),
            "trailing" | "last" => Ok(HidePattern::Trailing),
            "leading" | "first" => Ok(HidePattern::Leading),
            "mix" | "mixed" => Ok(HidePattern::Mix),
            _ => Err(Error::Config(format!(
                "unknown hiding pattern `{s}` (expected uniform, contiguous, trailing, leading or mix)"
            ))),
        }
    }
}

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

/// Hides the run `start .. start + k` of `observed`.
fn hide_run(observed: &mut [u8], start: usize, k: usize) {
    observed[start..start + k].fill(0);
}

/// The starts of runs of `k` steps that leave an observed step outside the run.
fn run_starts(observed: &[u8], k: usize) -> Vec<usize> {
    let l = observed.len();
    if k > l {
        return Vec::new();
    }
    (0..=l - k)
        .filter(|&s| observed[..s].contains(&1) || observed[s + k..].contains(&1))
        .collect()
}

/// Hides `k` steps of one target row by `pattern` (`mix` already resolved or not):
/// returns the steps in the hidden set (`k`, less when a run was shortened to keep an
/// observed step; see the module doc).
pub fn hide_count(
    rng: &mut SplitMix64,
    observed: &mut [u8],
    k: usize,
    pattern: HidePattern,
) -> usize {
    let l = observed.len();
    let k = k.min(l);
    let any_observed = observed.contains(&1);
    match pattern.resolve(rng) {
        HidePattern::Uniform | HidePattern::Mix => {
            // (resolved: never Mix)
            hide_steps(rng, observed, k);
            k
        }
        HidePattern::Contiguous => {
            if !any_observed {
                let s = rng.below((l - k + 1) as u64) as usize;
                hide_run(observed, s, k);
                return k;
            }
            let mut k = k;
            loop {
                let starts = run_starts(observed, k);
                if !starts.is_empty() {
                    let s = starts[rng.below(starts.len() as u64) as usize];
                    hide_run(observed, s, k);
                    return k;
                }
                k -= 1; // k = 0 always has a start when a step is observed
            }
        }
        HidePattern::Trailing => {
            let k = match observed.iter().position(|&o| o == 1) {
                Some(first) => k.min(l - 1 - first),
                None => k,
            };
            hide_run(observed, l - k, k);
            k
        }
        HidePattern::Leading => {
            let k = match observed.iter().rposition(|&o| o == 1) {
                Some(last) => k.min(last),
                None => k,
            };
            hide_run(observed, 0, k);
            k
        }
    }
}

/// The released count rule on one target row with `pattern`: returns the steps in the
/// hidden set (`k`, see [`hide_count`]). `uniform` is the release's draw.
pub fn hide_released(
    rng: &mut SplitMix64,
    observed: &mut [u8],
    lo: f64,
    hi: f64,
    pattern: HidePattern,
) -> usize {
    let k = draw_hidden_count(rng, observed.len(), lo, hi);
    hide_count(rng, observed, k, pattern)
}

/// Allowed totals of missing steps for the bucket `(lo, hi]` at history length L.
pub fn exact_range(history_len: usize, lo: f64, hi: f64) -> std::ops::RangeInclusive<usize> {
    let m_min = floor_share(history_len, lo) + 1;
    let m_max = floor_share(history_len, hi).min(history_len);
    m_min..=m_max
}

/// The exact-interval rule on one target row with `pattern` (see the module doc): returns
/// the total of missing steps after masking, or `None` (row untouched) when the row
/// cannot be in the bucket.
pub fn hide_exact(
    rng: &mut SplitMix64,
    observed: &mut [u8],
    lo: f64,
    hi: f64,
    pattern: HidePattern,
) -> Option<usize> {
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
    let n = visible.len();
    match pattern.resolve(rng) {
        HidePattern::Uniform | HidePattern::Mix => {
            // (resolved: never Mix)
            for i in 0..hide {
                let j = i + rng.below((n - i) as u64) as usize;
                visible.swap(i, j);
                observed[visible[i]] = 0;
            }
        }
        HidePattern::Contiguous => {
            let first = rng.below((n - hide + 1) as u64) as usize;
            for &i in &visible[first..first + hide] {
                observed[i] = 0;
            }
        }
        HidePattern::Trailing => {
            for &i in &visible[n - hide..] {
                observed[i] = 0;
            }
        }
        HidePattern::Leading => {
            for &i in &visible[..hide] {
                observed[i] = 0;
            }
        }
    }
    Some(m)
}

fn target_rows(batch: &Batch) -> Vec<usize> {
    batch.scene_ranges().into_iter().map(|r| r.start).collect()
}

/// The released rule with `pattern` on every scene's target: the steps hidden per scene
/// (`k`, see [`hide_count`]). `uniform` draws the release's masks.
pub fn mask_targets_released(
    batch: &mut Batch,
    lo: f64,
    hi: f64,
    pattern: HidePattern,
    seed: u64,
) -> Vec<usize> {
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
                pattern,
            )
        })
        .collect()
}

/// The exact-interval rule with `pattern` on every scene's target: the total of missing
/// steps per scene, `None` for scenes that cannot be in the bucket (left untouched).
pub fn mask_targets_exact(
    batch: &mut Batch,
    lo: f64,
    hi: f64,
    pattern: HidePattern,
    seed: u64,
) -> Vec<Option<usize>> {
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
                pattern,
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

    fn hidden(before: &[u8], after: &[u8]) -> Vec<usize> {
        (0..before.len())
            .filter(|&i| before[i] == 1 && after[i] == 0)
            .collect()
    }

    #[test]
    fn each_pattern_hides_what_it_says() {
        let mut rng = SplitMix64::new(11);
        let mut starts = std::collections::BTreeSet::new();
        for k in 0..20 {
            for _ in 0..50 {
                let full = vec![1u8; 20];
                let mut o = full.clone();
                assert_eq!(hide_count(&mut rng, &mut o, k, HidePattern::Contiguous), k);
                let h = hidden(&full, &o);
                assert_eq!(h.len(), k);
                if let (Some(&a), Some(&b)) = (h.first(), h.last()) {
                    assert_eq!(b - a + 1, k, "one run: {o:?}");
                }
                let mut o = full.clone();
                assert_eq!(hide_count(&mut rng, &mut o, k, HidePattern::Trailing), k);
                assert_eq!(hidden(&full, &o), (20 - k..20).collect::<Vec<_>>());
                let mut o = full.clone();
                assert_eq!(hide_count(&mut rng, &mut o, k, HidePattern::Leading), k);
                assert_eq!(hidden(&full, &o), (0..k).collect::<Vec<_>>());
                let mut o = full.clone();
                assert_eq!(hide_count(&mut rng, &mut o, k, HidePattern::Uniform), k);
                assert_eq!(hidden(&full, &o).len(), k);
            }
        }
        for _ in 0..2000 {
            let mut o = vec![1u8; 20];
            hide_count(&mut rng, &mut o, 3, HidePattern::Contiguous);
            starts.insert(o.iter().position(|&v| v == 0).unwrap());
        }
        assert_eq!(starts.len(), 18, "a run of 3 starts anywhere in 0..=17");
    }

    #[test]
    fn uniform_is_the_released_draw() {
        // The same stream gives the same masks through both entry points.
        let (mut a, mut b) = (SplitMix64::new(4), SplitMix64::new(4));
        for _ in 0..200 {
            let (mut x, mut y) = (vec![1u8; 15], vec![1u8; 15]);
            x[2] = 0;
            y[2] = 0;
            let k = draw_hidden_count(&mut a, 15, 0.0, 0.9);
            hide_steps(&mut a, &mut x, k);
            assert_eq!(
                hide_released(&mut b, &mut y, 0.0, 0.9, HidePattern::Uniform),
                k
            );
            assert_eq!(x, y);
        }
        assert_eq!(a.state(), b.state());
    }

    #[test]
    fn runs_keep_one_observed_step() {
        let mut rng = SplitMix64::new(2);
        // Observed only at steps 3 and 4 of 10.
        let before: Vec<u8> = (0..10).map(|i| u8::from(i == 3 || i == 4)).collect();
        for _ in 0..100 {
            let mut o = before.clone();
            let k = hide_count(&mut rng, &mut o, 9, HidePattern::Trailing);
            assert_eq!(k, 6, "stops just after step 3");
            assert_eq!(
                o,
                before
                    .iter()
                    .enumerate()
                    .map(|(i, &v)| u8::from(i == 3) & v)
                    .collect::<Vec<_>>()
            );
            let mut o = before.clone();
            let k = hide_count(&mut rng, &mut o, 9, HidePattern::Contiguous);
            // The longest run that leaves step 3 or 4 observed: 4..=9.
            assert_eq!(k, 6, "{o:?}");
            assert_eq!(hidden(&before, &o), vec![4]);
            let mut o = before.clone();
            hide_count(&mut rng, &mut o, 9, HidePattern::Mix);
            let mut o2 = before.clone();
            let _ = hide_exact(&mut rng, &mut o2, 0.0, 0.9, HidePattern::Contiguous);
            assert!(o2.contains(&1));
        }
    }

    #[test]
    fn exact_rule_patterns_hide_one_run_of_observed_steps() {
        let mut rng = SplitMix64::new(9);
        let mut used = std::collections::BTreeSet::new();
        for _ in 0..300 {
            let mut before = vec![1u8; 20];
            before[5] = 0; // a real gap inside a run stays a gap
            let mut o = before.clone();
            let m = hide_exact(&mut rng, &mut o, 0.3, 0.6, HidePattern::Trailing).unwrap();
            assert_eq!(o.iter().filter(|&&v| v == 0).count(), m);
            let h = hidden(&before, &o);
            assert_eq!(*h.last().unwrap(), 19);
            assert!((h[0]..20).all(|i| o[i] == 0), "{o:?}");
            let mut o = before.clone();
            let m = hide_exact(&mut rng, &mut o, 0.3, 0.6, HidePattern::Contiguous).unwrap();
            assert_eq!(o.iter().filter(|&&v| v == 0).count(), m);
            let h = hidden(&before, &o);
            assert!((h[0]..=*h.last().unwrap()).all(|i| o[i] == 0), "{o:?}");
            let mut o = before.clone();
            let m = hide_exact(&mut rng, &mut o, 0.3, 0.6, HidePattern::Mix).unwrap();
            assert_eq!(o.iter().filter(|&&v| v == 0).count(), m);
            used.insert(o[19] == 0 && o[18] == 0);
        }
        assert_eq!(used.len(), 2, "mix is not always trailing");
        assert_eq!(
            "trailing".parse::<HidePattern>().unwrap(),
            HidePattern::Trailing
        );
        assert!("x".parse::<HidePattern>().is_err());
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
                let m = hide_exact(&mut rng, &mut o, lo, hi, HidePattern::Uniform).unwrap();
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
        assert_eq!(
            hide_exact(&mut rng, &mut o, 0.0, 0.3, HidePattern::Uniform),
            None
        );
        assert_eq!(o.iter().filter(|&&v| v == 1).count(), 1);
    }
}
