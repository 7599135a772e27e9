//! Resampling tracks to the preset's rate, from any input rate, tolerant of jitter.
//!
//! The output grid is `t_k = anchor + k * dt` (dt = 1 / preset rate; the anchor is the
//! dataset's prediction time when it has one, else the recording's first timestamp).
//! Let `p` be the log's frame period: the format's nominal one (highD 1/frameRate,
//! NGSIM and INTERACTION 0.1 s) or else the median interval between consecutive samples
//! of the same track, pooled over the recording (so jittered and irregular logs such as
//! Argoverse's get their real period). Then, for a track and a grid time `t_k`:
//!
//! 1. a sample within 1 us of `t_k` is used as it is;
//! 2. else, if the samples just before and after `t_k` are at most `max_gap` apart
//!    (default `1.5 p`: consecutive frames, not across a dropped one), the position is
//!    interpolated linearly between them;
//! 3. else the nearer of the two is used if it lies within `tolerance` of `t_k`
//!    (default `min(dt/4, p/2)`: a track's first or last sample slightly off the grid);
//! 4. else the step is missing (`observed = 0`): a gap, a late start, an occlusion.
//!
//! Lane ids come from the nearer sample. Nothing is ever extrapolated beyond
//! `tolerance`, and interpolation never bridges a gap longer than `max_gap`.

use super::{Recording, Track, NO_LANE};

/// Times closer than this (seconds) are the same instant.
pub const SAME_TIME: f64 = 1e-6;

/// Longest track span the builder resamples, in grid steps (one track's arrays).
pub const MAX_STEPS: i64 = 2_000_000;

/// Largest grid index (in absolute value) the builder works with (2^50 steps: 3.5
/// million years at 10 Hz); times further from the anchor are refused.
pub const MAX_INDEX: f64 = 1_125_899_906_842_624.0;

/// `t_k = anchor + k * dt`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub anchor: f64,
    pub dt: f64,
}

impl Grid {
    pub fn time(&self, k: i64) -> f64 {
        self.anchor + k as f64 * self.dt
    }
}

/// How samples map to grid steps (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rule {
    pub tolerance: f64,
    pub max_gap: f64,
}

/// The log's frame period: nominal, or the pooled median sample interval.
pub fn frame_period(rec: &Recording) -> Option<f64> {
    if let Some(p) = rec.frame_period.filter(|p| p.is_finite() && *p > 0.0) {
        return Some(p);
    }
    median_step(rec)
}

/// How many grid steps the median sample interval may span, or what fraction of one,
/// before the times are taken to be in another unit (10 s or 2 ms at 5 Hz; a
/// millisecond clock read as seconds makes a 10 Hz log's 0.1 s steps 100 s).
pub const MAX_STEP_RATIO: f64 = 50.0;
pub const MIN_STEP_RATIO: f64 = 0.01;

/// Refuses times that cannot be meant: a median interval between samples implausible
/// for a grid of step `dt` (see [`MAX_STEP_RATIO`]), or times (the median of the tracks'
/// first and last) so large that f64 does not resolve a hundredth of that interval (a
/// clock offset by 1e15 s would put two steps at the same time). The message names where the times came from and the unit flag.
pub fn check_time_units(rec: &Recording, dt: f64) -> Result<(), String> {
    if rec.time_span().is_none() {
        return Ok(());
    }
    let source = rec.time_source.as_deref().unwrap_or("the log's times");
    let step = median_step(rec);
    if let Some(p) = step {
        if p > MAX_STEP_RATIO * dt || p < MIN_STEP_RATIO * dt {
            return Err(format!(
                "its samples are a median {p} s apart ({source}), implausible for the \
                 preset's {dt} s step: are the times in another unit? Give it with \
                 --time-unit s|ms|us|ns (Python: time_unit=)"
            ));
        }
    }
    // The typical time (a stray far sample is the resampler's to refuse, by track).
    let mut ends: Vec<f64> = rec
        .tracks
        .iter()
        .flat_map(|t| [t.t.first(), t.t.last()])
        .flatten()
        .map(|t| t.abs())
        .collect();
    let mid = ends.len() / 2;
    let (_, &mut magnitude, _) = ends.select_nth_unstable_by(mid, f64::total_cmp);
    let step = step.unwrap_or(dt);
    if magnitude * f64::EPSILON > step / 100.0 {
        return Err(format!(
            "its times are around {magnitude:e} s ({source}), where f64 resolves only \
             {:e} s, too coarse for samples {step} s apart: are the times in another unit \
             (--time-unit s|ms|us|ns, Python: time_unit=)? Otherwise subtract an offset \
             from them",
            magnitude * f64::EPSILON
        ));
    }
    Ok(())
}

