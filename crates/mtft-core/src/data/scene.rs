//! The scene builder: recordings in, scenes (and [`Batch`]es) out.
//!
//! For each recording:
//! 1. Every track is resampled to the preset's rate ([`super::resample`]).
//! 2. Prediction times: the dataset's own (Argoverse: the 20th timestamp, one scene
//!    per sequence), or else every `stride` grid steps from the first step that has L
//!    steps of history behind it to the last that has T steps of future after it.
//! 3. Targets at each prediction time ([`TargetRule`]):
//!    * `dataset`: the log's own target (Argoverse AGENT, MCAP/CSV `target`). It needs
//!      one observed history step; a future step without an observation near it is
//!      interpolated between the raw samples around it, or extrapolated linearly up to
//!      one step past the track's end (Argoverse's last frame is often a few ms short of
//!      3 s after the prediction time); those steps are counted in `mtft.future_filled`.
//!      A future further beyond the track's end drops the scene.
//!    * `all`: every track observed at the prediction time, observed at all T future
//!      steps, and observed at `min_history` history steps or more (default L: complete).
//!    * `ids`: the listed ids, with the `dataset` rule's requirements.
//!    * `incomplete` (IArgoverse, the paper's Datasets section): see below.
//!    * `challenging`: the `incomplete` rule without its tests 1 and 3 (below): any
//!      track, gaps or not, whose future is complete and does something hard. A model
//!      for real gaps can learn from these with hiding, where the gaps are few.
//!    * `auto` (default): `incomplete` with the `iargoverse` preset; else `dataset` when
//!      the recording has a dataset target, else `all`.
//! 4. Frame: positions relative to the target's last observed history position (the
//!    position at the prediction time when observed), in metres, in the target's scene
//!    axes ([`super::Track::axes`]: identity except for highD). Mapping back:
//!    `log = origin + A * scene`, with origin and A kept per scene (`mtft.scene_frames`).
//! 5. Neighbours: the other tracks with at least one observed step in the history
//!    window; each is placed by its last observed position in the window, expressed in
//!    the target's scene frame as `(d0, d1)`. Then ([`NeighbourRule`]):
//!    * `lanes` (default for highway presets): same driving direction when both are
//!      known; `|d1|` (longitudinal) at most `longitudinal_range` (default 27.432 m =
//!      90 ft, the CS-LSTM grid); same or adjacent lane (`|lane - target lane| <= 1`) when
//!      both lane ids are known, else `|d0|` (lateral) at most 1.5 lane widths.
//!      Nearest `|d1|` first (ties: `|d0|`, then track order).
//!    * `radius` (default for urban presets): Euclidean distance at most `radius`
//!      (default 30 m), nearest first (ties: track order).
//!    * At most `max_neighbours` (K, default 12) are kept.
//!
//! Missing history steps are `observed = 0` with position (0, 0).
//!
//! # The `incomplete` target rule (IArgoverse)
//!
//! Real gaps only (nothing is hidden at random): a track is a target at a prediction
//! time `k0` (Argoverse: the 20th timestamp) when, checked in this order (the first
//! failed test is the track's rejection reason, counted in [`SelectionStats`]):
//! 1. `not_others`: it is an OTHERS track, i.e. not the dataset's target (Argoverse
//!    AGENT) and its object type is not `AGENT`, `AV` or `EGO` (case-insensitive; any
//!    log with an object type works the same way, an empty type counts as OTHERS);
//! 2. `history_empty`: it is observed at one or more of the L history steps
//!    `k0-L+1 ..= k0` (on the resampled grid, [`super::resample`]);
//! 3. `history_complete`: it misses one or more of them (missing share strictly
//!    between 0 and 100 %);
//! 4. `future_incomplete`: it is observed at all T future steps `k0+1 ..= k0+T` (the
//!    label; nothing is filled or extrapolated beyond the resampling tolerance);
//! 5. `not_challenging`: within the T future steps its lateral displacement exceeds
//!    `min_lateral_m` (default 5 m) or its longitudinal speed changes by more than
//!    `min_speed_change_kmh` (default 20 km/h); both tests are strict (`>`).
//!
//! Heading, lateral and longitudinal: let `a` be the last observed history step
//! (position `p_a`, the scene origin) and `b` the earliest observed step in
//! `a-5 ..= a-1` within the history window (a 0.5 s baseline at 10 Hz), or, when none
//! is observed there, the latest observed history step before `a`. The heading `h` is
//! the unit vector of `p_a - p_b` and the speed at the prediction time is
//! `v0 = |p_a - p_b| / ((a - b) dt)`. The heading is *undefined* when there is no such
//! `b` (a single observed history step: `v0` is unknown too) or `v0` is below
//! [`HEADING_MIN_SPEED`] (1 m/s: a stationary vehicle, whose displacement is position
//! noise). With `f_0 .. f_{T-1}` the future positions and `w = min(5, T-1)` steps:
//! * lateral displacement `= max_j |h x (f_j - p_a)|` (distance from the line through
//!   `p_a` along `h`); it is 0 (never challenging) when the heading is undefined;
//! * longitudinal speeds `v_j = (f_{j+w} - f_j) . h / (w dt)`, `j = 0 ..= T-1-w`
//!   (0.5 s windows, so that position noise is not read as speed); with an undefined
//!   heading `v_j = |f_{j+w} - f_j| / (w dt)` (speed magnitudes: a vehicle that starts
//!   from standstill changes its speed by the speed it reaches);
//! * speed change `= max_j |v_j - v0|`, in km/h (`x 3.6`); when `v0` is unknown (a
//!   single observed history step), `max_j v_j - min_j v_j` (the change within the
//!   future only: a vehicle first seen at the prediction time is not taken as starting
//!   from standstill).
//!
//! The `challenging` rule counts its rejections the same way, under tests 2, 4 and 5.
//!
//! The selected targets' numbers of missing history steps are counted in
//! [`SelectionStats::missing_steps`] (`mtft prepare` prints them as a histogram of
//! missing shares in 10 % bins).

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::str::FromStr;

use serde::Serialize;

use super::resample::{self, Grid, Rule};
use super::{DataError, DataResult, Recording, NO_LANE};
use crate::batch::{Batch, PRESET_KEY};
use crate::config::{Config, Preset, MAX_LEN};

