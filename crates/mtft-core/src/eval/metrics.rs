//! Evaluation metrics of the paper and of the field.
//!
//! Predictions and ground truth are plain row-major `[B, T, 2]` arrays in metres; step
//! `t = 1..T` of the future lies `t / rate` seconds after the last history step, so "at
//! k s" means the first `k * rate` steps (5k at 5 Hz, 10k at 10 Hz).
//!
//! * Paper RMSE at k s (Table I of the paper): `sqrt` of the mean squared coordinate error
//!   over samples, steps `1..=k*rate` and both coordinates. Cumulative and per coordinate.
//! * Per-step RMSE at k s (CS-LSTM and its descendants): `sqrt` of the mean over samples of
//!   the squared Euclidean error at step `k*rate`. The two are not comparable.
//! * ADE / FDE: mean Euclidean error over the steps / at the last step; MR (miss rate):
//!   share of samples whose FDE exceeds a threshold (2 m on Argoverse). The `_within`
//!   variants stop at `h` seconds, as in the IArgoverse rows of Table II (1, 2, 3 s).
//!
//! The free functions evaluate one array; [`MetricsAccumulator`] takes batches one by one
//! (sums in f64) and ends in a serialisable [`MetricsReport`], so an evaluation streams.
//! Nothing here returns NaN: a horizon longer than `T` or an empty input gives `None`,
//! and non-finite inputs are refused with an error naming the entry.

use serde::{Deserialize, Serialize};
use std::fmt;

use crate::error::{Error, Result};

/// The Argoverse miss threshold on FDE, metres.
pub const DEFAULT_MISS_THRESHOLD_M: f64 = 2.0;

/// The horizons of the paper's tables, seconds (RMSE at 1..5 s; IArgoverse uses 1..3 s).
pub const DEFAULT_HORIZONS_S: [f64; 5] = [1.0, 2.0, 3.0, 4.0, 5.0];

/// Steps in `seconds` at `rate_hz`: `seconds * rate_hz`, which must be a positive whole
/// number (0.5 s at 5 Hz is 2.5 steps: refused rather than rounded).
pub fn horizon_steps(seconds: f64, rate_hz: f64) -> Result<usize> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return Err(Error::Config(format!(
            "rate must be a positive number of Hz, got {rate_hz}"
        )));
    }
    let steps = seconds * rate_hz;
    let whole = steps.round();
    if !(steps.is_finite() && whole >= 1.0 && (steps - whole).abs() <= 1e-9 * whole) {
        return Err(Error::Config(format!(
            "horizon {seconds} s at {rate_hz} Hz is {steps} steps, expected a whole number >= 1"
        )));
    }
    Ok(whole as usize)
}

/// Sums over samples of the errors up to one horizon of `steps` steps. A sample counts
/// at a horizon when its truth is known at the horizon's last step; its other unknown
/// steps are left out of its sums (incomplete futures, [`MetricsAccumulator::add_known`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct HorizonSums {
    /// Σ over samples and known steps 1..=steps of dx² + dy².
    squared: f64,
    /// Σ over samples of dx² + dy² at step `steps`.
    squared_last: f64,
    /// Σ over samples of the mean Euclidean error over the known steps 1..=steps.
    mean_distance: f64,
    /// Σ over samples of the Euclidean error at step `steps`.
    last_distance: f64,
    /// Samples whose error at step `steps` exceeds the miss threshold.
    misses: u64,
    /// Samples counted (known at step `steps`).
    samples: u64,
    /// Known steps of the counted samples within 1..=steps.
    known_steps: u64,
}

impl HorizonSums {
    fn add(&mut self, o: &HorizonSums) {
        self.squared += o.squared;
        self.squared_last += o.squared_last;
        self.mean_distance += o.mean_distance;
        self.last_distance += o.last_distance;
        self.misses += o.misses;
        self.samples += o.samples;
        self.known_steps += o.known_steps;
    }

    /// The metrics, or `None` when no sample is known at the horizon's last step.
    fn finish(&self) -> Option<HorizonMetrics> {
        if self.samples == 0 {
            return None;
        }
        let m = self.samples as f64;
        Some(HorizonMetrics {
            paper_rmse: (self.squared / (self.known_steps as f64 * 2.0)).sqrt(),
            per_step_rmse: (self.squared_last / m).sqrt(),
            ade: self.mean_distance / m,
            fde: self.last_distance / m,
            miss_rate: self.misses as f64 / m,
            samples: self.samples,
            known_steps: self.known_steps,
        })
    }
}

