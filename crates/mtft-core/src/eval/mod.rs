//! The evaluation protocol of the paper (`mtft eval`): missing-rate buckets, several
//! models on the same masked scenes, and the metrics of [`crate::eval::metrics`].
//!
//! For every row of the table, the scenes are copied, target steps are hidden by the
//! chosen [`MaskRule`] (seeded), every model predicts the same masked copy, and the
//! errors against the ground truth go to one [`MetricsAccumulator`] per (row, model).
//! The rows are "as observed" (the scenes' own gaps, nothing hidden), one per bucket
//! (by default the paper's (0,30%], (30,60%], (60,90%]), and "last step missing": the
//! masked copies, pooled over all the other rows, whose target's last history step is
//! not observed (hidden or a real gap): the vehicle's position at the prediction time is
//! not observed. It is always printed, with no scene when there is none.
//!
//! The hidden steps are placed by the [`HidePattern`] (`uniform` is the release's), and
//! after hiding each masked copy is put in the frame of the [`Origin`]: by default
//! re-centred on the target's last observed position ([`crate::data::origin`]);
//! `current` keeps the release's frame, and with `uniform` it gives the tables of the
//! release's protocol, number for number.
//!
//! ## Rules
//! * [`MaskRule::Released`]: the released test code. For the bucket `(lo, hi]`, draw
//!   `k` uniformly from `int(L*lo) ..= int(L*hi) - 1` and hide `k` distinct steps among all
//!   L ([`crate::data::masking::mask_targets_released`]). Its "(0,30%]" row hides 0 to 20%
//!   at L = 15 (k in 0..=3), and real gaps come on top: the table reports the missing
//!   share the targets really had.
//! * [`MaskRule::Exact`]: the target's total missing share after hiding, real gaps
//!   included, lies in `(lo, hi]` ([`crate::data::masking::mask_targets_exact`]). A scene
//!   whose real gaps already exceed `hi` cannot be in the bucket: it is left out of that
//!   row and counted in [`EvalRow::excluded`].
//!
//! ## Determinism
//! Scenes are taken in input order and cut into chunks of exactly
//! [`EvalOptions::chunk_scenes`] scenes (the last may be shorter), whatever the files
//! they came from. The masks of chunk `c` in row `r` are drawn from a stream named by the
//! seed, the rule, the pattern (except `uniform`, whose names are the release's), the
//! bucket and `c` (and, for the draws after the first, the draw's number). Sums are f64
//! in a fixed order. So the same inputs, options and seed give the same table, byte for
//! byte, on every run and thread count.
//!
//! ## Draws
//! One hiding draw per scene and row leaves a bucket's numbers at the mercy of which steps
//! that draw hid: on a few hundred scenes, another seed moves a row by a point or two.
//! [`EvalOptions::draws`] hides each scene that many times in every bucket (independent
//! streams) and pools the copies, so a row averages over the hiding as well as the
//! scenes. The first draw is the single draw's, so `draws = 1` is the table as before.

pub mod metrics;

use std::fmt::Write as _;
use std::ops::Range;
use std::str::FromStr;

use serde::Serialize;

use crate::baselines::BaselineKind;
use crate::batch::{Batch, PRESET_KEY};
use crate::data::masking::{self, HidePattern};
use crate::data::origin::{self, Origin};
use crate::error::{Error, Result};
use crate::rng::SplitMix64;
use crate::Mtft;
use metrics::{MetricsAccumulator, MetricsReport, DEFAULT_MISS_THRESHOLD_M};

/// Scenes per piece of [`Predictor::predict`]: a large batch is predicted a piece at a
/// time, which bounds the copies made of it and is the step of its progress. (The model
/// cuts each piece again into forward passes of about [`crate::PREDICT_CHUNK_ROWS`]
/// vehicles, which bounds a pass's buffers.)
pub const PREDICT_CHUNK: usize = 256;

/// How target steps are hidden for a bucket (see the module doc).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MaskRule {
    /// `k` from `int(L*lo) ..= int(L*hi) - 1` hidden steps: the released test code.
    #[default]
    Released,
    /// Total missing share (real gaps included) within `(lo, hi]`.
    Exact,
}

impl MaskRule {
    pub fn name(self) -> &'static str {
        match self {
            MaskRule::Released => "released",
            MaskRule::Exact => "exact",
        }
    }

    /// One sentence for reports.
    pub fn description(self) -> &'static str {
        match self {
            MaskRule::Released => {
                "released test code: k hidden steps drawn uniformly from int(L*lo) to int(L*hi)-1, \
                 real gaps on top (its (0,30%] row hides 0-20% at L = 15)"
            }
            MaskRule::Exact => {
                "exact interval: the target's total missing share, real gaps included, drawn in \
                 (lo, hi]; scenes whose real gaps already exceed hi are excluded from that row"
            }
        }
    }
}

impl std::fmt::Display for MaskRule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for MaskRule {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "released" | "release" => Ok(MaskRule::Released),
            "exact" | "exact-interval" => Ok(MaskRule::Exact),
            _ => Err(Error::Config(format!(
                "unknown rule `{s}` (expected released or exact)"
            ))),
        }
    }
}

/// A model that predicts every scene's target: MTFT (or an ablation) or a baseline.
#[derive(Debug)]
pub enum Predictor {
    /// Weights loaded from a file; `name` labels it in tables and outputs.
    Model { name: String, model: Box<Mtft> },
    /// Several models of the same L, T and preset whose forecasts are averaged step by
    /// step: models trained apart err apart, and the mean errs less than each.
    Ensemble { name: String, models: Vec<Mtft> },
    /// A physics baseline at the preset's rate.
    Baseline { kind: BaselineKind, rate_hz: f64 },
}

impl Predictor {
    pub fn name(&self) -> &str {
        match self {
            Predictor::Model { name, .. } | Predictor::Ensemble { name, .. } => name,
            Predictor::Baseline { kind, .. } => kind.name(),
        }
    }

    /// The model's weights, if it has any (an ensemble's first member, which shares
    /// its L, T and preset with the others).
    pub fn model(&self) -> Option<&Mtft> {
        self.members().first()
    }

    /// The models whose forecasts this predictor averages: one for a model, none for a
    /// baseline.
    pub fn members(&self) -> &[Mtft] {
        match self {
            Predictor::Model { model, .. } => std::slice::from_ref(model.as_ref()),
            Predictor::Ensemble { models, .. } => models,
            Predictor::Baseline { .. } => &[],
        }
    }