/// Metadata keys written by [`to_batch`] (all JSON unless noted; arrays have one entry
/// per scene, in scene order).
pub mod keys {
    /// Preset name (plain text).
    pub use crate::batch::PRESET_KEY as PRESET;
    /// Array of the source files of this batch (paths as given).
    pub const SOURCES: &str = "mtft.sources";
    /// Per scene: index into `mtft.sources` of its recording's first file.
    pub const SCENE_SOURCES: &str = "mtft.scene_sources";
    /// Per scene: recording name (file stem, `file#location`, ...).
    pub const RECORDINGS: &str = "mtft.recordings";
    /// Per scene: the target's track id (text).
    pub const TARGET_IDS: &str = "mtft.target_ids";
    /// Per scene: the track ids of all its rows, target first.
    pub const ROW_IDS: &str = "mtft.row_ids";
    /// Per scene: prediction time in seconds on the log's clock (the last history step).
    pub const PREDICTION_TIMES: &str = "mtft.prediction_times";
    /// Per scene: `[x0, y0, a00, a01, a10, a11]`: `log = (x0, y0) + A * scene`.
    pub const SCENE_FRAMES: &str = "mtft.scene_frames";
    /// Per scene: future steps of the target filled by interpolation (dataset targets).
    pub const FUTURE_FILLED: &str = "mtft.future_filled";
    /// Split name (plain text: train, val, test or all).
    pub const SPLIT: &str = "mtft.split";
    /// Grid rate in Hz (plain text).
    pub const RATE_HZ: &str = "mtft.rate_hz";
    /// The builder options (JSON object).
    pub const BUILDER: &str = "mtft.builder";
}

/// Which tracks are targets.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum TargetRule {
    #[default]
    Auto,
    Dataset,
    All,
    /// OTHERS tracks with real history gaps, a complete future and a challenging motion
    /// (IArgoverse; see the module doc).
    Incomplete,
    /// Every track with a complete future and a challenging motion, whatever its history
    /// and type: the `incomplete` rule without its tests 1 and 3. Hard cases to train on
    /// with hiding, real gaps included (see the module doc).
    Challenging,
    Ids(BTreeSet<String>),
}

/// The rule names `--targets` takes (aliases after the first five).
const TARGET_RULES: [&str; 7] = [
    "auto",
    "dataset",
    "all",
    "incomplete",
    "challenging",
    "agent",
    "iargoverse",
];

impl FromStr for TargetRule {
    type Err = String;
    /// A rule, `auto`, `dataset` (also `agent`), `all`, `incomplete` (also
    /// `iargoverse`), `challenging`, or track ids: `ids:7,12,...`, which is the way for any id, or,
    /// without the prefix, a comma list (`7,12`) or one number (`7`). Any other bare word
    /// is a mistyped rule, not an id: an error that names the closest rule.
    fn from_str(s: &str) -> Result<Self, String> {
        let word = s.trim();
        match word.to_ascii_lowercase().as_str() {
            "auto" => return Ok(TargetRule::Auto),
            "dataset" | "agent" => return Ok(TargetRule::Dataset),
            "all" => return Ok(TargetRule::All),
            "incomplete" | "iargoverse" => return Ok(TargetRule::Incomplete),
            "challenging" => return Ok(TargetRule::Challenging),
            _ => {}
        }
        let expected = "expected auto, dataset, all, incomplete, challenging, or track ids as ids:ID,ID,... \
                        (without `ids:`, a comma list or a single number)";
        let prefixed = word
            .get(..4)
            .filter(|p| p.eq_ignore_ascii_case("ids:"))
            .map(|_| &word[4..]);
        let list = match prefixed {
            Some(rest) => rest,
            None if word.contains(',')
                || (!word.is_empty() && word.bytes().all(|b| b.is_ascii_digit())) =>
            {
                word
            }
            None => {
                let lower = word.to_ascii_lowercase();
                let closest = TARGET_RULES
                    .iter()
                    .map(|r| (edit_distance(&lower, r), *r))
                    .min()
                    .filter(|(d, r)| *d <= (r.len() / 3).max(2));
                let hint = closest
                    .map(|(_, r)| format!(" (did you mean `{r}`?)"))
                    .unwrap_or_default();
                return Err(format!(
                    "targets `{s}` is not a rule{hint}: {expected}; a track id named like a word is ids:{word}"
                ));
            }
        };
        let ids: BTreeSet<String> = list
            .split(',')
            .map(str::trim)
            .filter(|x| !x.is_empty())
            .map(str::to_string)
            .collect();
        if ids.is_empty() {
            return Err(format!("targets `{s}`: no id given: {expected}"));
        }
        Ok(TargetRule::Ids(ids))
    }
}

/// Edits (insertions, deletions, substitutions, swaps of neighbours) from `a` to `b`.
fn edit_distance(a: &str, b: &str) -> usize {
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    // Three rows of the table: two back (for swaps), the last, the current.
    let mut two: Vec<usize> = vec![0; b.len() + 1];
    let mut last: Vec<usize> = (0..=b.len()).collect();
    for i in 1..=a.len() {
        let mut row = vec![i; b.len() + 1];
        for j in 1..=b.len() {
            let cost = usize::from(a[i - 1] != b[j - 1]);
            row[j] = (last[j] + 1).min(row[j - 1] + 1).min(last[j - 1] + cost);
            if i > 1 && j > 1 && a[i - 1] == b[j - 2] && a[i - 2] == b[j - 1] {
                row[j] = row[j].min(two[j - 2] + 1);
            }
        }
        two = std::mem::replace(&mut last, row);
    }
    last[b.len()]
}

impl fmt::Display for TargetRule {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TargetRule::Auto => f.write_str("auto"),
            TargetRule::Dataset => f.write_str("dataset"),
            TargetRule::All => f.write_str("all"),
            TargetRule::Incomplete => f.write_str("incomplete"),
            TargetRule::Challenging => f.write_str("challenging"),
            TargetRule::Ids(ids) => write!(
                f,
                "ids:{}",
                ids.iter().cloned().collect::<Vec<_>>().join(",")
            ),
        }
    }
}

/// How neighbours are chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum NeighbourRule {
    /// `lanes` for highway presets, `radius` for urban ones.
    #[default]
    Auto,
    Lanes,
    Radius,
}

impl FromStr for NeighbourRule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(NeighbourRule::Auto),
            "lanes" | "lane" => Ok(NeighbourRule::Lanes),
            "radius" => Ok(NeighbourRule::Radius),
            _ => Err(format!(
                "unknown neighbour rule `{s}` (expected auto, lanes or radius)"
            )),
        }
    }
}