/// Checks the shapes and values of a `[B, T, 2]` pair, and of the mask of known steps
/// `[B, T]` when given (only known steps must be finite); returns B.
fn check_pair(
    prediction: &[f32],
    future: &[f32],
    known: Option<&[u8]>,
    future_len: usize,
) -> Result<usize> {
    if future_len == 0 {
        return Err(Error::Input("future has 0 steps".into()));
    }
    if prediction.len() != future.len() || prediction.len() % (future_len * 2) != 0 {
        return Err(Error::Input(format!(
            "prediction has {} values and future {}, expected both B*T*2 with T = {future_len}",
            prediction.len(),
            future.len()
        )));
    }
    if let Some(k) = known {
        if k.len() * 2 != future.len() {
            return Err(Error::Input(format!(
                "the mask of known future steps has {} values for {} future values, expected B*T",
                k.len(),
                future.len()
            )));
        }
    }
    let is_known = |i: usize| known.is_none_or(|k| k[i / 2] != 0);
    for (name, values) in [("prediction", prediction), ("future", future)] {
        if let Some(i) = (0..values.len()).find(|&i| is_known(i) && !values[i].is_finite()) {
            let t2 = future_len * 2;
            return Err(Error::Input(format!(
                "{name}[{}, {}, {}] = {}, expected a finite number",
                i / t2,
                (i % t2) / 2,
                i % 2,
                values[i]
            )));
        }
    }
    Ok(prediction.len() / (future_len * 2))
}

/// Adds each sample's errors to `sums[h]` for the horizon of `steps[h]` steps (each
/// `1..=T`), over its known steps (`known [B, T]`, every step when `None`). Inputs must
/// have passed [`check_pair`].
fn accumulate(
    prediction: &[f32],
    future: &[f32],
    known: Option<&[u8]>,
    future_len: usize,
    miss_threshold_m: f64,
    steps: &[usize],
    sums: &mut [HorizonSums],
) {
    let t2 = future_len * 2;
    // Per sample prefix sums over the known steps 1..=t: squared[t], distance[t], count[t].
    let mut squared = vec![0.0f64; future_len + 1];
    let mut distance = vec![0.0f64; future_len + 1];
    let mut count = vec![0u64; future_len + 1];
    let mut last_sq = vec![0.0f64; future_len + 1];
    for (b, (p, y)) in prediction
        .chunks_exact(t2)
        .zip(future.chunks_exact(t2))
        .enumerate()
    {
        let mask = known.map(|k| &k[b * future_len..(b + 1) * future_len]);
        for t in 0..future_len {
            let seen = mask.is_none_or(|m| m[t] != 0);
            let sq = if seen {
                let dx = f64::from(p[2 * t]) - f64::from(y[2 * t]);
                let dy = f64::from(p[2 * t + 1]) - f64::from(y[2 * t + 1]);
                dx * dx + dy * dy
            } else {
                0.0
            };
            last_sq[t + 1] = sq;
            squared[t + 1] = squared[t] + sq;
            distance[t + 1] = distance[t] + sq.sqrt();
            count[t + 1] = count[t] + u64::from(seen);
        }
        for (&n, s) in steps.iter().zip(sums.iter_mut()) {
            if mask.is_some_and(|m| m[n - 1] == 0) {
                continue;
            }
            let fde = last_sq[n].sqrt();
            s.squared += squared[n];
            s.squared_last += last_sq[n];
            s.mean_distance += distance[n] / count[n] as f64;
            s.last_distance += fde;
            s.misses += u64::from(fde > miss_threshold_m);
            s.samples += 1;
            s.known_steps += count[n];
        }
    }
}

/// All metrics over the first `steps` steps of one array, or `None` when `steps > T` or
/// there are no samples.
fn evaluate(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    steps: usize,
    miss_threshold_m: f64,
) -> Result<Option<HorizonMetrics>> {
    let b = check_pair(prediction, future, None, future_len)?;
    if b == 0 || steps > future_len {
        return Ok(None);
    }
    let mut sums = [HorizonSums::default()];
    accumulate(
        prediction,
        future,
        None,
        future_len,
        miss_threshold_m,
        &[steps],
        &mut sums,
    );
    Ok(sums[0].finish())
}

fn evaluate_within(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    rate_hz: f64,
    seconds: f64,
    miss_threshold_m: f64,
) -> Result<Option<HorizonMetrics>> {
    let steps = horizon_steps(seconds, rate_hz)?;
    evaluate(prediction, future, future_len, steps, miss_threshold_m)
}

/// Paper RMSE at `seconds` (cumulative, per coordinate), metres.
pub fn paper_rmse(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    rate_hz: f64,
    seconds: f64,
) -> Result<Option<f64>> {
    Ok(evaluate_within(
        prediction,
        future,
        future_len,
        rate_hz,
        seconds,
        DEFAULT_MISS_THRESHOLD_M,
    )?
    .map(|m| m.paper_rmse))
}

/// Per-step RMSE at `seconds` (CS-LSTM convention: Euclidean error at that one step), metres.
pub fn per_step_rmse(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    rate_hz: f64,
    seconds: f64,
) -> Result<Option<f64>> {
    Ok(evaluate_within(
        prediction,
        future,
        future_len,
        rate_hz,
        seconds,
        DEFAULT_MISS_THRESHOLD_M,
    )?
    .map(|m| m.per_step_rmse))
}

/// ADE over all T steps, metres.
pub fn ade(prediction: &[f32], future: &[f32], future_len: usize) -> Result<Option<f64>> {
    Ok(evaluate(
        prediction,
        future,
        future_len,
        future_len,
        DEFAULT_MISS_THRESHOLD_M,
    )?
    .map(|m| m.ade))
}