    /// Predictions `[B, T, 2]` in each scene's frame. A model predicts its own T, which
    /// must equal `future_len`; a baseline predicts `future_len` steps.
    pub fn predict(&self, batch: &Batch, future_len: usize) -> Result<Vec<f32>> {
        self.predict_with_progress(batch, future_len, &mut |_, _| {})
    }

    /// [`Predictor::predict`], a piece of [`PREDICT_CHUNK`] scenes at a time, calling
    /// `progress(done, total)` (scenes) after each piece.
    pub fn predict_with_progress(
        &self,
        batch: &Batch,
        future_len: usize,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Vec<f32>> {
        for model in self.members() {
            let t = model.config().future_len;
            if t != future_len {
                return Err(Error::Input(format!(
                    "model `{}` predicts {t} steps, the scenes have {future_len}",
                    self.name()
                )));
            }
        }
        let b = batch.num_scenes();
        let mut out = Vec::with_capacity(b * future_len * 2);
        let mut start = 0;
        while start < b {
            let end = (start + PREDICT_CHUNK).min(b);
            // A batch of one piece is not copied.
            let piece = (end - start < b).then(|| slice_scenes(batch, start..end));
            let piece = piece.as_ref().unwrap_or(batch);
            let pred = match self {
                Predictor::Model { model, .. } => model.predict_batch(piece)?,
                Predictor::Ensemble { models, .. } => mean_forecast(models, piece)?,
                Predictor::Baseline { kind, rate_hz } => {
                    kind.build().predict_targets(piece, *rate_hz, future_len)?
                }
            };
            self.check_finite(&pred, future_len)?;
            out.extend(pred);
            progress(end, b);
            start = end;
        }
        Ok(out)
    }

    /// No prediction of a piece may be NaN or infinite (`scene` counts within the piece).
    fn check_finite(&self, pred: &[f32], future_len: usize) -> Result<()> {
        let t2 = future_len * 2;
        match pred.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(Error::Input(format!(
                "model `{}` predicted a non-finite value for scene {} at step {}",
                self.name(),
                i / t2,
                (i % t2) / 2 + 1
            ))),
            None => Ok(()),
        }
    }
}

/// The step-by-step mean of the members' forecasts of a batch.
fn mean_forecast(models: &[Mtft], batch: &Batch) -> Result<Vec<f32>> {
    let mut sum: Vec<f32> = Vec::new();
    for model in models {
        let pred = model.predict_batch(batch)?;
        if sum.is_empty() {
            sum = pred;
        } else {
            sum.iter_mut().zip(pred).for_each(|(s, p)| *s += p);
        }
    }
    let n = models.len().max(1) as f32;
    sum.iter_mut().for_each(|s| *s /= n);
    Ok(sum)
}

/// The scenes `range` of a batch (arrays only; the preset is kept, other metadata is not).
pub fn slice_scenes(batch: &Batch, range: Range<usize>) -> Batch {
    let (l, t) = (batch.history_len, batch.future_len);
    let r0: usize = batch.scene_sizes[..range.start].iter().sum();
    let sizes = batch.scene_sizes[range.clone()].to_vec();
    let r1 = r0 + sizes.iter().sum::<usize>();
    let mut out = Batch {
        history: batch.history[r0 * l * 2..r1 * l * 2].to_vec(),
        observed: batch.observed[r0 * l..r1 * l].to_vec(),
        scene_sizes: sizes,
        history_len: l,
        future: batch
            .future
            .as_ref()
            .map(|f| f[range.start * t * 2..range.end * t * 2].to_vec()),
        future_observed: batch
            .future_observed
            .as_ref()
            .map(|m| m[range.start * t..range.end * t].to_vec()),
        future_len: t,
        ..Batch::default()
    };
    if let Some(p) = batch.metadata.get(PRESET_KEY) {
        out.metadata.insert(PRESET_KEY.to_string(), p.clone());
    }
    out
}

/// The scenes with `keep[i]` (arrays only; the preset is kept, other metadata is not).
pub fn select_scenes(batch: &Batch, keep: &[bool]) -> Batch {
    let (l, t) = (batch.history_len, batch.future_len);
    let mut out = Batch {
        history_len: l,
        future_len: t,
        future: batch.future.as_ref().map(|_| Vec::new()),
        future_observed: batch.future_observed.as_ref().map(|_| Vec::new()),
        ..Batch::default()
    };
    if let Some(p) = batch.metadata.get(PRESET_KEY) {
        out.metadata.insert(PRESET_KEY.to_string(), p.clone());
    }
    for (i, r) in batch.scene_ranges().into_iter().enumerate() {
        if !keep.get(i).copied().unwrap_or(false) {
            continue;
        }
        out.history
            .extend_from_slice(&batch.history[r.start * l * 2..r.end * l * 2]);
        out.observed
            .extend_from_slice(&batch.observed[r.start * l..r.end * l]);
        out.scene_sizes.push(r.len());
        if let (Some(f), Some(g)) = (out.future.as_mut(), batch.future.as_ref()) {
            f.extend_from_slice(&g[i * t * 2..(i + 1) * t * 2]);
        }
        if let (Some(m), Some(g)) = (out.future_observed.as_mut(), &batch.future_observed) {
            m.extend_from_slice(&g[i * t..(i + 1) * t]);
        }
    }
    out
}

/// What `mtft eval` does.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalOptions {
    pub rule: MaskRule,
    /// Where the hidden steps are.
    pub pattern: HidePattern,
    /// The frame of the masked scenes.
    pub origin: Origin,
    pub seed: u64,
    /// Missing-rate buckets `(lo, hi]`, shares of L.
    pub buckets: Vec<(f64, f64)>,
    /// Also a row of the scenes as they are, nothing hidden.
    pub as_observed: bool,
    /// Horizons of the RMSE columns, seconds (each a whole number of steps).
    pub horizons_s: Vec<f64>,
    pub miss_threshold_m: f64,
    /// Scenes per masking chunk (part of the seed's meaning: keep it fixed).
    pub chunk_scenes: usize,
    /// Hidden copies of each scene in every bucket row, pooled (at least 1). The
    /// as-observed row hides nothing, so it has one copy whatever this is.
    pub draws: usize,
}