/// Everything the builder needs; [`BuildOptions::new`] gives the documented defaults.
#[derive(Clone, Debug, PartialEq)]
pub struct BuildOptions {
    pub preset: Preset,
    pub history_len: usize,
    pub future_len: usize,
    pub targets: TargetRule,
    pub neighbours: NeighbourRule,
    pub max_neighbours: usize,
    /// Metres, `radius` rule.
    pub radius: f64,
    /// Metres, `lanes` rule.
    pub longitudinal_range: f64,
    /// Metres, `lanes` rule without lane ids.
    pub lane_width: f64,
    /// Grid steps between prediction times (default: one second's worth).
    pub stride: Option<usize>,
    /// Observed history steps an `all` target needs (default L).
    pub min_history: Option<usize>,
    /// Resampling overrides, seconds (see [`super::resample`]).
    pub tolerance: Option<f64>,
    pub max_gap: Option<f64>,
    /// `incomplete` rule: lateral displacement (m) a challenging target exceeds.
    pub min_lateral_m: f64,
    /// `incomplete` rule: longitudinal speed change (km/h) a challenging target exceeds.
    pub min_speed_change_kmh: f64,
    /// Whether a scene needs its whole future (evaluation, training) or is a forecast.
    pub future: FutureRule,
    /// Prediction times instead of every `stride` steps (empty: every `stride` steps).
    pub at: Vec<PredictionTime>,
}

/// Whether scenes need the target's future in the log.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FutureRule {
    /// Every future step observed (or filled, dataset targets); prediction times end T
    /// steps before the log's end.
    #[default]
    Required,
    /// A forecast: prediction times run to the log's last timestamp, targets need only
    /// history, and the truth is kept for the future steps the log holds.
    Optional,
}

impl FromStr for FutureRule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "required" => Ok(FutureRule::Required),
            "optional" => Ok(FutureRule::Optional),
            _ => Err(format!("future `{s}`: expected required or optional")),
        }
    }
}

/// One `--at` prediction time.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
#[serde(untagged)]
pub enum PredictionTime {
    /// Seconds on the log's clock.
    Seconds(f64),
    /// The recording's last timestamp.
    #[serde(serialize_with = "end_name")]
    End,
}

fn end_name<S: serde::Serializer>(s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str("end")
}

impl FromStr for PredictionTime {
    type Err = String;
    /// `end`, or seconds on the log's clock.
    fn from_str(s: &str) -> Result<Self, String> {
        let s = s.trim();
        if s.eq_ignore_ascii_case("end") {
            return Ok(PredictionTime::End);
        }
        match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(PredictionTime::Seconds(v)),
            _ => Err(format!(
                "prediction time `{s}`: expected `end` or a number of seconds"
            )),
        }
    }
}

/// Checks that every `--at` time lies in the recording's time span (within the
/// resampling tolerance), naming the span otherwise.
pub fn check_times(rec: &Recording, opts: &BuildOptions) -> Result<(), String> {
    let Some((t0, t1)) = rec.time_span() else {
        return Ok(());
    };
    let tol = Rule::for_recording(rec, opts.dt(), opts.tolerance, opts.max_gap).tolerance;
    for at in &opts.at {
        if let PredictionTime::Seconds(t) = *at {
            if t < t0 - tol || t > t1 + tol {
                return Err(format!(
                    "prediction time {t} s lies outside recording {}, which spans {t0} to {t1} s",
                    rec.name
                ));
            }
        }
    }
    Ok(())
}

/// The most neighbours a scene may keep (a scene's rows are allocated per prediction
/// time; real scenes have tens).
pub const MAX_NEIGHBOURS: usize = 10_000;

/// Below this speed (m/s) at the prediction time a target's heading is undefined.
pub const HEADING_MIN_SPEED: f64 = 1.0;

impl BuildOptions {
    pub fn new(preset: Preset) -> Self {
        let c = Config::preset(preset);
        BuildOptions {
            preset,
            history_len: c.history_len,
            future_len: c.future_len,
            targets: TargetRule::Auto,
            neighbours: NeighbourRule::Auto,
            max_neighbours: 12,
            radius: 30.0,
            longitudinal_range: 90.0 * super::FEET,
            lane_width: 3.7,
            stride: None,
            min_history: None,
            tolerance: None,
            max_gap: None,
            min_lateral_m: 5.0,
            min_speed_change_kmh: 20.0,
            future: FutureRule::Required,
            at: Vec::new(),
        }
    }

    /// Observed history steps an `all` target needs: `min_history`, else all L (1 for a
    /// forecast, whose targets may be occluded now).
    pub fn min_history_steps(&self) -> usize {
        self.min_history.unwrap_or(match self.future {
            FutureRule::Required => self.history_len,
            FutureRule::Optional => 1,
        })
    }

    /// The target rule in effect when the recording has (or not) a dataset target.
    pub fn target_rule(&self, has_dataset_target: bool) -> TargetRule {
        match &self.targets {
            TargetRule::Auto if self.preset == Preset::Iargoverse => TargetRule::Incomplete,
            TargetRule::Auto if has_dataset_target => TargetRule::Dataset,
            TargetRule::Auto => TargetRule::All,
            r => r.clone(),
        }
    }

    pub fn dt(&self) -> f64 {
        1.0 / self.preset.rate_hz()
    }

    /// Any stride of at least one step is taken: one longer than a recording gives its
    /// first prediction time only (for a forecast, the log's last timestamp).
    pub fn stride_steps(&self) -> usize {
        self.stride
            .unwrap_or(self.preset.rate_hz().round() as usize)
            .max(1)
    }

    pub fn neighbour_rule(&self) -> NeighbourRule {
        match self.neighbours {
            NeighbourRule::Auto if self.preset.is_highway() => NeighbourRule::Lanes,
            NeighbourRule::Auto => NeighbourRule::Radius,
            r => r,
        }
    }