/// FDE at step T, metres.
pub fn fde(prediction: &[f32], future: &[f32], future_len: usize) -> Result<Option<f64>> {
    Ok(evaluate(
        prediction,
        future,
        future_len,
        future_len,
        DEFAULT_MISS_THRESHOLD_M,
    )?
    .map(|m| m.fde))
}

/// Share of samples whose FDE (at step T) exceeds `threshold_m`.
pub fn miss_rate(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    threshold_m: f64,
) -> Result<Option<f64>> {
    check_threshold(threshold_m)?;
    Ok(evaluate(prediction, future, future_len, future_len, threshold_m)?.map(|m| m.miss_rate))
}

/// ADE over the first `seconds`.
pub fn ade_within(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    rate_hz: f64,
    seconds: f64,
) -> Result<Option<f64>> {
    Ok(evaluate_within(
        prediction,
        future,
        future_len,
        rate_hz,
        seconds,
        DEFAULT_MISS_THRESHOLD_M,
    )?
    .map(|m| m.ade))
}

/// FDE at `seconds` (the error at step `seconds * rate_hz`).
pub fn fde_within(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    rate_hz: f64,
    seconds: f64,
) -> Result<Option<f64>> {
    Ok(evaluate_within(
        prediction,
        future,
        future_len,
        rate_hz,
        seconds,
        DEFAULT_MISS_THRESHOLD_M,
    )?
    .map(|m| m.fde))
}

/// MR at `seconds`: share of samples whose error at step `seconds * rate_hz` exceeds
/// `threshold_m`.
pub fn miss_rate_within(
    prediction: &[f32],
    future: &[f32],
    future_len: usize,
    rate_hz: f64,
    seconds: f64,
    threshold_m: f64,
) -> Result<Option<f64>> {
    check_threshold(threshold_m)?;
    Ok(evaluate_within(
        prediction,
        future,
        future_len,
        rate_hz,
        seconds,
        threshold_m,
    )?
    .map(|m| m.miss_rate))
}

fn check_threshold(threshold_m: f64) -> Result<()> {
    if threshold_m.is_finite() && threshold_m >= 0.0 {
        Ok(())
    } else {
        Err(Error::Config(format!(
            "miss threshold must be >= 0 m, got {threshold_m}"
        )))
    }
}

/// Every metric over the first `steps` steps of the future.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct HorizonMetrics {
    /// Cumulative, per coordinate (the paper's tables), metres.
    pub paper_rmse: f64,
    /// Euclidean error at the last step of the horizon, RMS over samples (CS-LSTM), metres.
    pub per_step_rmse: f64,
    /// Mean Euclidean error over the horizon's steps, metres.
    pub ade: f64,
    /// Euclidean error at the horizon's last step, metres.
    pub fde: f64,
    /// Share of samples with FDE above the miss threshold.
    pub miss_rate: f64,
    /// Samples scored: those whose truth is known at the horizon's last step (all of
    /// them when every future is complete).
    #[serde(default)]
    pub samples: u64,
    /// Known steps of those samples within the horizon (`samples * steps` when every
    /// future is complete), over which ADE and the paper RMSE are taken.
    #[serde(default)]
    pub known_steps: u64,
}

/// The metrics at one horizon; `metrics` is absent when the horizon is longer than the
/// evaluated future, or when no sample's truth is known at its last step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HorizonReport {
    pub seconds: f64,
    pub steps: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metrics: Option<HorizonMetrics>,
}

/// The result of an evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsReport {
    pub samples: u64,
    pub rate_hz: f64,
    pub future_len: usize,
    pub miss_threshold_m: f64,
    /// Over the whole future (T steps): the Argoverse ADE, FDE and MR.
    pub overall: HorizonMetrics,
    /// At each requested horizon, in the order given.
    pub horizons: Vec<HorizonReport>,
}

impl MetricsReport {
    /// The metrics at `seconds`, if that horizon was requested and fits in the future.
    pub fn at(&self, seconds: f64) -> Option<&HorizonMetrics> {
        self.horizons
            .iter()
            .find(|h| (h.seconds - seconds).abs() < 1e-9)
            .and_then(|h| h.metrics.as_ref())
    }
}

/// Streams batches of `[B, T, 2]` predictions and ground truth into f64 sums.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricsAccumulator {
    future_len: usize,
    rate_hz: f64,
    miss_threshold_m: f64,
    /// Requested horizons: seconds and steps.
    horizons: Vec<(f64, usize)>,
    /// Steps of the horizons that fit in T, then T itself (the overall metrics).
    steps: Vec<usize>,
    sums: Vec<HorizonSums>,
    samples: u64,
}