impl EvalOptions {
    /// The paper's protocol: released rule, uniform pattern, the origin at the current
    /// position, seed 0, the three buckets and the as-observed row, horizons 1 s .. the
    /// whole future in whole seconds, 2 m miss threshold.
    pub fn paper(future_len: usize, rate_hz: f64) -> Self {
        EvalOptions {
            rule: MaskRule::Released,
            pattern: HidePattern::Uniform,
            origin: Origin::Current,
            seed: 0,
            buckets: masking::BUCKETS.to_vec(),
            as_observed: true,
            horizons_s: default_horizons(future_len, rate_hz),
            miss_threshold_m: DEFAULT_MISS_THRESHOLD_M,
            chunk_scenes: 256,
            draws: 1,
        }
    }
}

/// 1 s, 2 s, ... up to the whole future (5 s at T = 25, 5 Hz; 3 s at T = 30, 10 Hz).
pub fn default_horizons(future_len: usize, rate_hz: f64) -> Vec<f64> {
    let whole = (future_len as f64 / rate_hz + 1e-9).floor() as usize;
    (1..=whole).map(|s| s as f64).collect()
}

/// Label of a bucket as the paper prints it: `(0,30%]`.
pub fn bucket_label(lo: f64, hi: f64) -> String {
    let pct = |v: f64| {
        let p = (v * 1000.0).round() / 10.0;
        if p.fract() == 0.0 {
            format!("{}", p as i64)
        } else {
            format!("{p}")
        }
    };
    format!("({},{}%]", pct(lo), pct(hi))
}

/// Label of the row without extra hiding.
pub const AS_OBSERVED: &str = "as observed";

/// Label of the row of masked copies whose target's last step is not observed.
pub const LAST_STEP_MISSING: &str = "last step missing";

struct RowState {
    label: String,
    bounds: Option<(f64, f64)>,
    accs: Vec<MetricsAccumulator>,
    scenes: u64,
    excluded: u64,
    missing_sum: f64,
    missing_max: f64,
    missing_min: f64,
}

impl RowState {
    fn new(label: String, bounds: Option<(f64, f64)>, accs: Vec<MetricsAccumulator>) -> Self {
        RowState {
            label,
            bounds,
            accs,
            scenes: 0,
            excluded: 0,
            missing_sum: 0.0,
            missing_max: 0.0,
            missing_min: f64::INFINITY,
        }
    }

    /// Counts the scenes of `batch` and their targets' missing shares.
    fn count(&mut self, batch: &Batch) {
        let l = batch.history_len;
        self.scenes += batch.num_scenes() as u64;
        for range in batch.scene_ranges() {
            let t = range.start;
            let missing = batch.observed[t * l..(t + 1) * l]
                .iter()
                .filter(|&&o| o == 0)
                .count();
            let share = missing as f64 / l as f64;
            self.missing_sum += share;
            self.missing_max = self.missing_max.max(share);
            self.missing_min = self.missing_min.min(share);
        }
    }

    /// Its lines of the table, one per model (`models`: their names).
    fn finish(&self, models: &[&str]) -> Result<Vec<EvalRow>> {
        models
            .iter()
            .enumerate()
            .map(|(m, model)| {
                Ok(EvalRow {
                    bucket: self.label.clone(),
                    bounds: self.bounds.map(|(lo, hi)| [lo, hi]),
                    model: model.to_string(),
                    scenes: self.scenes,
                    excluded: self.excluded,
                    missing_share_mean: if self.scenes > 0 {
                        self.missing_sum / self.scenes as f64
                    } else {
                        0.0
                    },
                    missing_share_min: if self.scenes > 0 {
                        self.missing_min
                    } else {
                        0.0
                    },
                    missing_share_max: self.missing_max,
                    metrics: if self.scenes > 0 && self.accs[m].scored_overall() {
                        Some(self.accs[m].finish()?)
                    } else {
                        None
                    },
                })
            })
            .collect()
    }
}

/// The values of the scenes `keep` of `[B, T, 2]` predictions or futures.
fn keep_scenes(values: &[f32], future_len: usize, keep: &[bool]) -> Vec<f32> {
    keep_rows(values, future_len * 2, keep)
}

/// The rows `keep` of `values`, `width` values a row (a `[B, T]` mask: `width` T).
fn keep_rows<V: Copy>(values: &[V], width: usize, keep: &[bool]) -> Vec<V> {
    values
        .chunks_exact(width)
        .zip(keep)
        .filter(|(_, &k)| k)
        .flat_map(|(v, _)| v.iter().copied())
        .collect()
}

/// Streams batches of scenes through the protocol; [`Evaluator::finish`] gives the table.
#[derive(Debug)]
pub struct Evaluator {
    opts: EvalOptions,
    models: Vec<Predictor>,
    history_len: usize,
    future_len: usize,
    rate_hz: f64,
    rows: Vec<RowState>,
    /// The "last step missing" row, pooled over `rows`.
    last_missing: RowState,
    pending: Option<Batch>,
    chunks: u64,
    scenes: u64,
    /// Scenes of the chunks evaluated so far (`scenes` less the pending ones).
    evaluated: u64,
}

impl std::fmt::Debug for RowState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RowState")
            .field("label", &self.label)
            .field("scenes", &self.scenes)
            .finish()
    }
}