    /// Checks every option before anything is allocated or looped over: lengths and
    /// counts within bounds, distances and times finite and non-negative.
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("history_len", self.history_len),
            ("future_len", self.future_len),
        ] {
            if v == 0 || v > MAX_LEN {
                return Err(format!("{name} {v} must be between 1 and {MAX_LEN} steps"));
            }
        }
        if self.stride == Some(0) {
            return Err("stride 0: the stride must be at least 1 step".into());
        }
        if self.max_neighbours > MAX_NEIGHBOURS {
            return Err(format!(
                "max_neighbours {} must be at most {MAX_NEIGHBOURS}",
                self.max_neighbours
            ));
        }
        for (name, v) in [
            ("radius", self.radius),
            ("longitudinal range", self.longitudinal_range),
            ("lane width", self.lane_width),
            ("min lateral displacement", self.min_lateral_m),
            ("min speed change (km/h)", self.min_speed_change_kmh),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!(
                    "{name} must be a non-negative number of metres, got {v}"
                ));
            }
        }
        for (name, v) in [("tolerance", self.tolerance), ("max gap", self.max_gap)] {
            if let Some(v) = v {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(format!(
                        "{name} must be a non-negative number of seconds, got {v}"
                    ));
                }
            }
        }
        if let Some(m) = self.min_history.filter(|&m| m > self.history_len) {
            return Err(format!(
                "min_history {m} exceeds the history length {}",
                self.history_len
            ));
        }
        if self.min_history == Some(0) {
            return Err("min_history 0: a target needs at least 1 observed step".into());
        }
        Ok(())
    }

    /// The options as JSON, for `mtft.builder`.
    pub fn to_json(&self) -> String {
        #[derive(Serialize)]
        struct J<'a> {
            preset: &'a str,
            rate_hz: f64,
            history_len: usize,
            future_len: usize,
            targets: String,
            neighbours: NeighbourRule,
            max_neighbours: usize,
            radius_m: f64,
            longitudinal_range_m: f64,
            lane_width_m: f64,
            stride_steps: usize,
            min_history: usize,
            tolerance_s: Option<f64>,
            max_gap_s: Option<f64>,
            #[serde(skip_serializing_if = "Option::is_none")]
            min_lateral_m: Option<f64>,
            #[serde(skip_serializing_if = "Option::is_none")]
            min_speed_change_kmh: Option<f64>,
            #[serde(skip_serializing_if = "Option::is_none")]
            future: Option<FutureRule>,
            #[serde(skip_serializing_if = "<[_]>::is_empty")]
            at: &'a [PredictionTime],
        }
        let incomplete = self.target_rule(false) == TargetRule::Incomplete;
        let challenge = incomplete || self.targets == TargetRule::Challenging;
        serde_json::to_string(&J {
            preset: self.preset.name(),
            rate_hz: self.preset.rate_hz(),
            history_len: self.history_len,
            future_len: self.future_len,
            targets: if incomplete {
                "incomplete".to_string()
            } else {
                self.targets.to_string()
            },
            neighbours: self.neighbour_rule(),
            max_neighbours: self.max_neighbours,
            radius_m: self.radius,
            longitudinal_range_m: self.longitudinal_range,
            lane_width_m: self.lane_width,
            stride_steps: self.stride_steps(),
            min_history: self.min_history_steps(),
            tolerance_s: self.tolerance,
            max_gap_s: self.max_gap,
            min_lateral_m: challenge.then_some(self.min_lateral_m),
            min_speed_change_kmh: challenge.then_some(self.min_speed_change_kmh),
            future: (self.future != FutureRule::Required).then_some(self.future),
            at: &self.at,
        })
        .unwrap_or_default()
    }
}

/// One scene: a target and its neighbours, ready for a batch.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    pub recording: String,
    pub source: String,
    /// Row ids, target first.
    pub rows: Vec<String>,
    /// Index of the target track in its recording (for splits).
    pub target_index: usize,
    pub time: f64,
    /// Log-frame origin and scene axes: `log = origin + A * scene`.
    pub origin: [f64; 2],
    pub axes: [f64; 4],
    /// `[rows, L, 2]`
    pub history: Vec<f32>,
    /// `[rows, L]`
    pub observed: Vec<u8>,
    /// `[T, 2]` (0 at unknown steps)
    pub future: Vec<f32>,
    /// `[T]`: 1 where the log holds the future step (always 1 with [`FutureRule::Required`]).
    pub future_known: Vec<u8>,
    pub future_filled: u32,
}

/// Counts for the report.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct BuildStats {
    pub recordings: u64,
    pub tracks: u64,
    pub prediction_times: u64,
    pub scenes: u64,
    /// Recordings asked for their dataset target that have none.
    pub without_dataset_target: u64,
    /// Dataset/ids targets dropped: no observed history step in the window.
    pub target_unobserved: u64,
    /// Dataset/ids targets dropped: the future runs past the track's end.
    pub future_incomplete: u64,
    /// Future steps filled by interpolation.
    pub future_filled: u64,
    /// Forecasts ([`FutureRule::Optional`]): tracks that were a target at least once.
    #[serde(skip_serializing_if = "is_zero")]
    pub target_tracks: u64,
    /// Forecasts: tracks never a target because no prediction window held one of their
    /// observations.
    #[serde(skip_serializing_if = "is_zero")]
    pub outside_windows: u64,
    /// Forecasts: tracks never a target because every window held fewer than
    /// `min_history` of their observations.
    #[serde(skip_serializing_if = "is_zero")]
    pub few_observed: u64,
    /// Forecasts: targets' future steps the log does not hold (no truth).
    #[serde(skip_serializing_if = "is_zero")]
    pub future_unknown: u64,
    /// The `incomplete` rule's selection (all zero under other rules).
    pub selection: SelectionStats,
}

/// What the `incomplete` target rule kept and why it rejected the rest (module doc):
/// each track is counted once, under the first test it fails: with a dataset prediction
/// time (Argoverse), every track of the recording; otherwise, at each prediction time,
/// each track piece whose span reaches into the history window (a track that starts
/// later is not counted there).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize)]
pub struct SelectionStats {
    pub selected: u64,
    pub not_others: u64,
    pub history_empty: u64,
    pub history_complete: u64,
    pub future_incomplete: u64,
    pub not_challenging: u64,
    /// Selected targets whose heading was undefined (speed test only).
    pub heading_undefined: u64,
    /// Selected targets by number of missing history steps (index = missing steps).
    pub missing_steps: Vec<u64>,
}

impl SelectionStats {
    pub fn add(&mut self, o: &SelectionStats) {
        self.selected += o.selected;
        self.not_others += o.not_others;
        self.history_empty += o.history_empty;
        self.history_complete += o.history_complete;
        self.future_incomplete += o.future_incomplete;
        self.not_challenging += o.not_challenging;
        self.heading_undefined += o.heading_undefined;
        if self.missing_steps.len() < o.missing_steps.len() {
            self.missing_steps.resize(o.missing_steps.len(), 0);
        }
        for (a, b) in self.missing_steps.iter_mut().zip(&o.missing_steps) {
            *a += b;
        }
    }

    /// Tracks examined (selected + rejected).
    pub fn examined(&self) -> u64 {
        self.selected
            + self.not_others
            + self.history_empty
            + self.history_complete
            + self.future_incomplete
            + self.not_challenging
    }

    /// Selected targets per missing share bin `[10 i %, 10 (i+1) %)`, for a history of
    /// `l` steps (10 bins; a share of exactly 100 % cannot be selected).
    pub fn share_histogram(&self, l: usize) -> [u64; 10] {
        let mut h = [0u64; 10];
        for (m, &c) in self.missing_steps.iter().enumerate() {
            let bin = ((m * 10) / l.max(1)).min(9);
            h[bin] += c;
        }
        h
    }
}