impl MetricsAccumulator {
    /// An empty accumulator for futures of `future_len` steps at `rate_hz`, reporting at
    /// each of `horizons_s` (seconds; each a whole number of steps) and overall.
    pub fn new(
        future_len: usize,
        rate_hz: f64,
        horizons_s: &[f64],
        miss_threshold_m: f64,
    ) -> Result<Self> {
        if future_len == 0 {
            return Err(Error::Config("future has 0 steps".into()));
        }
        check_threshold(miss_threshold_m)?;
        let horizons = horizons_s
            .iter()
            .map(|&s| Ok((s, horizon_steps(s, rate_hz)?)))
            .collect::<Result<Vec<_>>>()?;
        let mut steps: Vec<usize> = horizons
            .iter()
            .map(|h| h.1)
            .filter(|&n| n <= future_len)
            .collect();
        steps.push(future_len);
        Ok(MetricsAccumulator {
            future_len,
            rate_hz,
            miss_threshold_m,
            sums: vec![HorizonSums::default(); steps.len()],
            horizons,
            steps,
            samples: 0,
        })
    }

    /// Horizons 1..5 s and the 2 m miss threshold.
    pub fn with_defaults(future_len: usize, rate_hz: f64) -> Result<Self> {
        Self::new(
            future_len,
            rate_hz,
            &DEFAULT_HORIZONS_S,
            DEFAULT_MISS_THRESHOLD_M,
        )
    }

    /// Adds one batch. On error (shapes, a non-finite value) nothing is added.
    pub fn add(&mut self, prediction: &[f32], future: &[f32]) -> Result<()> {
        self.add_known(prediction, future, None)
    }

    /// Adds one batch whose futures may be incomplete: `known [B, T]` (1 where the truth
    /// is known; every step when `None`). Each horizon scores the samples known at its
    /// last step, over their known steps; what unknown steps hold is never read.
    pub fn add_known(
        &mut self,
        prediction: &[f32],
        future: &[f32],
        known: Option<&[u8]>,
    ) -> Result<()> {
        let b = check_pair(prediction, future, known, self.future_len)?;
        accumulate(
            prediction,
            future,
            known,
            self.future_len,
            self.miss_threshold_m,
            &self.steps,
            &mut self.sums,
        );
        self.samples += b as u64;
        Ok(())
    }

    /// Adds another accumulator's sums (for example from another thread).
    pub fn merge(&mut self, other: &MetricsAccumulator) -> Result<()> {
        if (
            self.future_len,
            self.rate_hz,
            self.miss_threshold_m,
            &self.horizons,
        ) != (
            other.future_len,
            other.rate_hz,
            other.miss_threshold_m,
            &other.horizons,
        ) {
            return Err(Error::Config(
                "cannot merge accumulators of different settings".into(),
            ));
        }
        for (s, o) in self.sums.iter_mut().zip(&other.sums) {
            s.add(o);
        }
        self.samples += other.samples;
        Ok(())
    }

    pub fn samples(&self) -> u64 {
        self.samples
    }

    /// The report; an error when no sample was added (a mean over nothing is undefined).
    pub fn finish(&self) -> Result<MetricsReport> {
        if self.samples == 0 {
            return Err(Error::Input("no samples were evaluated".into()));
        }
        let metrics = |n: usize| {
            let i = self
                .steps
                .iter()
                .position(|&s| s == n)
                .expect("steps of a fitting horizon");
            self.sums[i].finish()
        };
        let Some(overall) = metrics(self.future_len) else {
            return Err(Error::Input(format!(
                "none of the {} samples has its truth known at the last future step (step {})",
                self.samples, self.future_len
            )));
        };
        Ok(MetricsReport {
            samples: self.samples,
            rate_hz: self.rate_hz,
            future_len: self.future_len,
            miss_threshold_m: self.miss_threshold_m,
            overall,
            horizons: self
                .horizons
                .iter()
                .map(|&(seconds, steps)| HorizonReport {
                    seconds,
                    steps,
                    metrics: (steps <= self.future_len).then(|| metrics(steps)).flatten(),
                })
                .collect(),
        })
    }

    /// Whether some sample is known at the last future step ([`Self::finish`] needs one).
    pub fn scored_overall(&self) -> bool {
        self.sums.last().is_some_and(|s| s.samples > 0)
    }
}

/// The paper's missing-rate intervals of the target history.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum MissingBucket {
    #[serde(rename = "(0,30%]")]
    Upto30,
    #[serde(rename = "(30,60%]")]
    Upto60,
    #[serde(rename = "(60,90%]")]
    Upto90,
}

impl MissingBucket {
    pub const ALL: [MissingBucket; 3] = [
        MissingBucket::Upto30,
        MissingBucket::Upto60,
        MissingBucket::Upto90,
    ];