impl Evaluator {
    /// An evaluator of `models` on scenes of `history_len` and `future_len` steps at
    /// `rate_hz`.
    pub fn new(
        opts: EvalOptions,
        models: Vec<Predictor>,
        history_len: usize,
        future_len: usize,
        rate_hz: f64,
    ) -> Result<Self> {
        if models.is_empty() {
            return Err(Error::Config("no model to evaluate".into()));
        }
        if opts.chunk_scenes == 0 {
            return Err(Error::Config("chunk_scenes must be at least 1".into()));
        }
        for &(lo, hi) in &opts.buckets {
            if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi && hi < 1.0) {
                return Err(Error::Config(format!(
                    "bucket ({lo}, {hi}]: expected 0 <= lo < hi < 1 (shares of the history)"
                )));
            }
        }
        for m in &models {
            if let Some(model) = m.model() {
                let c = model.config();
                if c.history_len != history_len || c.future_len != future_len {
                    return Err(Error::Input(format!(
                        "model `{}` has L = {}, T = {}; the scenes have L = {history_len}, T = {future_len}",
                        m.name(),
                        c.history_len,
                        c.future_len
                    )));
                }
            }
        }
        let mut rows = Vec::new();
        let mut labels: Vec<(String, Option<(f64, f64)>)> = Vec::new();
        if opts.as_observed {
            labels.push((AS_OBSERVED.to_string(), None));
        }
        for &(lo, hi) in &opts.buckets {
            labels.push((bucket_label(lo, hi), Some((lo, hi))));
        }
        if labels.is_empty() {
            return Err(Error::Config(
                "no rows: give buckets or the as-observed row".into(),
            ));
        }
        let accs = || {
            models
                .iter()
                .map(|_| {
                    MetricsAccumulator::new(
                        future_len,
                        rate_hz,
                        &opts.horizons_s,
                        opts.miss_threshold_m,
                    )
                })
                .collect::<Result<Vec<_>>>()
        };
        for (label, bounds) in labels {
            rows.push(RowState::new(label, bounds, accs()?));
        }
        let last_missing = RowState::new(LAST_STEP_MISSING.to_string(), None, accs()?);
        Ok(Evaluator {
            opts,
            models,
            history_len,
            future_len,
            rate_hz,
            rows,
            last_missing,
            pending: None,
            chunks: 0,
            scenes: 0,
            evaluated: 0,
        })
    }

    pub fn models(&self) -> &[Predictor] {
        &self.models
    }

    /// Scenes added so far.
    pub fn scenes(&self) -> u64 {
        self.scenes
    }

    /// Adds scenes (with their `future`); full chunks are evaluated at once.
    pub fn add(&mut self, batch: &Batch) -> Result<()> {
        self.add_with_progress(batch, &mut |_| {})
    }

    /// [`Evaluator::add`], calling `progress(evaluated)` (the scenes evaluated so far)
    /// after each chunk it evaluates.
    pub fn add_with_progress(
        &mut self,
        batch: &Batch,
        progress: &mut dyn FnMut(u64),
    ) -> Result<()> {
        batch.validate()?;
        if batch.history_len != self.history_len
            || batch.future_len != self.future_len
            || batch.future.is_none()
        {
            return Err(Error::Input(format!(
                "scenes with L = {}, T = {}{} cannot be evaluated with L = {}, T = {}",
                batch.history_len,
                batch.future_len,
                if batch.future.is_none() {
                    " and no ground truth"
                } else {
                    ""
                },
                self.history_len,
                self.future_len
            )));
        }
        if batch.num_scenes() == 0 {
            return Ok(());
        }
        self.scenes += batch.num_scenes() as u64;
        // Chunks of exactly `chunk_scenes`, across batch boundaries.
        let (c, n) = (self.opts.chunk_scenes, batch.num_scenes());
        let mut start = 0;
        if let Some(p) = self.pending.take() {
            let take = (c - p.num_scenes()).min(n);
            let merged = Batch::concat(vec![p, slice_scenes(batch, 0..take)])?;
            start = take;
            if merged.num_scenes() < c {
                self.pending = Some(merged);
                return Ok(());
            }
            self.run_chunk(&merged)?;
            progress(self.evaluated);
        }
        while n - start >= c {
            self.run_chunk(&slice_scenes(batch, start..start + c))?;
            progress(self.evaluated);
            start += c;
        }
        if start < n {
            self.pending = Some(slice_scenes(batch, start..n));
        }
        Ok(())
    }

    fn chunk_seed(&self, bounds: Option<(f64, f64)>, draw: usize) -> u64 {
        // `uniform` keeps the release's stream names (and so its masks).
        let rule = match self.opts.pattern {
            HidePattern::Uniform => self.opts.rule.to_string(),
            p => format!("{}/{p}", self.opts.rule),
        };
        let mut name = match bounds {
            Some((lo, hi)) => format!("eval/{rule}/{lo}/{hi}/chunk{}", self.chunks),
            None => format!("eval/observed/chunk{}", self.chunks),
        };
        // The first draw keeps the single draw's stream, and so its masks.
        if draw > 0 {
            let _ = write!(name, "/draw{draw}");
        }
        SplitMix64::named(self.opts.seed, &name).next_u64()
    }

    fn run_chunk(&mut self, chunk: &Batch) -> Result<()> {
        for r in 0..self.rows.len() {
            let draws = match self.rows[r].bounds {
                Some(_) => self.opts.draws.max(1),
                None => 1,
            };
            for draw in 0..draws {
                self.run_draw(chunk, r, draw)?;
            }
        }
        self.chunks += 1;
        self.evaluated += chunk.num_scenes() as u64;
        Ok(())
    }

    /// One hidden copy of `chunk` for row `r`, predicted by every model and scored.
    fn run_draw(&mut self, chunk: &Batch, r: usize, draw: usize) -> Result<()> {
        let pattern = self.opts.pattern;
        let bounds = self.rows[r].bounds;
        let seed = self.chunk_seed(bounds, draw);
        let mut masked = chunk.clone();
        let mut masked = match bounds {
            None => masked,
            Some((lo, hi)) => match self.opts.rule {
                MaskRule::Released => {
                    masking::mask_targets_released(&mut masked, lo, hi, pattern, seed);
                    masked
                }
                MaskRule::Exact => {
                    let m = masking::mask_targets_exact(&mut masked, lo, hi, pattern, seed);
                    let keep: Vec<bool> = m.iter().map(Option::is_some).collect();
                    let excluded = keep.iter().filter(|k| !**k).count() as u64;
                    self.rows[r].excluded += excluded;
                    if excluded > 0 {
                        select_scenes(&masked, &keep)
                    } else {
                        masked
                    }
                }
            },
        };
        if masked.num_scenes() == 0 {
            return Ok(());
        }
        self.opts.origin.apply(&mut masked)?;
        self.rows[r].count(&masked);
        let last = origin::last_step_missing(&masked);
        let any_last = last.contains(&true);
        if any_last {
            self.last_missing.count(&select_scenes(&masked, &last));
        }
        let future = masked.future.as_deref().unwrap_or(&[]);
        let known = masked.future_observed.as_deref();
        let t = self.future_len;
        let known_last = known.map(|k| keep_rows(k, t, &last));
        for (m, model) in self.models.iter().enumerate() {
            let pred = model.predict(&masked, t)?;
            self.rows[r].accs[m].add_known(&pred, future, known)?;
            if any_last {
                self.last_missing.accs[m].add_known(
                    &keep_scenes(&pred, t, &last),
                    &keep_scenes(future, t, &last),
                    known_last.as_deref(),
                )?;
            }
        }
        Ok(())
    }

    /// Evaluates what is left and returns the table.
    pub fn finish(mut self) -> Result<EvalTable> {
        if let Some(p) = self.pending.take() {
            self.run_chunk(&p)?;
        }
        if self.scenes == 0 {
            return Err(Error::Input("no scenes were evaluated".into()));
        }
        let names: Vec<&str> = self.models.iter().map(Predictor::name).collect();
        let mut rows = Vec::new();
        for row in self.rows.iter().chain([&self.last_missing]) {
            rows.extend(row.finish(&names)?);
        }
        Ok(EvalTable {
            rule: self.opts.rule,
            rule_description: self.opts.rule.description().to_string(),
            pattern: self.opts.pattern,
            pattern_description: self.opts.pattern.description().to_string(),
            origin: self.opts.origin,
            origin_description: self.opts.origin.description().to_string(),
            seed: self.opts.seed,
            draws: self.opts.draws.max(1),
            preset: None,
            rate_hz: self.rate_hz,
            history_len: self.history_len,
            future_len: self.future_len,
            horizons_s: self.opts.horizons_s.clone(),
            miss_threshold_m: self.opts.miss_threshold_m,
            chunk_scenes: self.opts.chunk_scenes,
            scenes: self.scenes,
            models: self.models.iter().map(|m| m.name().to_string()).collect(),
            inputs: Vec::new(),
            rows,
        })
    }
}