/// True for an OTHERS track: not the dataset target, object type not AGENT/AV/EGO.
pub fn is_others(tr: &super::Track) -> bool {
    !tr.target
        && !["AGENT", "AV", "EGO"]
            .iter()
            .any(|k| tr.kind.eq_ignore_ascii_case(k))
}

/// Why the `incomplete` rule rejects a track that is observed in the history window.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reject {
    HistoryComplete,
    FutureIncomplete,
    NotChallenging,
}

/// The motion facts the `incomplete` rule decides on (module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Motion {
    /// Observed history steps.
    pub observed: usize,
    /// `None` when the heading is undefined.
    pub heading: Option<[f64; 2]>,
    /// Max lateral displacement over the future, metres (0 without a heading).
    pub lateral_m: f64,
    /// Max change of longitudinal speed over the future, km/h.
    pub speed_change_kmh: f64,
}

/// Steps of the heading baseline and of the future speed windows.
const SPEED_WINDOW: i64 = 5;

/// The motion facts of a resampled track at prediction step `k0` (history `k0-l+1 ..=
/// k0`, future `k0+1 ..= k0+t`); `None` when it has no observed history step or its
/// future is not observed at every step.
pub fn motion(rs: &resample::Resampled, k0: i64, l: i64, t: i64, dt: f64) -> Option<Motion> {
    let w0 = k0 - l + 1;
    let a = rs.last_observed_in(w0, k0)?;
    let pa = rs.at(a)?;
    let future: Option<Vec<[f64; 2]>> = (k0 + 1..=k0 + t).map(|k| rs.at(k)).collect();
    let future = future?;
    let b = (a - SPEED_WINDOW).max(w0)..a;
    let b = b
        .clone()
        .find(|&k| rs.is_observed(k))
        .or_else(|| rs.last_observed_in(w0, a - 1));
    let mut heading = None;
    // Speed at the prediction time; unknown with a single observed history step.
    let mut v0 = None;
    if let Some(pb) = b.and_then(|b| rs.at(b).map(|p| (b, p))) {
        let d = [pa[0] - pb.1[0], pa[1] - pb.1[1]];
        let n = d[0].hypot(d[1]);
        let v = n / ((a - pb.0) as f64 * dt);
        v0 = Some(v);
        if v >= HEADING_MIN_SPEED && n > 0.0 {
            heading = Some([d[0] / n, d[1] / n]);
        }
    }
    let mut lateral: f64 = 0.0;
    if let Some(h) = heading {
        for f in &future {
            lateral = lateral.max((h[0] * (f[1] - pa[1]) - h[1] * (f[0] - pa[0])).abs());
        }
    }
    let w = SPEED_WINDOW.min(t - 1).max(1) as usize;
    let speeds: Vec<f64> = (0..future.len().saturating_sub(w))
        .map(|j| {
            let d = [
                future[j + w][0] - future[j][0],
                future[j + w][1] - future[j][1],
            ];
            let v = match heading {
                Some(h) => d[0] * h[0] + d[1] * h[1],
                None => d[0].hypot(d[1]),
            };
            v / (w as f64 * dt)
        })
        .collect();
    let change = match v0 {
        Some(v0) => speeds.iter().fold(0.0f64, |m, v| m.max((v - v0).abs())),
        None => {
            let hi = speeds.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let lo = speeds.iter().copied().fold(f64::INFINITY, f64::min);
            if speeds.is_empty() {
                0.0
            } else {
                hi - lo
            }
        }
    };
    Some(Motion {
        observed: rs.count_observed_in(w0, k0),
        heading,
        lateral_m: lateral,
        speed_change_kmh: change * 3.6,
    })
}

/// The `incomplete` rule's verdict on a track observed in the history window; without
/// `gaps_only` (the `challenging` rule) a complete history passes too.
fn incomplete_verdict(
    rs: &resample::Resampled,
    k0: i64,
    opts: &BuildOptions,
    gaps_only: bool,
) -> Result<Motion, Reject> {
    let (l, t) = (opts.history_len as i64, opts.future_len as i64);
    if gaps_only && rs.count_observed_in(k0 - l + 1, k0) >= opts.history_len {
        return Err(Reject::HistoryComplete);
    }
    let m = motion(rs, k0, l, t, opts.dt()).ok_or(Reject::FutureIncomplete)?;
    if m.lateral_m > opts.min_lateral_m || m.speed_change_kmh > opts.min_speed_change_kmh {
        Ok(m)
    } else {
        Err(Reject::NotChallenging)
    }
}