    /// As printed in the paper's tables.
    pub fn label(self) -> &'static str {
        match self {
            MissingBucket::Upto30 => "(0,30%]",
            MissingBucket::Upto60 => "(30,60%]",
            MissingBucket::Upto90 => "(60,90%]",
        }
    }

    /// `(lo, hi)` shares: the bucket is `(lo, hi]`.
    pub fn bounds(self) -> (f64, f64) {
        match self {
            MissingBucket::Upto30 => (0.0, 0.3),
            MissingBucket::Upto60 => (0.3, 0.6),
            MissingBucket::Upto90 => (0.6, 0.9),
        }
    }

    /// The bucket of `hidden` missing steps out of `len`, in exact integer arithmetic
    /// (3 of 10 is in (0,30%]). `None` for a complete history, above 90 %, or `len == 0`.
    pub fn of_hidden(hidden: usize, len: usize) -> Option<MissingBucket> {
        // hidden / len <= tenths / 10  <=>  10 * hidden <= tenths * len
        let within = |tenths: usize| 10 * hidden <= tenths * len;
        if len == 0 || hidden == 0 || !within(9) {
            None
        } else if within(3) {
            Some(MissingBucket::Upto30)
        } else if within(6) {
            Some(MissingBucket::Upto60)
        } else {
            Some(MissingBucket::Upto90)
        }
    }

    /// The bucket of a hidden share in `[0, 1]`. Bounds are inclusive above with a 1e-9
    /// tolerance, so a share computed as 0.30000000000000004 still falls in (0,30%].
    /// `None` for 0 (nothing hidden), above 90 %, or NaN.
    pub fn of_share(share: f64) -> Option<MissingBucket> {
        const TOL: f64 = 1e-9;
        MissingBucket::ALL.into_iter().find(|b| {
            let (lo, hi) = b.bounds();
            share > lo + TOL && share <= hi + TOL
        })
    }
}