/// The table of predictions made elsewhere (`[B, T, 2]` in the scenes' frames, for
/// example by another implementation) against the ground truth of `batch`: the
/// "as observed" row (the hiding must happen before predicting) and the "last step
/// missing" row of its scenes whose target's last step is not observed.
pub fn evaluate_predictions(
    batch: &Batch,
    name: &str,
    prediction: &[f32],
    opts: &EvalOptions,
    rate_hz: f64,
) -> Result<EvalTable> {
    batch.validate()?;
    let Some(future) = batch.future.as_deref() else {
        return Err(Error::Input(
            "the batch has no ground truth (`future`)".into(),
        ));
    };
    if prediction.len() != future.len() {
        return Err(Error::Input(format!(
            "{} predicted values for {} scenes of T = {} ({} values)",
            prediction.len(),
            batch.num_scenes(),
            batch.future_len,
            future.len()
        )));
    }
    let t = batch.future_len;
    let acc = || {
        MetricsAccumulator::new(t, rate_hz, &opts.horizons_s, opts.miss_threshold_m)
            .map(|a| vec![a])
    };
    let known = batch.future_observed.as_deref();
    let mut observed = RowState::new(AS_OBSERVED.into(), None, acc()?);
    observed.count(batch);
    observed.accs[0].add_known(prediction, future, known)?;
    let mut last_missing = RowState::new(LAST_STEP_MISSING.into(), None, acc()?);
    let last = origin::last_step_missing(batch);
    if last.contains(&true) {
        last_missing.count(&select_scenes(batch, &last));
        last_missing.accs[0].add_known(
            &keep_scenes(prediction, t, &last),
            &keep_scenes(future, t, &last),
            known.map(|k| keep_rows(k, t, &last)).as_deref(),
        )?;
    }
    let mut rows = observed.finish(&[name])?;
    rows.extend(last_missing.finish(&[name])?);
    let not_applied = "not applied (predictions were given: the scenes are evaluated as observed)";
    Ok(EvalTable {
        rule: opts.rule,
        rule_description: not_applied.into(),
        pattern: opts.pattern,
        pattern_description: not_applied.into(),
        origin: opts.origin,
        origin_description:
            "not applied (predictions were given: the scenes keep their own frames)".into(),
        seed: opts.seed,
        draws: 1,
        preset: None,
        rate_hz,
        history_len: batch.history_len,
        future_len: t,
        horizons_s: opts.horizons_s.clone(),
        miss_threshold_m: opts.miss_threshold_m,
        chunk_scenes: opts.chunk_scenes,
        scenes: batch.num_scenes() as u64,
        models: vec![name.to_string()],
        inputs: Vec::new(),
        rows,
    })
}

/// One (row, model) of the table.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalRow {
    /// `as observed` or the bucket's label, `(0,30%]`.
    pub bucket: String,
    /// `[lo, hi]` of the bucket; absent for the as-observed row.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bounds: Option<[f64; 2]>,
    pub model: String,
    /// Scenes in this row.
    pub scenes: u64,
    /// Scenes left out (exact rule: real gaps already beyond the bucket).
    pub excluded: u64,
    /// Missing share of the targets' histories after hiding (real gaps included).
    pub missing_share_mean: f64,
    pub missing_share_min: f64,
    pub missing_share_max: f64,
    /// Absent when the row has no scene.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub metrics: Option<MetricsReport>,
}

/// The result of `mtft eval`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalTable {
    pub rule: MaskRule,
    pub rule_description: String,
    pub pattern: HidePattern,
    pub pattern_description: String,
    pub origin: Origin,
    pub origin_description: String,
    pub seed: u64,
    /// Hidden copies of each scene in every bucket row ([`EvalOptions::draws`]); a row's
    /// `scenes` counts copies.
    pub draws: usize,
    /// Set by the caller.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<String>,
    pub rate_hz: f64,
    pub history_len: usize,
    pub future_len: usize,
    pub horizons_s: Vec<f64>,
    pub miss_threshold_m: f64,
    pub chunk_scenes: usize,
    /// Scenes evaluated (before any exclusion).
    pub scenes: u64,
    pub models: Vec<String>,
    /// Set by the caller: the inputs, as given.
    pub inputs: Vec<String>,
    pub rows: Vec<EvalRow>,
}

fn secs(s: f64) -> String {
    if s.fract() == 0.0 {
        format!("{} s", s as i64)
    } else {
        format!("{s} s")
    }
}