impl BuildStats {
    pub fn add(&mut self, o: &BuildStats) {
        self.recordings += o.recordings;
        self.tracks += o.tracks;
        self.prediction_times += o.prediction_times;
        self.scenes += o.scenes;
        self.without_dataset_target += o.without_dataset_target;
        self.target_unobserved += o.target_unobserved;
        self.future_incomplete += o.future_incomplete;
        self.future_filled += o.future_filled;
        self.target_tracks += o.target_tracks;
        self.outside_windows += o.outside_windows;
        self.few_observed += o.few_observed;
        self.future_unknown += o.future_unknown;
        self.selection.add(&o.selection);
    }
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// Row-major 2x2 transpose times a vector: `A^T v` (A is orthonormal: that is `A^-1 v`).
fn to_scene(a: &[f64; 4], v: [f64; 2]) -> [f64; 2] {
    [a[0] * v[0] + a[2] * v[1], a[1] * v[0] + a[3] * v[1]]
}

struct Piece {
    track: usize,
    /// The samples of this piece.
    raw: super::Track,
    rs: resample::Resampled,
}

fn sub_track(tr: &super::Track, a: usize, b: usize) -> super::Track {
    super::Track {
        id: String::new(),
        kind: String::new(),
        target: tr.target,
        direction: tr.direction,
        axes: tr.axes,
        size: tr.size,
        t: tr.t[a..b].to_vec(),
        x: tr.x[a..b].to_vec(),
        y: tr.y[a..b].to_vec(),
        lane: if tr.lane.len() == tr.t.len() {
            tr.lane[a..b].to_vec()
        } else {
            Vec::new()
        },
    }
}

struct Candidate {
    track: usize,
    piece: usize,
    /// Last observed step in the window, and its log position and lane.
    pos: [f64; 2],
    lane: i32,
}

/// Builds the scenes of one recording.
pub fn build_scenes(rec: &Recording, opts: &BuildOptions) -> DataResult<(Vec<Scene>, BuildStats)> {
    let mut stats = BuildStats {
        recordings: 1,
        tracks: rec.tracks.len() as u64,
        ..BuildStats::default()
    };
    let Some((t_min, t_max)) = rec.time_span() else {
        return Ok((Vec::new(), stats));
    };
    let has_dataset_target = rec.tracks.iter().any(|t| t.target);
    if opts.target_rule(has_dataset_target) == TargetRule::Dataset && !has_dataset_target {
        stats.without_dataset_target += 1;
        return Ok((Vec::new(), stats));
    }
    let dt = opts.dt();
    resample::check_time_units(rec, dt).map_err(|e| {
        let path = rec.sources.first().cloned().unwrap_or_default();
        DataError::file(&path, format!("recording {}: {e}", rec.name))
    })?;
    let rule = Rule::for_recording(rec, dt, opts.tolerance, opts.max_gap);
    let mut builder = Builder {
        rec,
        opts,
        rule,
        scenes: Vec::new(),
        stats,
        tally: vec![Tally::default(); rec.tracks.len()],
    };
    let (l, t_len) = (opts.history_len as i64, opts.future_len as i64);
    if !opts.at.is_empty() {
        // Each time is a step of its own grid, so it is a prediction time exactly.
        let mut times: Vec<f64> = opts
            .at
            .iter()
            .map(|at| match *at {
                PredictionTime::Seconds(t) => t,
                PredictionTime::End => t_max,
            })
            .filter(|&t| t >= t_min - rule.tolerance && t <= t_max + rule.tolerance)
            .collect();
        times.sort_by(f64::total_cmp);
        times.dedup_by(|a, b| (*a - *b).abs() < resample::SAME_TIME);
        for t in times {
            builder.grid(Grid { anchor: t, dt }, 0, 0, 1, false)?;
        }
    } else if let (Some(pt), FutureRule::Required) = (rec.prediction_time, opts.future) {
        builder.grid(Grid { anchor: pt, dt }, 0, 0, 1, true)?;
    } else {
        // Sliding prediction times `start, start + stride, ..., end`: with a required
        // future from the first step with L steps behind it to the last with T steps
        // after it; for a forecast on a grid anchored at the log's last timestamp, from
        // the first step with `min_history` steps behind it to that last timestamp.
        let forecast = opts.future == FutureRule::Optional;
        let grid = Grid {
            anchor: if forecast { t_max } else { t_min },
            dt,
        };
        let clamp = |v: f64| v.clamp(-resample::MAX_INDEX, resample::MAX_INDEX) as i64;
        let k_first = clamp(((t_min - rule.tolerance - grid.anchor) / dt).ceil());
        // A stride beyond i64 is longer than any grid (MAX_INDEX steps): the same.
        let stride = i64::try_from(opts.stride_steps()).unwrap_or(i64::MAX);
        if forecast {
            // Step 0 is the last timestamp itself.
            let first = k_first.saturating_add(opts.min_history_steps() as i64 - 1);
            let start = -((-first).max(0) / stride * stride);
            builder.grid(grid, start, 0, stride, false)?;
        } else {
            let k_last = clamp(((t_max + rule.tolerance - grid.anchor) / dt).floor());
            builder.grid(
                grid,
                k_first.saturating_add(l - 1),
                k_last.saturating_sub(t_len),
                stride,
                false,
            )?;
        }
    }
    let Builder {
        mut scenes,
        mut stats,
        tally,
        ..
    } = builder;
    if opts.future == FutureRule::Optional {
        for t in &tally {
            if t.target {
                stats.target_tracks += 1;
            } else if t.in_window {
                stats.few_observed += 1;
            } else {
                stats.outside_windows += 1;
            }
        }
    }
    // Times of several grids come out grouped by grid: put them in time order.
    if opts.at.len() > 1 {
        scenes.sort_by(|a, b| a.time.total_cmp(&b.time));
    }
    Ok((scenes, stats))
}

/// What happened to one track over all prediction times (forecast counts).
#[derive(Clone, Copy, Debug, Default)]
struct Tally {
    /// Observed at least once in some prediction window.
    in_window: bool,
    /// A target at least once.
    target: bool,
}

/// One recording's scenes, built grid by grid.
struct Builder<'a> {
    rec: &'a Recording,
    opts: &'a BuildOptions,
    rule: Rule,
    scenes: Vec<Scene>,
    stats: BuildStats,
    tally: Vec<Tally>,
}

