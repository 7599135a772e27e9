//! Live forecasting: frames of tracks in, one at a time; forecasts at the latest frame out.
//!
//! A [`Forecaster`] keeps, for each track, the observations that the next forecast can
//! use and nothing older: the samples from `t - (L-1) dt - tolerance` on (`t` the latest
//! frame's time), plus the newest sample before that, which the resampler may need to
//! interpolate the window's first step. A track not mentioned for that long is dropped,
//! so memory depends on the tracks of the last window, never on how long the stream has
//! run. Gaps need nothing: a step without a sample is a missing step, as in a log.
//!
//! A forecast hands the kept samples to the scene builder as a recording of its own and
//! builds the scenes of `mtft predict --at t` ([`crate::data::scene::build_scenes`]:
//! same resampling, targets, neighbours and frames; targets `all`, or the ids asked for,
//! with at least `min_history` observed steps in the window). The numbers are therefore
//! those of `mtft predict --at t` on the log up to that frame. That includes the frame
//! period behind the resampling tolerance and the longest interpolated gap: a log's is
//! the median interval between consecutive samples of its tracks, so the forecaster
//! counts every interval it has seen (a count per distinct value, at most
//! [`MAX_INTERVALS`] values; beyond that a new value counts as its nearest neighbour).
//! What it cannot count is the interval across a track's absence longer than a window,
//! since the track is forgotten; [`StreamOptions::frame_period`] pins the period instead.
//!
//! Frames are checked before anything is kept ([`Forecaster::update`]): a frame not newer
//! than the last one, an id twice in one frame, or a non-finite or out-of-range position
//! is refused whole, and the forecaster is left as it was.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};

use crate::data::readers::mcap::{TrackFrame, TrackObject};
use crate::data::resample::SAME_TIME;
use crate::data::scene::{self, BuildOptions, FutureRule, PredictionTime, TargetRule};
use crate::data::{Format, Recording, Track, IDENTITY, MAX_COORD, NO_LANE};
use crate::error::{Error, Result};
use crate::eval::Predictor;
use crate::output::Predictions;

/// How a [`Forecaster`] builds its scenes.
#[derive(Clone, Debug)]
pub struct StreamOptions {
    /// The scene builder's options (preset, L, T, neighbour rule, `min_history`,
    /// resampling overrides); targets, future and prediction times are the stream's own.
    pub build: BuildOptions,
    /// The log's frame period in seconds; `None`: the median interval between consecutive
    /// samples of a track, over every sample seen (as a log's).
    pub frame_period: Option<f64>,
    /// Name of the recording in the predictions (`mtft.PredictionFrame.recording`).
    pub recording: String,
}

impl StreamOptions {
    pub fn new(build: BuildOptions) -> Self {
        StreamOptions {
            build,
            frame_period: None,
            recording: "stream".into(),
        }
    }
}

/// Why a frame was refused (nothing of it was kept).
#[derive(Clone, Debug, PartialEq)]
pub enum FrameError {
    /// The frame's time is NaN or infinite.
    BadTime(f64),
    /// The frame is not newer than the last one kept.
    NotNewer { time: f64, last: f64 },
    /// An id appears twice in the frame.
    DuplicateId(String),
    /// A position (or size) is NaN, infinite or out of range.
    BadValue {
        id: String,
        what: &'static str,
        value: f64,
    },
}

impl std::fmt::Display for FrameError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FrameError::BadTime(t) => write!(f, "the frame's time {t} is not a finite number"),
            FrameError::NotNewer { time, last } => write!(
                f,
                "the frame at {time} s is not newer than the last frame ({last} s)"
            ),
            FrameError::DuplicateId(id) => write!(f, "track `{id}` appears twice in the frame"),
            FrameError::BadValue { id, what, value } => write!(
                f,
                "track `{id}`: {what} {value} is not a finite coordinate within {MAX_COORD:e} m"
            ),
        }
    }
}

impl std::error::Error for FrameError {}

/// Distinct sample intervals counted for the frame period (module doc).
pub const MAX_INTERVALS: usize = 1 << 16;

/// Counts of the intervals between consecutive samples of a track, for their median.
#[derive(Clone, Debug, Default)]
struct Intervals {
    /// Bits of a positive f64 (ordered as the values) -> count.
    counts: BTreeMap<u64, u64>,
    total: u64,
}