impl EvalTable {
    /// The table as the paper prints it: rows buckets x models; RMSE columns per horizon,
    /// then ADE, FDE and MR over the whole future. Fixed decimals: the same numbers always
    /// print the same.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        let whole = self.future_len as f64 / self.rate_hz;
        let _ = writeln!(
            s,
            "{} scenes{}, {} Hz, L = {}, T = {} ({} ahead), seed {}{}",
            self.scenes,
            self.preset
                .as_ref()
                .map(|p| format!(" ({p} preset)"))
                .unwrap_or_default(),
            self.rate_hz,
            self.history_len,
            self.future_len,
            secs(whole),
            self.seed,
            if self.draws > 1 {
                format!(", {} hiding draws per scene and bucket, pooled", self.draws)
            } else {
                String::new()
            }
        );
        let _ = writeln!(s, "rule {}: {}", self.rule, self.rule_description);
        let _ = writeln!(s, "pattern {}: {}", self.pattern, self.pattern_description);
        let _ = writeln!(s, "origin {}: {}", self.origin, self.origin_description);
        let _ = writeln!(
            s,
            "{LAST_STEP_MISSING}: the scenes of the rows above whose target's last history step \
             is not observed (hidden or a real gap), pooled"
        );
        let bw = self
            .rows
            .iter()
            .map(|r| r.bucket.len())
            .max()
            .unwrap_or(6)
            .max(7);
        let mw = self
            .rows
            .iter()
            .map(|r| r.model.len())
            .max()
            .unwrap_or(5)
            .max(5);
        let head = |s: &mut String, cols: &[String]| {
            let _ = write!(
                s,
                "{:<bw$}  {:<mw$}  {:>6}  {:>8}",
                "missing", "model", "scenes", "missing%"
            );
            for c in cols {
                let _ = write!(s, "  {c:>7}");
            }
            s.push('\n');
        };
        let prefix = |s: &mut String, r: &EvalRow| {
            let _ = write!(
                s,
                "{:<bw$}  {:<mw$}  {:>6}  {:>8.1}",
                r.bucket,
                r.model,
                r.scenes,
                100.0 * r.missing_share_mean
            );
        };
        let cols: Vec<String> = self.horizons_s.iter().map(|&h| secs(h)).collect();
        type Pick = fn(&crate::eval::metrics::HorizonMetrics) -> f64;
        let tables: [(&str, Pick); 5] = [
            ("Paper RMSE (m): cumulative over the first k seconds, per coordinate", |m| m.paper_rmse),
            ("Per-step RMSE (m): Euclidean error at k seconds (CS-LSTM convention)", |m| m.per_step_rmse),
            ("ADE (m) over the first k seconds (the paper's Table II, IArgoverse rows)", |m| m.ade),
            ("FDE (m) at k seconds", |m| m.fde),
            ("MR at k seconds: share of scenes whose error at k seconds exceeds the miss threshold", |m| m.miss_rate),
        ];
        for (title, pick) in tables {
            let _ = writeln!(s, "\n{title}");
            head(&mut s, &cols);
            for r in &self.rows {
                prefix(&mut s, r);
                for &h in &self.horizons_s {
                    match r.metrics.as_ref().and_then(|m| m.at(h)) {
                        Some(m) => {
                            let _ = write!(s, "  {:>7.3}", pick(m));
                        }
                        None => {
                            let _ = write!(s, "  {:>7}", "-");
                        }
                    }
                }
                s.push('\n');
            }
        }
        let _ = writeln!(
            s,
            "\nADE, FDE (m) and MR (share with FDE > {} m) over the whole {} future",
            self.miss_threshold_m,
            secs(whole)
        );
        head(&mut s, &["ADE".into(), "FDE".into(), "MR".into()]);
        for r in &self.rows {
            prefix(&mut s, r);
            match &r.metrics {
                Some(m) => {
                    let _ = write!(
                        s,
                        "  {:>7.3}  {:>7.3}  {:>7.3}",
                        m.overall.ade, m.overall.fde, m.overall.miss_rate
                    );
                }
                None => {
                    let _ = write!(s, "  {:>7}  {:>7}  {:>7}", "-", "-", "-");
                }
            }
            s.push('\n');
        }
        let incomplete = |r: &EvalRow| {
            r.metrics.as_ref().is_some_and(|m| {
                m.overall.samples < r.scenes
                    || m.horizons
                        .iter()
                        .any(|h| h.metrics.is_some_and(|x| x.samples < r.scenes))
            })
        };
        if self.rows.iter().any(incomplete) {
            let _ = writeln!(
                s,
                "\nScored: targets whose truth is known at k seconds (incomplete futures; \
                 ADE over their known steps), then at the whole future"
            );
            let mut cols = cols.clone();
            cols.push("all".into());
            head(&mut s, &cols);
            for r in &self.rows {
                prefix(&mut s, r);
                let at = |h: f64| r.metrics.as_ref().and_then(|m| m.at(h)).map(|m| m.samples);
                let overall = r.metrics.as_ref().map(|m| m.overall.samples);
                for n in self.horizons_s.iter().map(|&h| at(h)).chain([overall]) {
                    let _ = write!(s, "  {:>7}", n.map_or("-".to_string(), |n| n.to_string()));
                }
                s.push('\n');
            }
        }
        if self.rows.iter().any(|r| r.excluded > 0) {
            let _ = writeln!(s, "\nexcluded (real gaps beyond the bucket):");
            let mut seen = Vec::new();
            for r in &self.rows {
                if r.excluded > 0 && !seen.contains(&&r.bucket) {
                    seen.push(&r.bucket);
                    let _ = writeln!(s, "  {}: {} scenes", r.bucket, r.excluded);
                }
            }
        }
        s
    }

    /// One line per (row, model): `bucket,bucket_lo,bucket_hi,rule,pattern,origin,seed,draws,model,scenes,
    /// excluded,missing_share_mean,_min,_max,paper_rmse_1s,...,per_step_rmse_1s,...,
    /// ade_1s,...,fde_1s,...,mr_1s,...,ade,fde,mr,scored_1s,...,scored` (ade, fde, mr over the
    /// whole future; scored: the targets whose truth is known at that horizon's last step). `bucket` is the paper's label (quoted: it holds a comma), `bucket_lo`
    /// and `bucket_hi` its shares (empty for the as-observed and last-step-missing rows). Full precision; empty
    /// cells where a row has no scene or a horizon is beyond the future.
    pub fn to_csv(&self) -> String {
        let mut s = String::new();
        let tag = |h: f64| {
            if h.fract() == 0.0 {
                format!("{}s", h as i64)
            } else {
                format!("{h}s")
            }
        };
        s.push_str("bucket,bucket_lo,bucket_hi,rule,pattern,origin,seed,draws,model,scenes,excluded,missing_share_mean,missing_share_min,missing_share_max");
        for &h in &self.horizons_s {
            let _ = write!(s, ",paper_rmse_{}", tag(h));
        }
        for name in ["per_step_rmse", "ade", "fde", "mr"] {
            for &h in &self.horizons_s {
                let _ = write!(s, ",{name}_{}", tag(h));
            }
        }
        s.push_str(",ade,fde,mr");
        for &h in &self.horizons_s {
            let _ = write!(s, ",scored_{}", tag(h));
        }
        s.push_str(",scored\n");
        for r in &self.rows {
            let (lo, hi) = match r.bounds {
                Some([lo, hi]) => (lo.to_string(), hi.to_string()),
                None => (String::new(), String::new()),
            };
            let _ = write!(
                s,
                "{},{lo},{hi},{},{},{},{},{},{},{},{},{},{},{}",
                csv_field(&r.bucket),
                self.rule,
                self.pattern,
                self.origin,
                self.seed,
                self.draws,
                csv_field(&r.model),
                r.scenes,
                r.excluded,
                r.missing_share_mean,
                r.missing_share_min,
                r.missing_share_max
            );
            type Pick = fn(&crate::eval::metrics::HorizonMetrics) -> f64;
            let picks: [Pick; 5] = [
                |m| m.paper_rmse,
                |m| m.per_step_rmse,
                |m| m.ade,
                |m| m.fde,
                |m| m.miss_rate,
            ];
            for pick in picks {
                for &h in &self.horizons_s {
                    match r.metrics.as_ref().and_then(|m| m.at(h)) {
                        Some(m) => {
                            let _ = write!(s, ",{}", pick(m));
                        }
                        None => s.push(','),
                    }
                }
            }
            match &r.metrics {
                Some(m) => {
                    let _ = write!(
                        s,
                        ",{},{},{}",
                        m.overall.ade, m.overall.fde, m.overall.miss_rate
                    );
                }
                None => s.push_str(",,,"),
            }
            // Targets scored at each horizon and over the whole future (their truth known
            // at its last step).
            for &h in &self.horizons_s {
                match r.metrics.as_ref().and_then(|m| m.at(h)) {
                    Some(m) => {
                        let _ = write!(s, ",{}", m.samples);
                    }
                    None => s.push(','),
                }
            }
            match &r.metrics {
                Some(m) => {
                    let _ = writeln!(s, ",{}", m.overall.samples);
                }
                None => s.push_str(",\n"),
            }
        }
        s
    }

    /// Pretty JSON of the whole table (metrics reports included).
    pub fn to_json(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).unwrap_or_default();
        s.push('\n');
        s
    }
}