impl fmt::Display for MissingBucket {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.label())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: f64, b: f64) {
        assert!((a - b).abs() < 1e-12, "{a} != {b}");
    }

    /// Three samples, T = 3 at 1 Hz, prediction zero; the truth's errors by step:
    /// A 5, 10, 15 m (all known); B 1, ?, 3 m (step 2 unknown, NaN); C 2, 2, ? m.
    /// Worked by hand: at 1 s A, B, C count; at 2 s A and C (B's step 2 is unknown);
    /// at 3 s A and B, B over its known steps 1 and 3.
    #[test]
    fn incomplete_futures_score_the_known_steps() {
        let future = [
            3.0,
            4.0,
            6.0,
            8.0,
            9.0,
            12.0, // A
            0.0,
            1.0,
            f32::NAN,
            f32::NAN,
            0.0,
            3.0, // B
            0.0,
            2.0,
            0.0,
            2.0,
            f32::NAN,
            7.0, // C
        ];
        let known = [1, 1, 1, 1, 0, 1, 1, 1, 0];
        let prediction = [0.0f32; 18];
        let mut acc = MetricsAccumulator::new(3, 1.0, &[1.0, 2.0], 2.5).unwrap();
        acc.add_known(&prediction, &future, Some(&known)).unwrap();
        let r = acc.finish().unwrap();
        let one = r.at(1.0).unwrap();
        close(one.ade, 8.0 / 3.0);
        close(one.fde, 8.0 / 3.0);
        assert_eq!((one.samples, one.known_steps), (3, 3));
        let two = r.at(2.0).unwrap();
        close(two.ade, (7.5 + 2.0) / 2.0);
        close(two.fde, (10.0 + 2.0) / 2.0);
        close(two.miss_rate, 0.5);
        assert_eq!((two.samples, two.known_steps), (2, 4));
        let all = r.overall;
        close(all.ade, (10.0 + 2.0) / 2.0);
        close(all.fde, (15.0 + 3.0) / 2.0);
        close(all.paper_rmse, (360.0f64 / 10.0).sqrt());
        close(all.per_step_rmse, (117.0f64).sqrt());
        assert_eq!((all.samples, all.known_steps), (2, 5));
        // A future complete by its mask scores as one given without a mask.
        let mut masked = MetricsAccumulator::new(3, 1.0, &[1.0, 2.0], 2.5).unwrap();
        let mut plain = masked.clone();
        masked
            .add_known(&prediction[..6], &future[..6], Some(&known[..3]))
            .unwrap();
        plain.add(&prediction[..6], &future[..6]).unwrap();
        assert_eq!(masked.finish().unwrap(), plain.finish().unwrap());
    }

    #[test]
    fn a_future_unknown_at_its_last_step_everywhere_has_no_overall_score() {
        let mut acc = MetricsAccumulator::new(2, 1.0, &[1.0, 2.0], 2.0).unwrap();
        acc.add_known(&[0.0; 4], &[1.0, 0.0, f32::NAN, 0.0], Some(&[1, 0]))
            .unwrap();
        assert!(!acc.scored_overall());
        let err = acc.finish().unwrap_err().to_string();
        assert!(err.contains("last future step"), "{err}");
        // A NaN at a known step is still refused, naming it.
        let err = acc
            .add_known(&[0.0; 4], &[f32::NAN, 0.0, 0.0, 0.0], Some(&[1, 0]))
            .unwrap_err()
            .to_string();
        assert!(err.contains("future[0, 0, 0]"), "{err}");
        // So is a mask of the wrong length.
        assert!(acc.add_known(&[0.0; 4], &[0.0; 4], Some(&[1])).is_err());
    }

    /// Two samples, T = 2, at 1 Hz (so 1 s = 1 step, 2 s = 2 steps); ground truth zero.
    /// Errors (dx, dy):
    ///   sample 0: step 1 (3, 4) -> 5 m, step 2 (0, 0) -> 0 m
    ///   sample 1: step 1 (1, 0) -> 1 m, step 2 (6, 8) -> 10 m
    fn two_samples() -> (Vec<f32>, Vec<f32>) {
        let p = vec![3.0, 4.0, 0.0, 0.0, 1.0, 0.0, 6.0, 8.0];
        (p, vec![0.0; 8])
    }

    #[test]
    fn hand_computed_values() {
        let (p, y) = two_samples();
        // Paper RMSE at 1 s: squares 9 + 16 (s0) + 1 + 0 (s1) = 26 over 2 samples * 1 step
        // * 2 coordinates = 4 values -> sqrt(6.5).
        close(
            paper_rmse(&p, &y, 2, 1.0, 1.0).unwrap().unwrap(),
            6.5f64.sqrt(),
        );
        // At 2 s: 26 + 0 + 36 + 64 = 126 over 8 values -> sqrt(15.75).
        close(
            paper_rmse(&p, &y, 2, 1.0, 2.0).unwrap().unwrap(),
            15.75f64.sqrt(),
        );
        // Per-step RMSE at 1 s: (25 + 1) / 2 = 13 -> sqrt(13); at 2 s: (0 + 100) / 2 = 50.
        close(
            per_step_rmse(&p, &y, 2, 1.0, 1.0).unwrap().unwrap(),
            13f64.sqrt(),
        );
        close(
            per_step_rmse(&p, &y, 2, 1.0, 2.0).unwrap().unwrap(),
            50f64.sqrt(),
        );
        // ADE: ((5 + 0) / 2 + (1 + 10) / 2) / 2 = (2.5 + 5.5) / 2 = 4.
        close(ade(&p, &y, 2).unwrap().unwrap(), 4.0);
        // FDE: (0 + 10) / 2 = 5; MR at 2 m: only sample 1 (10 m) misses -> 0.5.
        close(fde(&p, &y, 2).unwrap().unwrap(), 5.0);
        close(miss_rate(&p, &y, 2, 2.0).unwrap().unwrap(), 0.5);
        // Within 1 s: ADE = FDE = (5 + 1) / 2 = 3; MR: sample 0 (5 m) misses -> 0.5.
        close(ade_within(&p, &y, 2, 1.0, 1.0).unwrap().unwrap(), 3.0);
        close(fde_within(&p, &y, 2, 1.0, 1.0).unwrap().unwrap(), 3.0);
        close(
            miss_rate_within(&p, &y, 2, 1.0, 1.0, 2.0).unwrap().unwrap(),
            0.5,
        );
        // A 5.5 m threshold: nobody misses at 1 s, sample 1 still does at 2 s.
        close(
            miss_rate_within(&p, &y, 2, 1.0, 1.0, 5.5).unwrap().unwrap(),
            0.0,
        );
        close(miss_rate(&p, &y, 2, 5.5).unwrap().unwrap(), 0.5);
    }

    #[test]
    fn errors_are_differences_not_positions() {
        // Same errors as two_samples, shifted by a common offset and with a non-zero truth.
        let (p, _) = two_samples();
        let y: Vec<f32> = (0..8).map(|i| i as f32 - 3.5).collect();
        let p: Vec<f32> = p.iter().zip(&y).map(|(a, b)| a + b).collect();
        let z = vec![0.0; 8];
        let (p0, _) = two_samples();
        for s in [1.0, 2.0] {
            let a = paper_rmse(&p, &y, 2, 1.0, s).unwrap().unwrap();
            let b = paper_rmse(&p0, &z, 2, 1.0, s).unwrap().unwrap();
            assert!((a - b).abs() < 1e-6, "{a} {b}");
        }
    }

    #[test]
    fn steps_follow_the_rate() {
        // T = 10 at 5 Hz; one sample whose error is (t, 0) at step t = 1..10.
        let p: Vec<f32> = (1..=10).flat_map(|t| [t as f32, 0.0]).collect();
        let y = vec![0.0; 20];
        // 1 s = 5 steps: squares 1+4+9+16+25 = 55 over 5 steps * 2 coordinates -> sqrt(5.5).
        close(
            paper_rmse(&p, &y, 10, 5.0, 1.0).unwrap().unwrap(),
            5.5f64.sqrt(),
        );
        // Per-step at 1 s: error at step 5 is 5 m.
        close(per_step_rmse(&p, &y, 10, 5.0, 1.0).unwrap().unwrap(), 5.0);
        // 2 s = 10 steps: sum of squares 1..10 = 385 over 20 values -> sqrt(19.25).
        close(
            paper_rmse(&p, &y, 10, 5.0, 2.0).unwrap().unwrap(),
            19.25f64.sqrt(),
        );
        // ADE within 1 s: (1+2+3+4+5)/5 = 3; FDE at 1 s = 5; ADE overall (1..10)/10 = 5.5.
        close(ade_within(&p, &y, 10, 5.0, 1.0).unwrap().unwrap(), 3.0);
        close(fde_within(&p, &y, 10, 5.0, 1.0).unwrap().unwrap(), 5.0);
        close(ade(&p, &y, 10).unwrap().unwrap(), 5.5);
        // 3 s = 15 steps > T: absent, not NaN.
        assert_eq!(paper_rmse(&p, &y, 10, 5.0, 3.0).unwrap(), None);
        assert_eq!(ade_within(&p, &y, 10, 5.0, 3.0).unwrap(), None);
    }

    #[test]
    fn bad_inputs_are_refused() {
        let (p, y) = two_samples();
        assert!(paper_rmse(&p, &y[..6], 2, 1.0, 1.0).is_err());
        assert!(paper_rmse(&p, &y, 3, 1.0, 1.0).is_err());
        // 0.5 s at 5 Hz is 2.5 steps.
        let e = paper_rmse(&p, &y, 2, 5.0, 0.5).unwrap_err().to_string();
        assert!(e.contains("2.5 steps"), "{e}");
        assert!(horizon_steps(1.0, 0.0).is_err());
        assert!(horizon_steps(0.0, 5.0).is_err());
        assert_eq!(horizon_steps(3.0, 10.0).unwrap(), 30);
        assert_eq!(horizon_steps(0.2, 5.0).unwrap(), 1);
        let mut q = p.clone();
        q[5] = f32::NAN;
        let e = ade(&q, &y, 2).unwrap_err().to_string();
        assert!(e.contains("prediction[1, 0, 1] = NaN"), "{e}");
        assert!(miss_rate(&p, &y, 2, f64::NAN).is_err());
        // No samples: absent.
        assert_eq!(ade(&[], &[], 2).unwrap(), None);
    }

    #[test]
    fn accumulator_streams_like_one_batch() {
        let (p, y) = two_samples();
        let mut acc = MetricsAccumulator::new(2, 1.0, &[1.0, 2.0, 3.0], 2.0).unwrap();
        acc.add(&p[..4], &y[..4]).unwrap();
        acc.add(&[], &[]).unwrap();
        acc.add(&p[4..], &y[4..]).unwrap();
        let r = acc.finish().unwrap();
        assert_eq!(r.samples, 2);
        let one = r.at(1.0).unwrap();
        close(one.paper_rmse, 6.5f64.sqrt());
        close(one.per_step_rmse, 13f64.sqrt());
        close(one.ade, 3.0);
        close(one.fde, 3.0);
        close(one.miss_rate, 0.5);
        let two = r.at(2.0).unwrap();
        close(two.paper_rmse, 15.75f64.sqrt());
        assert_eq!(*two, r.overall);
        close(r.overall.ade, 4.0);
        close(r.overall.fde, 5.0);
        // 3 s does not fit in T = 2: reported, without metrics.
        assert_eq!(
            r.horizons[2],
            HorizonReport {
                seconds: 3.0,
                steps: 3,
                metrics: None
            }
        );
        assert!(r.at(3.0).is_none());

        let json = serde_json::to_string(&r).unwrap();
        assert!(!json.contains("NaN") && !json.contains("null"), "{json}");
        assert!(json.contains(r#"{"seconds":3.0,"steps":3}"#), "{json}");
        let back: MetricsReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back, r);

        // Merging two halves gives the same sums as feeding both.
        let mut a = MetricsAccumulator::new(2, 1.0, &[1.0, 2.0, 3.0], 2.0).unwrap();
        let mut b = a.clone();
        a.add(&p[..4], &y[..4]).unwrap();
        b.add(&p[4..], &y[4..]).unwrap();
        a.merge(&b).unwrap();
        assert_eq!(a.finish().unwrap(), r);
        let other = MetricsAccumulator::new(2, 1.0, &[1.0], 2.0).unwrap();
        assert!(a.merge(&other).is_err());
    }

    #[test]
    fn accumulator_refuses_bad_batches_without_changing() {
        let (p, y) = two_samples();
        let mut acc = MetricsAccumulator::with_defaults(2, 1.0).unwrap();
        let e = acc.finish().unwrap_err().to_string();
        assert!(e.contains("no samples"), "{e}");
        let mut q = p.clone();
        q[7] = f32::INFINITY;
        assert!(acc.add(&q, &y).is_err());
        assert!(acc.add(&p[..6], &y[..6]).is_err());
        assert_eq!(acc.samples(), 0);
        assert!(MetricsAccumulator::new(0, 5.0, &[1.0], 2.0).is_err());
        assert!(MetricsAccumulator::new(25, 5.0, &[0.5], 2.0).is_err());
    }

    #[test]
    fn default_horizons_at_the_presets() {
        // highD: T = 25 at 5 Hz -> 1..5 s are 5, 10, ..., 25 steps, all present.
        let p = vec![1.0f32; 25 * 2];
        let y = vec![0.0f32; 25 * 2];
        let mut acc = MetricsAccumulator::with_defaults(25, 5.0).unwrap();
        acc.add(&p, &y).unwrap();
        let r = acc.finish().unwrap();
        let steps: Vec<usize> = r.horizons.iter().map(|h| h.steps).collect();
        assert_eq!(steps, [5, 10, 15, 20, 25]);
        // Constant error (1, 1): every RMSE is 1 per coordinate, sqrt(2) Euclidean.
        for h in &r.horizons {
            let m = h.metrics.unwrap();
            close(m.paper_rmse, 1.0);
            close(m.per_step_rmse, 2f64.sqrt());
        }
        // Argoverse: T = 30 at 10 Hz -> 4 s and 5 s are absent.
        let mut acc = MetricsAccumulator::with_defaults(30, 10.0).unwrap();
        acc.add(&vec![0.0; 60], &vec![0.0; 60]).unwrap();
        let r = acc.finish().unwrap();
        let present: Vec<bool> = r.horizons.iter().map(|h| h.metrics.is_some()).collect();
        assert_eq!(present, [true, true, true, false, false]);
        close(r.overall.miss_rate, 0.0);
    }

    #[test]
    fn buckets() {
        use MissingBucket::*;
        let l = 10;
        let got: Vec<_> = (0..=l).map(|k| MissingBucket::of_hidden(k, l)).collect();
        let want = [
            None,
            Some(Upto30),
            Some(Upto30),
            Some(Upto30),
            Some(Upto60),
            Some(Upto60),
            Some(Upto60),
            Some(Upto90),
            Some(Upto90),
            Some(Upto90),
            None,
        ];
        assert_eq!(got, want);
        // L = 15: 4/15 = 26.7 % and 5/15 = 33.3 %; 13/15 = 86.7 %, 14/15 = 93.3 %.
        assert_eq!(MissingBucket::of_hidden(4, 15), Some(Upto30));
        assert_eq!(MissingBucket::of_hidden(5, 15), Some(Upto60));
        assert_eq!(MissingBucket::of_hidden(13, 15), Some(Upto90));
        assert_eq!(MissingBucket::of_hidden(14, 15), None);
        assert_eq!(MissingBucket::of_hidden(0, 0), None);
        // Shares agree with counts, including the edges and a rounded 0.1 + 0.2.
        for len in 1..=40 {
            for k in 0..=len {
                let share = k as f64 / len as f64;
                assert_eq!(
                    MissingBucket::of_share(share),
                    MissingBucket::of_hidden(k, len),
                    "{k}/{len}"
                );
            }
        }
        assert_eq!(MissingBucket::of_share(0.1 + 0.2), Some(Upto30));
        assert_eq!(MissingBucket::of_share(f64::NAN), None);
        assert_eq!(Upto60.to_string(), "(30,60%]");
        assert_eq!(serde_json::to_string(&Upto90).unwrap(), r#""(60,90%]""#);
    }

    fn random_pair() -> impl Strategy<Value = (usize, Vec<f32>, Vec<f32>, usize)> {
        (0usize..6, 1usize..31).prop_flat_map(|(b, t)| {
            (
                Just(t),
                prop::collection::vec(-1e3f32..1e3, b * t * 2),
                prop::collection::vec(-1e3f32..1e3, b * t * 2),
                0..=b,
            )
        })
    }

    proptest! {
        #[test]
        fn reports_are_finite_and_consistent((t, p, y, split) in random_pair()) {
            let rate = 10.0;
            let horizons = [0.1, 1.0, 2.0, 3.0];
            let mut acc = MetricsAccumulator::new(t, rate, &horizons, 2.0).unwrap();
            let cut = split * t * 2;
            acc.add(&p[..cut], &y[..cut]).unwrap();
            acc.add(&p[cut..], &y[cut..]).unwrap();
            let Ok(r) = acc.finish() else {
                prop_assert!(p.is_empty());
                return Ok(());
            };
            let mut all = vec![r.overall];
            all.extend(r.horizons.iter().filter_map(|h| h.metrics));
            for m in all {
                for v in [m.paper_rmse, m.per_step_rmse, m.ade, m.fde, m.miss_rate] {
                    prop_assert!(v.is_finite() && v >= 0.0, "{:?}", m);
                }
                prop_assert!(m.miss_rate <= 1.0);
                // RMS >= mean (Jensen): sqrt(2) * per-coordinate RMSE >= ADE, and the
                // per-step RMSE >= FDE.
                prop_assert!(2f64.sqrt() * m.paper_rmse >= m.ade * (1.0 - 1e-12), "{:?}", m);
                prop_assert!(m.per_step_rmse >= m.fde * (1.0 - 1e-12), "{:?}", m);
            }
            for h in &r.horizons {
                prop_assert_eq!(h.metrics.is_some(), h.steps <= t);
            }
            // Two batches give what one does, and the free functions agree.
            let mut one = MetricsAccumulator::new(t, rate, &horizons, 2.0).unwrap();
            one.add(&p, &y).unwrap();
            let o = one.finish().unwrap();
            prop_assert!((o.overall.paper_rmse - r.overall.paper_rmse).abs() <= 1e-9 * (1.0 + o.overall.paper_rmse));
            prop_assert!((o.overall.ade - r.overall.ade).abs() <= 1e-9 * (1.0 + o.overall.ade));
            prop_assert_eq!(ade(&p, &y, t).unwrap(), Some(o.overall.ade));
            prop_assert_eq!(paper_rmse(&p, &y, t, rate, 1.0).unwrap(), o.at(1.0).map(|m| m.paper_rmse));
        }
    }
}