impl Intervals {
    fn add(&mut self, d: f64) {
        let mut key = d.to_bits();
        if self.counts.len() >= MAX_INTERVALS && !self.counts.contains_key(&key) {
            let below = self.counts.range(..key).next_back().map(|(&k, _)| k);
            let above = self.counts.range(key..).next().map(|(&k, _)| k);
            let dist = |k: u64| (f64::from_bits(k) - d).abs();
            key = match (below, above) {
                (Some(b), Some(a)) => {
                    if dist(b) <= dist(a) {
                        b
                    } else {
                        a
                    }
                }
                (Some(k), None) | (None, Some(k)) => k,
                (None, None) => key,
            };
        }
        *self.counts.entry(key).or_insert(0) += 1;
        self.total += 1;
    }

    /// The element at index `total / 2` in sorted order, as the readers' median.
    fn median(&self) -> Option<f64> {
        let mid = self.total / 2;
        let mut seen = 0;
        for (&k, &c) in &self.counts {
            seen += c;
            if seen > mid {
                return Some(f64::from_bits(k));
            }
        }
        None
    }
}

#[derive(Clone, Copy, Debug)]
struct Sample {
    t: f64,
    x: f64,
    y: f64,
    lane: i32,
}

/// One track's kept observations and what the log would say about it.
#[derive(Clone, Debug)]
struct TrackBuffer {
    id: String,
    kind: String,
    target: bool,
    direction: i8,
    axes: [f64; 4],
    size: Option<[f64; 2]>,
    /// Time of the last frame that named it (with or without a position).
    last_seen: f64,
    samples: VecDeque<Sample>,
}

/// What [`Forecaster::forecast`] returns: the time and the predictions in the log frame.
#[derive(Clone, Debug)]
pub struct Forecast {
    /// The prediction time: the latest frame's time.
    pub time: f64,
    /// One scene per forecast target (in track order), every model, log frame, metres.
    pub predictions: Predictions,
}

/// Counts over a forecaster's life.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StreamStats {
    /// Frames kept.
    pub frames: u64,
    /// Tracks dropped after a window without a frame naming them.
    pub dropped_tracks: u64,
    /// Samples dropped from the front of full buffers ([`Forecaster::capacity`]).
    pub overflowed_samples: u64,
}

/// Keeps the recent observations of a stream of frames and forecasts at the latest one
/// (module doc).
#[derive(Debug)]
pub struct Forecaster {
    opts: StreamOptions,
    predictors: Vec<Predictor>,
    /// By serial: the order of first appearance, which is the log's track order.
    tracks: BTreeMap<u64, TrackBuffer>,
    serials: HashMap<String, u64>,
    next_serial: u64,
    latest: Option<f64>,
    capacity: usize,
    intervals: Intervals,
    stats: StreamStats,
}

impl Forecaster {
    /// A forecaster for `predictors` (one or more; their L and T must be those of
    /// `opts.build`, as for `mtft predict`).
    pub fn new(predictors: Vec<Predictor>, opts: StreamOptions) -> Result<Self> {
        opts.build.validate().map_err(Error::Config)?;
        if predictors.is_empty() {
            return Err(Error::Config(
                "a forecaster needs at least one model".into(),
            ));
        }
        let b = &opts.build;
        for p in &predictors {
            if let Some(m) = p.model() {
                let c = m.config();
                if (c.history_len, c.future_len) != (b.history_len, b.future_len) {
                    return Err(Error::Config(format!(
                        "model `{}` has L = {}, T = {}, the stream's scenes L = {}, T = {}",
                        p.name(),
                        c.history_len,
                        c.future_len,
                        b.history_len,
                        b.future_len
                    )));
                }
            }
        }
        if let Some(p) = opts.frame_period {
            if !(p.is_finite() && p > 0.0) {
                return Err(Error::Config(format!(
                    "frame period must be a positive number of seconds, got {p}"
                )));
            }
        }
        // A generous bound on the samples of one window: 32 per grid step.
        let capacity = 32 * (b.history_len + 2);
        Ok(Forecaster {
            opts,
            predictors,
            tracks: BTreeMap::new(),
            serials: HashMap::new(),
            next_serial: 0,
            latest: None,
            capacity,
            intervals: Intervals::default(),
            stats: StreamStats::default(),
        })
    }