/// A text field of a CSV output (an id, a recording or model name; never a number
/// column): quoted when it needs it, and defused for spreadsheets. A cell that starts
/// with `=`, `+`, `-`, `@`, a tab or a carriage return is a formula to Excel, LibreOffice
/// and Sheets, so one that is not a plain number (`-7` stays `-7`) is written with a
/// leading `'`, which they take as "text" (docs/formats.md).
pub(crate) fn csv_field(s: &str) -> String {
    let defused;
    let s = if s.starts_with(['=', '+', '-', '@', '\t', '\r']) && !plain_number(s) {
        defused = format!("'{s}");
        defused.as_str()
    } else {
        s
    };
    if s.contains([',', '"', '\n', '\r']) || s.starts_with(' ') || s.ends_with(' ') {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// `-12`, `+3.5`, `-1e-3`: a sign, digits, an optional fraction and exponent (what a
/// spreadsheet reads as a number, not a formula).
fn plain_number(s: &str) -> bool {
    let b = s.as_bytes();
    let mut i = usize::from(matches!(b.first(), Some(b'+' | b'-')));
    let digits = |i: &mut usize| {
        let start = *i;
        while b.get(*i).is_some_and(u8::is_ascii_digit) {
            *i += 1;
        }
        *i > start
    };
    let mut any = digits(&mut i);
    if b.get(i) == Some(&b'.') {
        i += 1;
        any |= digits(&mut i);
    }
    if !any {
        return false;
    }
    if matches!(b.get(i), Some(b'e' | b'E')) {
        i += 1;
        if matches!(b.get(i), Some(b'+' | b'-')) {
            i += 1;
        }
        if !digits(&mut i) {
            return false;
        }
    }
    i == b.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Straight lines at 1 m per step along x: CV is exact, with any gaps.
    fn straight(scenes: usize, l: usize, t: usize) -> Batch {
        let mut b = Batch {
            history_len: l,
            future_len: t,
            future: Some(Vec::new()),
            ..Batch::default()
        };
        for s in 0..scenes {
            let v = 1.0 + s as f32 * 0.1;
            for i in 0..l {
                b.history.extend([(i as f32 - (l - 1) as f32) * v, 0.0]);
                b.observed.push(1);
            }
            b.scene_sizes.push(1);
            for k in 1..=t {
                b.future.as_mut().unwrap().extend([k as f32 * v, 0.0]);
            }
        }
        b
    }

    fn cv(rate: f64) -> Predictor {
        Predictor::Baseline {
            kind: BaselineKind::Cv,
            rate_hz: rate,
        }
    }

    #[test]
    fn a_large_batch_is_predicted_a_piece_at_a_time_with_progress() {
        let b = straight(2 * PREDICT_CHUNK + 10, 8, 5);
        let mut calls = Vec::new();
        let pred = cv(5.0)
            .predict_with_progress(&b, 5, &mut |done, total| calls.push((done, total)))
            .unwrap();
        let n = b.num_scenes();
        assert_eq!(
            calls,
            [(PREDICT_CHUNK, n), (2 * PREDICT_CHUNK, n), (n, n)],
            "one call per piece"
        );
        // CV is exact on straight lines: every piece landed in its place.
        assert_eq!(pred.len(), n * 5 * 2);
        for (p, f) in pred.iter().zip(b.future.as_ref().unwrap()) {
            assert!((p - f).abs() < 1e-4, "{p} vs {f}");
        }
    }

    #[test]
    fn the_evaluator_reports_each_chunk_it_evaluates() {
        let opts = EvalOptions {
            chunk_scenes: 4,
            ..EvalOptions::paper(5, 5.0)
        };
        let mut e = Evaluator::new(opts, vec![cv(5.0)], 8, 5, 5.0).unwrap();
        let mut seen = Vec::new();
        e.add_with_progress(&straight(6, 8, 5), &mut |done| seen.push(done))
            .unwrap();
        e.add_with_progress(&straight(7, 8, 5), &mut |done| seen.push(done))
            .unwrap();
        // 13 scenes: chunks end at 4, 8 (2 pending + 2 new) and 12; one is pending.
        assert_eq!(seen, [4, 8, 12]);
        assert_eq!(e.scenes(), 13);
        assert_eq!(e.finish().unwrap().scenes, 13);
    }

    #[test]
    fn labels_and_horizons() {
        assert_eq!(bucket_label(0.0, 0.3), "(0,30%]");
        assert_eq!(bucket_label(0.3, 0.6), "(30,60%]");
        assert_eq!(bucket_label(0.25, 0.5), "(25,50%]");
        assert_eq!(default_horizons(25, 5.0), vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(default_horizons(30, 10.0), vec![1.0, 2.0, 3.0]);
        assert_eq!("exact".parse::<MaskRule>().unwrap(), MaskRule::Exact);
        assert!("x".parse::<MaskRule>().is_err());
    }

    #[test]
    fn cv_is_exact_on_straight_lines_in_every_row() {
        for origin in [Origin::Current, Origin::LastObserved] {
            for pattern in [HidePattern::Uniform, HidePattern::Trailing] {
                let opts = EvalOptions {
                    chunk_scenes: 3,
                    origin,
                    pattern,
                    ..EvalOptions::paper(25, 5.0)
                };
                let mut e = Evaluator::new(opts, vec![cv(5.0)], 15, 25, 5.0).unwrap();
                e.add(&straight(7, 15, 25)).unwrap();
                let table = e.finish().unwrap();
                assert_eq!(table.rows.len(), 5);
                for r in &table.rows[..4] {
                    assert_eq!(r.scenes, 7);
                }
                let last = &table.rows[4];
                assert_eq!(last.bucket, LAST_STEP_MISSING);
                assert!(last.scenes > 0 && last.scenes <= 3 * 7, "{last:?}");
                if pattern == HidePattern::Trailing {
                    // Only the released "(0,30%]" row may draw k = 0.
                    assert!(last.scenes >= 2 * 7, "{last:?}");
                }
                // (f32 rounding of the re-centred positions: some 1e-5 m.)
                for r in &table.rows {
                    let m = r.metrics.as_ref().unwrap();
                    assert!(m.overall.ade < 1e-4 && m.overall.fde < 1e-4, "{r:?}");
                }
                // Released rule at L = 15: (0,30%] hides 0..=3 steps, (60,90%] 9..=12.
                assert!(table.rows[1].missing_share_max <= 3.0 / 15.0 + 1e-12);
                assert!(table.rows[3].missing_share_min >= 9.0 / 15.0 - 1e-12);
                let text = table.to_text();
                assert!(text.contains("(60,90%]") && text.contains(&format!("origin {origin}")));
            }
        }
    }

    #[test]
    fn chunking_by_scenes_not_by_batches() {
        let b = straight(10, 15, 25);
        let run = |parts: &[Range<usize>]| {
            let opts = EvalOptions {
                chunk_scenes: 4,
                rule: MaskRule::Exact,
                ..EvalOptions::paper(25, 5.0)
            };
            let mut e = Evaluator::new(opts, vec![cv(5.0)], 15, 25, 5.0).unwrap();
            for p in parts {
                e.add(&slice_scenes(&b, p.clone())).unwrap();
            }
            e.finish().unwrap().to_csv()
        };
        assert_eq!(run(&[0..5, 5..10]), run(&[0..3, 3..4, 4..10]));
    }

    #[test]
    fn exact_rule_excludes_scenes_beyond_the_bucket() {
        let mut b = straight(2, 10, 5);
        // Scene 1's target misses 5 of 10 steps: it cannot be in (0,30%].
        for i in 0..5 {
            b.observed[10 + i] = 0;
        }
        let opts = EvalOptions {
            rule: MaskRule::Exact,
            buckets: vec![(0.0, 0.3)],
            as_observed: false,
            horizons_s: vec![1.0],
            ..EvalOptions::paper(5, 5.0)
        };
        let mut e = Evaluator::new(opts, vec![cv(5.0)], 10, 5, 5.0).unwrap();
        e.add(&b).unwrap();
        let t = e.finish().unwrap();
        assert_eq!((t.rows[0].scenes, t.rows[0].excluded), (1, 1));
        assert!(t.rows[0].missing_share_max <= 0.3 + 1e-12 && t.rows[0].missing_share_min > 0.0);
    }

    #[test]
    fn select_keeps_the_right_rows() {
        let b = Batch {
            history: (0..(1 + 2 + 1) * 2 * 2).map(|v| v as f32).collect(),
            observed: vec![1; 8],
            scene_sizes: vec![1, 2, 1],
            history_len: 2,
            future: Some((0..3 * 2).map(|v| v as f32).collect()),
            future_len: 1,
            ..Batch::default()
        };
        let s = select_scenes(&b, &[false, true, false]);
        assert_eq!(s.scene_sizes, vec![2]);
        assert_eq!(s.history, (4..12).map(|v| v as f32).collect::<Vec<_>>());
        assert_eq!(s.future.unwrap(), vec![2.0, 3.0]);
    }

    #[test]
    fn formula_cells_are_defused_and_numbers_kept() {
        for (cell, out) in [
            ("=HYPERLINK(\"x\")", "\"'=HYPERLINK(\"\"x\"\")\""),
            ("@SUM(A1)", "'@SUM(A1)"),
            ("+cmd|' /C calc'!A0", "'+cmd|' /C calc'!A0"),
            ("-2+3", "'-2+3"),
            ("\tx", "'\tx"),
            ("-7", "-7"),
            ("+1.5e-3", "+1.5e-3"),
            ("-", "'-"),
            ("7", "7"),
            ("a=b", "a=b"),
        ] {
            assert_eq!(csv_field(cell), out, "{cell}");
        }
    }
}