impl Builder<'_> {
    /// The scenes at the prediction steps `start, start + stride, ..= end` of `grid`;
    /// `dataset_time`: the grid's one step is the dataset's own prediction time.
    fn grid(
        &mut self,
        grid: Grid,
        start: i64,
        end: i64,
        stride: i64,
        dataset_time: bool,
    ) -> DataResult<()> {
        let (rec, opts, rule) = (self.rec, self.opts, self.rule);
        let stats = &mut self.stats;
        let scenes = &mut self.scenes;
        let source = rec
            .sources
            .first()
            .map(|p| p.display().to_string())
            .unwrap_or_default();
        let path = rec.sources.first().cloned().unwrap_or_default();
        let (l, t_len) = (opts.history_len as i64, opts.future_len as i64);
        let dt = opts.dt();
        let forecast = opts.future == FutureRule::Optional;
        // Tracks are cut at gaps longer than a whole window (L + T steps and a margin): no
        // scene can see both sides of such a gap, and the resampled arrays then stay
        // proportional to the samples, not to the time a reused id spans.
        let cut = (l + t_len + 2) as f64 * dt;
        let mut pieces: Vec<Piece> = Vec::with_capacity(rec.tracks.len());
        for (ti, tr) in rec.tracks.iter().enumerate() {
            let mut first = 0;
            for i in 1..=tr.t.len() {
                if i == tr.t.len() || tr.t[i] - tr.t[i - 1] > cut {
                    let raw = sub_track(tr, first, i);
                    let rs = resample::resample(&raw, grid, rule).map_err(|steps| {
                        DataError::file(
                            &path,
                            format!(
                                "recording {}: track `{}` from {} to {} s {}; are the time units right?",
                                rec.name,
                                tr.id,
                                raw.t.first().unwrap_or(&0.0),
                                raw.t.last().unwrap_or(&0.0),
                                if steps == i64::MAX {
                                    "lies too far from the rest of the recording".to_string()
                                } else {
                                    format!(
                                        "spans {steps} steps of {dt} s without a long gap, more than the limit of {}",
                                        resample::MAX_STEPS
                                    )
                                }
                            ),
                        )
                    })?;
                    if !rs.observed.is_empty() {
                        pieces.push(Piece { track: ti, raw, rs });
                    }
                    first = i;
                }
            }
        }
        pieces.sort_by_key(|p| (p.rs.first, p.track));
        let has_dataset_target = rec.tracks.iter().any(|t| t.target);
        let rule_t = opts.target_rule(has_dataset_target);
        let min_hist = opts.min_history_steps();
        let neighbour_rule = opts.neighbour_rule();
        let mut next = 0usize; // pieces[..next] have started
        let mut active: Vec<usize> = Vec::new();
        let mut k0 = start;
        while k0 <= end {
            let (w0, w1) = (k0 - l + 1, k0);
            while next < pieces.len() && pieces[next].rs.first <= w1 {
                active.push(next);
                next += 1;
            }
            active.retain(|&p| pieces[p].rs.end() > w0);
            if active.is_empty() {
                // Jump to the first prediction step whose window reaches the next piece.
                let Some(p) = pieces.get(next) else { break };
                // In whole strides; past `end` (or i64) when the stride is that long.
                let ahead = p.rs.first - k0;
                let jump = ((ahead - 1) / stride + 1).checked_mul(stride);
                match jump.and_then(|j| k0.checked_add(j)) {
                    Some(k) => k0 = k,
                    None => break,
                }
                continue;
            }
            stats.prediction_times += 1;
            // Pieces with an observed step in the window, in track order.
            let mut candidates: Vec<Candidate> = active
                .iter()
                .filter_map(|&p| {
                    let r = &pieces[p].rs;
                    let k = r.last_observed_in(w0, w1)?;
                    Some(Candidate {
                        track: pieces[p].track,
                        piece: p,
                        pos: r.at(k)?,
                        lane: r.lane_at(k),
                    })
                })
                .collect();
            candidates.sort_by_key(|c| c.track);
            for c in &candidates {
                self.tally[c.track].in_window = true;
            }
            for c in &candidates {
                let ti = c.track;
                let tr = &rec.tracks[ti];
                let piece = &pieces[c.piece];
                let rs = &piece.rs;
                let is_target = match &rule_t {
                    _ if forecast && rs.count_observed_in(w0, w1) < min_hist => false,
                    TargetRule::Dataset => tr.target,
                    TargetRule::Ids(ids) => ids.contains(&tr.id),
                    // A forecast's target may be occluded now and has no future yet.
                    TargetRule::All if forecast => true,
                    TargetRule::All => {
                        rs.is_observed(k0)
                            && (k0 + 1..=k0 + t_len).all(|k| rs.is_observed(k))
                            && rs.count_observed_in(w0, w1) >= min_hist
                    }
                    TargetRule::Incomplete | TargetRule::Challenging => {
                        let sel = &mut stats.selection;
                        let gaps_only = rule_t == TargetRule::Incomplete;
                        if gaps_only && !is_others(tr) {
                            sel.not_others += 1;
                            false
                        } else {
                            match incomplete_verdict(rs, k0, opts, gaps_only) {
                                Ok(m) => {
                                    sel.selected += 1;
                                    if m.heading.is_none() {
                                        sel.heading_undefined += 1;
                                    }
                                    let missing = opts.history_len - m.observed;
                                    if sel.missing_steps.len() <= opts.history_len {
                                        sel.missing_steps.resize(opts.history_len + 1, 0);
                                    }
                                    sel.missing_steps[missing] += 1;
                                    true
                                }
                                Err(Reject::HistoryComplete) => {
                                    sel.history_complete += 1;
                                    false
                                }
                                Err(Reject::FutureIncomplete) => {
                                    sel.future_incomplete += 1;
                                    false
                                }
                                Err(Reject::NotChallenging) => {
                                    sel.not_challenging += 1;
                                    false
                                }
                            }
                        }
                    }
                    TargetRule::Auto => false, // resolved above
                };
                if !is_target {
                    continue;
                }
                // Future: with a forecast, the steps the log holds (the rest unknown).
                let mut future_log = Vec::with_capacity(opts.future_len);
                let mut future_known = vec![1u8; opts.future_len];
                let mut filled = 0u32;
                for (j, k) in (k0 + 1..=k0 + t_len).enumerate() {
                    match rs.at(k) {
                        Some(p) => future_log.push(p),
                        None if forecast => {
                            future_known[j] = 0;
                            future_log.push([0.0; 2]);
                        }
                        None => match resample::interpolate_at(&piece.raw, grid.time(k), dt) {
                            Some(p) => {
                                filled += 1;
                                future_log.push(p);
                            }
                            None => break,
                        },
                    }
                }
                if future_log.len() < opts.future_len {
                    stats.future_incomplete += 1;
                    continue;
                }
                let origin = c.pos;
                let a = tr.axes;
                let target_lane = c.lane;
                // Neighbours.
                let mut chosen: Vec<(f64, f64, usize, usize)> = Vec::new();
                for n in &candidates {
                    if n.track == ti {
                        continue;
                    }
                    let d = to_scene(&a, [n.pos[0] - origin[0], n.pos[1] - origin[1]]);
                    match neighbour_rule {
                        NeighbourRule::Lanes => {
                            let nd = rec.tracks[n.track].direction;
                            if tr.direction != 0 && nd != 0 && nd != tr.direction {
                                continue;
                            }
                            if d[1].abs() > opts.longitudinal_range {
                                continue;
                            }
                            let near_lane = if target_lane != NO_LANE && n.lane != NO_LANE {
                                (i64::from(n.lane) - i64::from(target_lane)).abs() <= 1
                            } else {
                                d[0].abs() <= 1.5 * opts.lane_width
                            };
                            if near_lane {
                                chosen.push((d[1].abs(), d[0].abs(), n.track, n.piece));
                            }
                        }
                        _ => {
                            let dist = d[0].hypot(d[1]);
                            if dist <= opts.radius {
                                chosen.push((dist, 0.0, n.track, n.piece));
                            }
                        }
                    }
                }
                chosen.sort_by(|x, y| {
                    x.0.total_cmp(&y.0)
                        .then(x.1.total_cmp(&y.1))
                        .then(x.2.cmp(&y.2))
                });
                chosen.truncate(opts.max_neighbours);
                // (track, piece) of each row, target first.
                let rows: Vec<(usize, usize)> = std::iter::once((ti, c.piece))
                    .chain(chosen.iter().map(|c| (c.2, c.3)))
                    .collect();
                let lu = opts.history_len;
                let mut history = vec![0f32; rows.len() * lu * 2];
                let mut observed = vec![0u8; rows.len() * lu];
                for (r, &(_, piece)) in rows.iter().enumerate() {
                    let rs = &pieces[piece].rs;
                    for s in 0..lu {
                        if let Some(p) = rs.at(w0 + s as i64) {
                            let d = to_scene(&a, [p[0] - origin[0], p[1] - origin[1]]);
                            history[(r * lu + s) * 2] = d[0] as f32;
                            history[(r * lu + s) * 2 + 1] = d[1] as f32;
                            observed[r * lu + s] = 1;
                        }
                    }
                }
                let future: Vec<f32> = future_log
                    .iter()
                    .zip(&future_known)
                    .flat_map(|(p, &known)| {
                        let d = to_scene(&a, [p[0] - origin[0], p[1] - origin[1]]);
                        if known == 1 {
                            [d[0] as f32, d[1] as f32]
                        } else {
                            [0.0; 2]
                        }
                    })
                    .collect();
                stats.future_filled += u64::from(filled);
                stats.future_unknown += future_known.iter().filter(|&&k| k == 0).count() as u64;
                self.tally[ti].target = true;
                stats.scenes += 1;
                scenes.push(Scene {
                    recording: rec.name.clone(),
                    source: source.clone(),
                    rows: rows
                        .iter()
                        .map(|&(i, _)| rec.tracks[i].id.clone())
                        .collect(),
                    target_index: ti,
                    time: grid.time(k0),
                    origin,
                    axes: a,
                    history,
                    observed,
                    future,
                    future_known,
                    future_filled: filled,
                });
            }
            if matches!(rule_t, TargetRule::Incomplete | TargetRule::Challenging) {
                // Tracks (Argoverse) or pieces (sliding prediction times) with no observed
                // history step.
                let sel = &mut stats.selection;
                let others_only = rule_t == TargetRule::Incomplete;
                let mut count = |tr: &super::Track| {
                    if is_others(tr) || !others_only {
                        sel.history_empty += 1;
                    } else {
                        sel.not_others += 1;
                    }
                };
                if dataset_time {
                    for (i, tr) in rec.tracks.iter().enumerate() {
                        if !candidates.iter().any(|c| c.track == i) {
                            count(tr);
                        }
                    }
                } else {
                    for &p in &active {
                        if !candidates.iter().any(|c| c.piece == p) {
                            count(&rec.tracks[pieces[p].track]);
                        }
                    }
                }
            }
            if matches!(rule_t, TargetRule::Dataset | TargetRule::Ids(_)) {
                let wanted = rec
                    .tracks
                    .iter()
                    .enumerate()
                    .filter(|(_, t)| match &rule_t {
                        TargetRule::Dataset => t.target,
                        TargetRule::Ids(ids) => ids.contains(&t.id),
                        _ => false,
                    });
                for (i, _) in wanted {
                    if !candidates.iter().any(|c| c.track == i) && dataset_time {
                        stats.target_unobserved += 1;
                    }
                }
            }
            match k0.checked_add(stride) {
                Some(k) => k0 = k,
                None => break,
            }
        }
        Ok(())
    }
}