    pub fn options(&self) -> &StreamOptions {
        &self.opts
    }

    pub fn predictors(&self) -> &[Predictor] {
        &self.predictors
    }

    /// The time of the latest frame kept.
    pub fn latest_time(&self) -> Option<f64> {
        self.latest
    }

    /// Tracks kept now (named by a frame within the window).
    pub fn num_tracks(&self) -> usize {
        self.tracks.len()
    }

    /// Samples kept now, over all tracks.
    pub fn num_samples(&self) -> usize {
        self.tracks.values().map(|t| t.samples.len()).sum()
    }

    /// Most samples a track keeps; beyond it the oldest go (counted in
    /// [`StreamStats::overflowed_samples`]). Only a stream sampled far above the preset's
    /// rate fills it.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn stats(&self) -> StreamStats {
        self.stats
    }

    /// Samples older than this are not needed (module doc).
    fn cutoff(&self, now: f64) -> f64 {
        let b = &self.opts.build;
        let dt = b.dt();
        let tol = b.tolerance.unwrap_or(0.0).max(0.25 * dt);
        now - (b.history_len as f64 - 1.0) * dt - tol - SAME_TIME
    }

    /// Adds one frame: positions `[x, y]` of the tracks `ids` at `time` (seconds, metres).
    pub fn update(
        &mut self,
        time: f64,
        ids: &[String],
        xy: &[[f64; 2]],
    ) -> std::result::Result<(), FrameError> {
        let objects: Vec<TrackObject> = ids
            .iter()
            .zip(xy)
            .map(|(id, p)| TrackObject {
                id: id.clone(),
                xy: Some(*p),
                kind: None,
                size: None,
                lane: None,
                target: false,
                direction: None,
                axes: None,
            })
            .collect();
        self.update_frame(&TrackFrame {
            timestamp: time,
            objects,
        })
    }

    /// Adds one `mtft.TrackFrame` (objects without a position only keep their track
    /// alive). A refused frame changes nothing.
    pub fn update_frame(&mut self, frame: &TrackFrame) -> std::result::Result<(), FrameError> {
        let time = frame.timestamp;
        if !time.is_finite() {
            return Err(FrameError::BadTime(time));
        }
        if let Some(last) = self.latest {
            if time <= last + SAME_TIME {
                return Err(FrameError::NotNewer { time, last });
            }
        }
        let mut seen: BTreeSet<&str> = BTreeSet::new();
        for o in &frame.objects {
            if !seen.insert(o.id.as_str()) {
                return Err(FrameError::DuplicateId(o.id.clone()));
            }
            let values = o.xy.iter().flat_map(|p| [("x", p[0]), ("y", p[1])]);
            let sizes = o
                .size
                .iter()
                .flat_map(|s| [("length", s[0]), ("width", s[1])]);
            if let Some((what, value)) = values
                .chain(sizes)
                .find(|(_, v)| !(v.is_finite() && v.abs() <= MAX_COORD))
            {
                return Err(FrameError::BadValue {
                    id: o.id.clone(),
                    what,
                    value,
                });
            }
        }
        for o in &frame.objects {
            let serial = match self.serials.get(&o.id) {
                Some(&s) => s,
                None => {
                    let s = self.next_serial;
                    self.next_serial += 1;
                    self.serials.insert(o.id.clone(), s);
                    self.tracks.insert(
                        s,
                        TrackBuffer {
                            id: o.id.clone(),
                            kind: o.kind.clone().unwrap_or_default(),
                            target: false,
                            direction: 0,
                            axes: IDENTITY,
                            size: None,
                            last_seen: time,
                            samples: VecDeque::new(),
                        },
                    );
                    s
                }
            };
            let Some(tr) = self.tracks.get_mut(&serial) else {
                continue;
            };
            // The readers' rules for what a frame says about its track.
            tr.last_seen = time;
            tr.target |= o.target;
            if let Some(d) = o.direction {
                tr.direction = d;
            }
            if let Some(a) = o.axes {
                tr.axes = a;
            }
            if tr.size.is_none() {
                tr.size = o.size;
            }
            if let Some([x, y]) = o.xy {
                if let Some(prev) = tr.samples.back() {
                    if time - prev.t > SAME_TIME {
                        self.intervals.add(time - prev.t);
                    }
                }
                if tr.samples.len() == self.capacity {
                    tr.samples.pop_front();
                    self.stats.overflowed_samples += 1;
                }
                tr.samples.push_back(Sample {
                    t: time,
                    x,
                    y,
                    lane: o.lane.unwrap_or(NO_LANE),
                });
            }
        }
        self.latest = Some(time);
        self.stats.frames += 1;
        self.expire(time);
        Ok(())
    }

    /// Drops samples and tracks the next forecast cannot use.
    fn expire(&mut self, now: f64) {
        let cutoff = self.cutoff(now);
        let before = self.tracks.len();
        let serials = &mut self.serials;
        self.tracks.retain(|_, tr| {
            let keep = tr.last_seen >= cutoff;
            if !keep {
                serials.remove(&tr.id);
            }
            keep
        });
        self.stats.dropped_tracks += (before - self.tracks.len()) as u64;
        for tr in self.tracks.values_mut() {
            // Keep the newest sample before the cutoff: the window's first step may be
            // interpolated from it.
            while tr.samples.len() >= 2 && tr.samples[1].t < cutoff {
                tr.samples.pop_front();
            }
        }
    }

    /// The kept samples as a recording, tracks in order of first appearance.
    pub fn recording(&self) -> Recording {
        let tracks = self
            .tracks
            .values()
            .filter(|tr| !tr.samples.is_empty())
            .map(|tr| Track {
                id: tr.id.clone(),
                kind: tr.kind.clone(),
                target: tr.target,
                direction: tr.direction,
                axes: tr.axes,
                size: tr.size,
                t: tr.samples.iter().map(|s| s.t).collect(),
                x: tr.samples.iter().map(|s| s.x).collect(),
                y: tr.samples.iter().map(|s| s.y).collect(),
                lane: tr.samples.iter().map(|s| s.lane).collect(),
            })
            .collect();
        Recording {
            name: self.opts.recording.clone(),
            sources: Vec::new(),
            format: Format::Mcap,
            tracks,
            prediction_time: None,
            frame_period: self.opts.frame_period.or_else(|| self.intervals.median()),
            time_source: None,
            stats: Default::default(),
        }
    }

    /// The builder's options of a forecast at `time` of `ids` (all tracks when `None`).
    pub fn build_options(&self, time: f64, ids: Option<&[String]>) -> BuildOptions {
        let mut b = self.opts.build.clone();
        b.targets = match ids {
            Some(ids) => TargetRule::Ids(ids.iter().cloned().collect()),
            None => TargetRule::All,
        };
        b.future = FutureRule::Optional;
        b.at = vec![PredictionTime::Seconds(time)];
        b
    }

    /// Forecasts every track (or those of `ids`) with at least `min_history` observed
    /// steps in the window ending at the latest frame; `None` before the first frame.
    /// An id not kept, or with too few observed steps, is left out.
    pub fn forecast(&self, ids: Option<&[String]>) -> Result<Option<Forecast>> {
        let Some(time) = self.latest else {
            return Ok(None);
        };
        if ids.is_some_and(|ids| ids.is_empty()) {
            return self.predict(time, &[], ids).map(Some);
        }
        let rec = self.recording();
        let build = self.build_options(time, ids);
        let (scenes, _) = scene::build_scenes(&rec, &build).map_err(Error::from)?;
        self.predict(time, &scenes, ids).map(Some)
    }

    fn predict(
        &self,
        time: f64,
        scenes: &[scene::Scene],
        ids: Option<&[String]>,
    ) -> Result<Forecast> {
        let build = self.build_options(time, ids);
        let batch = scene::to_batch(scenes, &build, "stream");
        let t = build.future_len;
        let mut outputs = Vec::with_capacity(self.predictors.len());
        for p in &self.predictors {
            let pred = if scenes.is_empty() {
                Vec::new()
            } else {
                p.predict(&batch, t)?
            };
            outputs.push((p.name().to_string(), pred));
        }
        let rate = build.preset.rate_hz();
        let mut predictions =
            Predictions::from_batch(&batch, &outputs, rate, &self.opts.recording, false)?;
        predictions.future_len = t;
        predictions.preset = build.preset.to_string();
        Ok(Forecast { time, predictions })
    }
}