/// The median interval between consecutive samples of a track, pooled over the
/// recording (intervals under [`SAME_TIME`] left out).
fn median_step(rec: &Recording) -> Option<f64> {
    let mut d: Vec<f64> = rec
        .tracks
        .iter()
        .flat_map(|t| t.t.windows(2).map(|w| w[1] - w[0]))
        .filter(|d| *d > SAME_TIME)
        .collect();
    if d.is_empty() {
        return None;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, f64::total_cmp);
    Some(*m)
}

impl Rule {
    /// The default rule for a recording resampled at step `dt`, with overrides.
    pub fn for_recording(
        rec: &Recording,
        dt: f64,
        tolerance: Option<f64>,
        max_gap: Option<f64>,
    ) -> Rule {
        let p = frame_period(rec).unwrap_or(dt);
        Rule {
            tolerance: tolerance.unwrap_or((0.25 * dt).min(0.5 * p)),
            max_gap: max_gap.unwrap_or(1.5 * p),
        }
    }
}

/// A track on the grid: steps `first .. first + len`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Resampled {
    pub first: i64,
    pub observed: Vec<bool>,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub lane: Vec<i32>,
}

impl Resampled {
    /// One past the last step.
    pub fn end(&self) -> i64 {
        self.first + self.observed.len() as i64
    }

    fn idx(&self, k: i64) -> Option<usize> {
        (k >= self.first && k < self.end()).then(|| (k - self.first) as usize)
    }

    pub fn is_observed(&self, k: i64) -> bool {
        self.idx(k).is_some_and(|i| self.observed[i])
    }

    /// Position at step `k` when observed.
    pub fn at(&self, k: i64) -> Option<[f64; 2]> {
        self.idx(k)
            .filter(|&i| self.observed[i])
            .map(|i| [self.x[i], self.y[i]])
    }

    pub fn lane_at(&self, k: i64) -> i32 {
        self.idx(k).map_or(NO_LANE, |i| self.lane[i])
    }

    /// The last observed step in `lo..=hi`.
    pub fn last_observed_in(&self, lo: i64, hi: i64) -> Option<i64> {
        let hi = hi.min(self.end() - 1);
        let lo = lo.max(self.first);
        (lo..=hi).rev().find(|&k| self.is_observed(k))
    }

    pub fn count_observed_in(&self, lo: i64, hi: i64) -> usize {
        (lo.max(self.first)..=hi.min(self.end() - 1))
            .filter(|&k| self.is_observed(k))
            .count()
    }
}

/// Resamples one track; `Err` carries the span in steps when it exceeds [`MAX_STEPS`]
/// (`i64::MAX` when its times lie more than [`MAX_INDEX`] steps from the anchor).
pub fn resample(track: &Track, grid: Grid, rule: Rule) -> Result<Resampled, i64> {
    let (Some(&t0), Some(&t1)) = (track.t.first(), track.t.last()) else {
        return Ok(Resampled::default());
    };
    let reach = rule.tolerance.max(SAME_TIME);
    let lo = ((t0 - reach - grid.anchor) / grid.dt).ceil();
    let hi = ((t1 + reach - grid.anchor) / grid.dt).floor();
    // Grid indices stay far from i64's ends, so index arithmetic cannot overflow.
    if !(lo.is_finite() && hi.is_finite()) || lo.abs() > MAX_INDEX || hi.abs() > MAX_INDEX {
        return Err(i64::MAX);
    }
    if hi - lo > MAX_STEPS as f64 {
        return Err((hi - lo) as i64);
    }
    let (lo, hi) = (lo as i64, hi as i64);
    let n = (hi - lo + 1).max(0) as usize;
    let mut out = Resampled {
        first: lo,
        observed: vec![false; n],
        x: vec![0.0; n],
        y: vec![0.0; n],
        lane: vec![NO_LANE; n],
    };
    let has_lane = track.lane.len() == track.t.len();
    let lane = |i: usize| if has_lane { track.lane[i] } else { NO_LANE };
    let ts = &track.t;
    let mut j = 0usize; // first sample with t >= t_k
    for i in 0..n {
        let t = grid.time(lo + i as i64);
        while j < ts.len() && ts[j] < t - SAME_TIME {
            j += 1;
        }
        // Exact hit.
        if j < ts.len() && (ts[j] - t).abs() <= SAME_TIME {
            out.observed[i] = true;
            out.x[i] = track.x[j];
            out.y[i] = track.y[j];
            out.lane[i] = lane(j);
            continue;
        }
        let before = j.checked_sub(1);
        let after = (j < ts.len()).then_some(j);
        if let (Some(a), Some(b)) = (before, after) {
            let span = ts[b] - ts[a];
            if span <= rule.max_gap + SAME_TIME && span > 0.0 {
                let w = (t - ts[a]) / span;
                out.observed[i] = true;
                out.x[i] = track.x[a] + w * (track.x[b] - track.x[a]);
                out.y[i] = track.y[a] + w * (track.y[b] - track.y[a]);
                out.lane[i] = if w < 0.5 { lane(a) } else { lane(b) };
                continue;
            }
        }
        let near = [before, after]
            .into_iter()
            .flatten()
            .min_by(|&a, &b| (ts[a] - t).abs().total_cmp(&(ts[b] - t).abs()));
        if let Some(s) = near.filter(|&s| (ts[s] - t).abs() <= rule.tolerance) {
            out.observed[i] = true;
            out.x[i] = track.x[s];
            out.y[i] = track.y[s];
            out.lane[i] = lane(s);
        }
    }
    Ok(out)
}