/// Packs scenes into a batch with the metadata of [`keys`].
pub fn to_batch(scenes: &[Scene], opts: &BuildOptions, split: &str) -> Batch {
    let l = opts.history_len;
    // The truth is written when the log holds some of it, with the mask of known steps
    // when it does not hold all of it.
    let known = |s: &Scene| s.future_known.iter().filter(|&&k| k == 1).count();
    let any_known = opts.future == FutureRule::Required || scenes.iter().any(|s| known(s) > 0);
    let all_known = scenes.iter().all(|s| known(s) == opts.future_len);
    let mut b = Batch {
        history_len: l,
        future_len: if any_known { opts.future_len } else { 0 },
        future: any_known.then(|| Vec::with_capacity(scenes.len() * opts.future_len * 2)),
        future_observed: (any_known && !all_known).then(|| {
            scenes
                .iter()
                .flat_map(|s| s.future_known.iter().copied())
                .collect()
        }),
        ..Batch::default()
    };
    let mut sources: Vec<String> = Vec::new();
    let mut source_index: BTreeMap<String, usize> = BTreeMap::new();
    let mut scene_sources = Vec::with_capacity(scenes.len());
    for s in scenes {
        b.history.extend_from_slice(&s.history);
        b.observed.extend_from_slice(&s.observed);
        b.scene_sizes.push(s.rows.len());
        if let Some(f) = b.future.as_mut() {
            f.extend_from_slice(&s.future);
        }
        let idx = *source_index.entry(s.source.clone()).or_insert_with(|| {
            sources.push(s.source.clone());
            sources.len() - 1
        });
        scene_sources.push(idx);
    }
    let m = &mut b.metadata;
    m.insert(PRESET_KEY.to_string(), opts.preset.name().to_string());
    m.insert(keys::RATE_HZ.to_string(), opts.preset.rate_hz().to_string());
    m.insert(keys::SPLIT.to_string(), split.to_string());
    m.insert(keys::BUILDER.to_string(), opts.to_json());
    m.insert(keys::SOURCES.to_string(), json(&sources));
    m.insert(keys::SCENE_SOURCES.to_string(), json(&scene_sources));
    m.insert(
        keys::RECORDINGS.to_string(),
        json(
            &scenes
                .iter()
                .map(|s| s.recording.as_str())
                .collect::<Vec<_>>(),
        ),
    );
    m.insert(
        keys::TARGET_IDS.to_string(),
        json(
            &scenes
                .iter()
                .map(|s| s.rows[0].as_str())
                .collect::<Vec<_>>(),
        ),
    );
    m.insert(
        keys::ROW_IDS.to_string(),
        json(&scenes.iter().map(|s| s.rows.clone()).collect::<Vec<_>>()),
    );
    m.insert(
        keys::PREDICTION_TIMES.to_string(),
        json(&scenes.iter().map(|s| s.time).collect::<Vec<_>>()),
    );
    m.insert(
        keys::SCENE_FRAMES.to_string(),
        json(
            &scenes
                .iter()
                .map(|s| {
                    [
                        s.origin[0],
                        s.origin[1],
                        s.axes[0],
                        s.axes[1],
                        s.axes[2],
                        s.axes[3],
                    ]
                })
                .collect::<Vec<_>>(),
        ),
    );
    m.insert(
        keys::FUTURE_FILLED.to_string(),
        json(&scenes.iter().map(|s| s.future_filled).collect::<Vec<_>>()),
    );
    b
}

/// Compact JSON of plain data (strings, numbers, arrays: serialisation cannot fail).
fn json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).unwrap_or_default()
}

/// Maps a position of scene `i` of a batch written by [`to_batch`] back to the log frame.
pub fn scene_to_log(frame: &[f64; 6], p: [f64; 2]) -> [f64; 2] {
    [
        frame[0] + frame[2] * p[0] + frame[3] * p[1],
        frame[1] + frame[4] * p[0] + frame[5] * p[1],
    ]
}