/// The position at time `t` interpolated between the raw samples around it, whatever
/// the gap, when `t` lies within the track's span; up to `reach` seconds beyond either end
/// it is extrapolated linearly from the two end samples (held, for a single sample).
/// Used only to complete the future of a dataset's own target; the filled steps are
/// counted.
pub fn interpolate_at(track: &Track, t: f64, reach: f64) -> Option<[f64; 2]> {
    let ts = &track.t;
    let n = ts.len();
    let (&first, &last) = (ts.first()?, ts.last()?);
    if t < first - reach - SAME_TIME || t > last + reach + SAME_TIME {
        return None;
    }
    let lerp = |a: usize, b: usize| {
        let w = (t - ts[a]) / (ts[b] - ts[a]);
        [
            track.x[a] + w * (track.x[b] - track.x[a]),
            track.y[a] + w * (track.y[b] - track.y[a]),
        ]
    };
    if n == 1 {
        return Some([track.x[0], track.y[0]]);
    }
    let j = ts.partition_point(|&s| s < t);
    Some(if j == 0 {
        lerp(0, 1)
    } else if j == n {
        lerp(n - 2, n - 1)
    } else {
        lerp(j - 1, j)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::IDENTITY;

    fn track(t: &[f64]) -> Track {
        Track {
            id: "a".into(),
            kind: String::new(),
            target: false,
            direction: 0,
            axes: IDENTITY,
            size: None,
            t: t.to_vec(),
            x: t.iter().map(|v| v * 10.0).collect(),
            y: vec![0.0; t.len()],
            lane: vec![],
        }
    }

    #[test]
    fn downsamples_exactly_and_marks_gaps() {
        // 25 Hz with frames 10..=14 missing, resampled to 5 Hz.
        let t: Vec<f64> = (0..40)
            .filter(|f| !(10..15).contains(f))
            .map(|f| f as f64 / 25.0)
            .collect();
        let tr = track(&t);
        let grid = Grid {
            anchor: 0.0,
            dt: 0.2,
        };
        let rule = Rule {
            tolerance: 0.02,
            max_gap: 0.06,
        };
        let r = resample(&tr, grid, rule).unwrap();
        assert_eq!(r.first, 0);
        // grid steps 0..=7 are frames 0,5,10,15,...; frame 10 is missing.
        assert_eq!(
            r.observed,
            vec![true, true, false, true, true, true, true, true]
        );
        assert!((r.x[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn jitter_is_interpolated_and_gaps_are_not_bridged() {
        let tr = track(&[0.0, 0.103, 0.198, 0.5, 0.61]);
        let grid = Grid {
            anchor: 0.0,
            dt: 0.1,
        };
        let rule = Rule {
            tolerance: 0.025,
            max_gap: 0.15,
        };
        let r = resample(&tr, grid, rule).unwrap();
        assert_eq!(r.first, 0);
        assert_eq!(r.observed, vec![true, true, true, false, false, true, true]);
        // step 1 (0.1 s) interpolated between 0.0 and 0.103
        assert!((r.x[1] - 1.0).abs() < 1e-9);
        // step 2 (0.2 s) lies after the sample at 0.198 by 0.002: beyond it is a 0.302 gap,
        // so the nearer sample within tolerance is used.
        assert!((r.x[2] - 1.98).abs() < 1e-9);
    }
}
