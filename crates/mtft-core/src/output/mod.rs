//! Predictions in the log's own frame, and their writers: CSV, JSON and MCAP (our
//! prediction schema plus `foxglove.SceneUpdate` line primitives).
//!
//! [`Predictions::from_batch`] maps each scene's predicted `[T, 2]` (metres, scene frame,
//! relative to the target's last observed position) back to the log frame with the
//! scene's `mtft.scene_frames` entry (`log = origin + A * scene`, see
//! [`crate::data::scene::scene_to_log`]), and keeps the target's history and, when the
//! batch has it, the ground truth. Values are held in metres; CSV and JSON are written
//! in [`Predictions::unit`] (feet for NGSIM logs, whose positions are feet), MCAP always
//! in metres (the unit of our MCAP schema).
//!
//! A batch without the scene builder's metadata (a hand-made batch file) maps with the
//! identity: its "log frame" is the scene frame, target ids are scene numbers.
//!
//! ## CSV
//! `recording,target_id,prediction_time,model,step,time,x,y,true_x,true_y`: one line per
//! scene, model and future step (1..T); `time = prediction_time + step / rate`, seconds on
//! the log's clock; `true_x`, `true_y` empty when the future is unknown. Positions are
//! rounded to 1e-4 of their unit (the model computes in f32), times to 1 us.
//!
//! ## JSON
//! `{"format": "mtft.predictions", "version": 1, "preset", "rate_hz", "history_len",
//! "future_len", "unit", "models": [...], "scenes": [{"recording", "target_id",
//! "prediction_time", "times": [T], "history": [[x, y] or null; L], "truth": [[x, y] or null; T]
//! (absent when unknown), "predictions": [{"model", "points": [[x, y]; T]}]}]}`.
//! [`Predictions::from_json`] reads it back (`mtft plot`).
//!
//! ## MCAP ([`Predictions::to_mcap`])
//! | topic | schema | messages |
//! | --- | --- | --- |
//! | `/mtft/tracks` | `mtft.TrackFrame` ([`crate::data::readers::mcap`]) | the input tracks, one channel per recording, one message per frame (log inputs only) |
//! | `/mtft/tracks/scene` | `foxglove.SceneUpdate` | the same frames as boxes with id labels |
//! | `/mtft/predictions` | `mtft.PredictionFrame` ([`PREDICTION_SCHEMA_JSON`]) | one message per recording and prediction time, every target and model |
//! | `/mtft/predictions/scene` | `foxglove.SceneUpdate` | one message per recording and prediction time: each target's history (grey), truth (green) and one line per model |
//!
//! Messages are written in time order; the file reads back with `mtft predict --input`
//! (the track channels) and with any MCAP reader.

pub mod foxglove;
pub mod plot;

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fmt::Write as _;
use std::io::Cursor;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::batch::{Batch, PRESET_KEY};
use crate::data::scene::{keys, scene_to_log};
use crate::data::{Recording, FEET, IDENTITY};
use crate::error::{Error, Result};
use crate::eval::csv_field;
use foxglove::{Color, Entity};

/// Unit of written positions.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Unit {
    #[default]
    #[serde(rename = "m")]
    Metres,
    #[serde(rename = "ft")]
    Feet,
}

impl Unit {
    pub fn name(self) -> &'static str {
        match self {
            Unit::Metres => "m",
            Unit::Feet => "ft",
        }
    }

    /// Metres per unit.
    pub fn metres(self) -> f64 {
        match self {
            Unit::Metres => 1.0,
            Unit::Feet => FEET,
        }
    }
}

impl std::fmt::Display for Unit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A neighbour's history, for plots.
#[derive(Clone, Debug, PartialEq)]
pub struct Neighbour {
    pub id: String,
    /// `[L]`, metres, log frame; `None` where not observed.
    pub history: Vec<Option<[f64; 2]>>,
}

/// One scene's target: where it was, where it went, where each model says it goes.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenePrediction {
    pub recording: String,
    pub target_id: String,
    /// Seconds on the log's clock (the last history step).
    pub prediction_time: f64,
    /// `[L]`, metres, log frame; `None` where not observed.
    pub history: Vec<Option<[f64; 2]>>,
    /// `[T]`, metres, log frame; `None` where the log does not hold the step (`None` as a
    /// whole when it holds none).
    pub truth: Option<Vec<Option<[f64; 2]>>>,
    /// Per model, `[T]`, metres, log frame.
    pub predicted: Vec<Vec<[f64; 2]>>,
    /// The scene's other rows (not written to CSV or JSON).
    pub neighbours: Vec<Neighbour>,
}

/// Predictions of one or more models for a set of scenes.
#[derive(Clone, Debug, PartialEq)]
pub struct Predictions {
    pub preset: String,
    pub rate_hz: f64,
    pub history_len: usize,
    pub future_len: usize,
    /// Unit of the CSV and JSON output (values here are metres).
    pub unit: Unit,
    pub models: Vec<String>,
    pub scenes: Vec<ScenePrediction>,
}

/// Per-scene metadata of a batch, read from the scene builder's keys, or made up for a
/// batch without them.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneMeta {
    pub recordings: Vec<String>,
    pub target_ids: Vec<String>,
    pub row_ids: Vec<Vec<String>>,
    pub prediction_times: Vec<f64>,
    pub frames: Vec<[f64; 6]>,
}

fn meta_array<T: for<'de> Deserialize<'de>>(batch: &Batch, key: &str) -> Result<Option<Vec<T>>> {
    let Some(text) = batch.metadata.get(key) else {
        return Ok(None);
    };
    let v: Vec<T> = serde_json::from_str(text).map_err(|e| {
        Error::Input(format!(
            "metadata `{key}` is not the expected JSON array: {e}"
        ))
    })?;
    if v.len() != batch.num_scenes() {
        return Err(Error::Input(format!(
            "metadata `{key}` has {} entries for {} scenes",
            v.len(),
            batch.num_scenes()
        )));
    }
    Ok(Some(v))
}

impl SceneMeta {
    /// The batch's scene metadata; `name` names the recording of a batch without it.
    pub fn of(batch: &Batch, name: &str) -> Result<SceneMeta> {
        let b = batch.num_scenes();
        let identity = [0.0, 0.0, IDENTITY[0], IDENTITY[1], IDENTITY[2], IDENTITY[3]];
        let frames: Vec<[f64; 6]> =
            meta_array(batch, keys::SCENE_FRAMES)?.unwrap_or_else(|| vec![identity; b]);
        if let Some(i) = frames.iter().position(|f| f.iter().any(|v| !v.is_finite())) {
            return Err(Error::Input(format!(
                "metadata `{}`: scene {i} has a non-finite entry",
                keys::SCENE_FRAMES
            )));
        }
        let prediction_times: Vec<f64> =
            meta_array(batch, keys::PREDICTION_TIMES)?.unwrap_or_else(|| vec![0.0; b]);
        let target_ids: Vec<String> = meta_array(batch, keys::TARGET_IDS)?
            .unwrap_or_else(|| (0..b).map(|i| i.to_string()).collect());
        let recordings: Vec<String> =
            meta_array(batch, keys::RECORDINGS)?.unwrap_or_else(|| vec![name.to_string(); b]);
        let row_ids: Vec<Vec<String>> = match meta_array(batch, keys::ROW_IDS)? {
            Some(v) => v,
            None => batch
                .scene_sizes
                .iter()
                .zip(&target_ids)
                .map(|(&n, t)| {
                    std::iter::once(t.clone())
                        .chain((1..n).map(|r| format!("{t}/{r}")))
                        .collect()
                })
                .collect(),
        };
        Ok(SceneMeta {
            recordings,
            target_ids,
            row_ids,
            prediction_times,
            frames,
        })
    }
}

fn row_history(batch: &Batch, row: usize, frame: &[f64; 6]) -> Vec<Option<[f64; 2]>> {
    let l = batch.history_len;
    (0..l)
        .map(|s| {
            let h = &batch.history[(row * l + s) * 2..(row * l + s) * 2 + 2];
            (batch.observed[row * l + s] == 1 && h[0].is_finite() && h[1].is_finite())
                .then(|| scene_to_log(frame, [f64::from(h[0]), f64::from(h[1])]))
        })
        .collect()
}

fn to_log(values: &[f32], frame: &[f64; 6]) -> Vec<[f64; 2]> {
    values
        .chunks_exact(2)
        .map(|p| scene_to_log(frame, [f64::from(p[0]), f64::from(p[1])]))
        .collect()
}

/// Rounds to `10^-decimals` (when the value allows it) and turns -0 into 0.
fn round_to(v: f64, decimals: i32) -> f64 {
    let k = 10f64.powi(decimals);
    let r = if (v * k).abs() < 9e15 {
        (v * k).round() / k
    } else {
        v
    };
    if r == 0.0 {
        0.0
    } else {
        r
    }
}

/// Times: to 1 us (which also removes the float noise of grid times like 0.1 * k).
fn round6(v: f64) -> f64 {
    round_to(v, 6)
}

impl Predictions {
    /// Maps the predictions of `models` (name, `[B, T, 2]` in scene frames) for the
    /// scenes of `batch` to the log frame. `neighbours`: also keep the other rows'
    /// histories (for plots; memory grows with the scenes' rows).
    pub fn from_batch(
        batch: &Batch,
        models: &[(String, Vec<f32>)],
        rate_hz: f64,
        name: &str,
        neighbours: bool,
    ) -> Result<Predictions> {
        let meta = SceneMeta::of(batch, name)?;
        let t = models
            .first()
            .map(|(_, p)| p.len() / (2 * batch.num_scenes().max(1)))
            .unwrap_or(batch.future_len);
        for (m, p) in models {
            if p.len() != batch.num_scenes() * t * 2 {
                return Err(Error::Input(format!(
                    "model `{m}`: {} predicted values for {} scenes of {t} steps",
                    p.len(),
                    batch.num_scenes()
                )));
            }
            if let Some(i) = p.iter().position(|v| !v.is_finite()) {
                return Err(Error::Input(format!(
                    "model `{m}` predicted a non-finite value for scene {} (target `{}`)",
                    i / (2 * t),
                    meta.target_ids[i / (2 * t)]
                )));
            }
        }
        let truth_known = batch.future.is_some() && batch.future_len == t;
        let mut scenes = Vec::with_capacity(batch.num_scenes());
        for (i, range) in batch.scene_ranges().into_iter().enumerate() {
            let frame = &meta.frames[i];
            let truth = match &batch.future {
                Some(f) if truth_known && (0..t).any(|k| batch.future_known(i, k)) => Some(
                    to_log(&f[i * t * 2..(i + 1) * t * 2], frame)
                        .into_iter()
                        .enumerate()
                        .map(|(k, p)| batch.future_known(i, k).then_some(p))
                        .collect(),
                ),
                _ => None,
            };
            let neighbours = range
                .clone()
                .skip(1)
                .take(if neighbours { usize::MAX } else { 0 })
                .enumerate()
                .map(|(k, row)| Neighbour {
                    id: meta.row_ids[i].get(k + 1).cloned().unwrap_or_default(),
                    history: row_history(batch, row, frame),
                })
                .collect();
            scenes.push(ScenePrediction {
                recording: meta.recordings[i].clone(),
                target_id: meta.target_ids[i].clone(),
                prediction_time: meta.prediction_times[i],
                history: row_history(batch, range.start, frame),
                truth,
                predicted: models
                    .iter()
                    .map(|(_, p)| to_log(&p[i * t * 2..(i + 1) * t * 2], frame))
                    .collect(),
                neighbours,
            });
        }
        Ok(Predictions {
            preset: batch.metadata.get(PRESET_KEY).cloned().unwrap_or_default(),
            rate_hz,
            history_len: batch.history_len,
            future_len: t,
            unit: Unit::Metres,
            models: models.iter().map(|(m, _)| m.clone()).collect(),
            scenes,
        })
    }

    /// Time of future step `step` (1..=T) of a scene, seconds, rounded to 1 us.
    pub fn step_time(&self, scene: &ScenePrediction, step: usize) -> f64 {
        round6(scene.prediction_time + step as f64 / self.rate_hz)
    }

    /// A position in the output unit, to 1e-4 of it (the model computes in f32).
    fn out(&self, v: f64) -> f64 {
        round_to(v / self.unit.metres(), 4)
    }

    /// The scenes at each recording's last prediction time (what a forecast's plot shows).
    pub fn at_last_times(&self) -> Predictions {
        let mut last: HashMap<&str, f64> = HashMap::new();
        for sc in &self.scenes {
            let t = last
                .entry(sc.recording.as_str())
                .or_insert(f64::NEG_INFINITY);
            *t = t.max(sc.prediction_time);
        }
        let scenes = self
            .scenes
            .iter()
            .filter(|sc| last.get(sc.recording.as_str()) == Some(&sc.prediction_time))
            .cloned()
            .collect();
        Predictions {
            scenes,
            models: self.models.clone(),
            preset: self.preset.clone(),
            ..*self
        }
    }

    /// Distinct targets: (recording, target id) pairs.
    pub fn num_targets(&self) -> usize {
        self.scenes
            .iter()
            .map(|s| (s.recording.as_str(), s.target_id.as_str()))
            .collect::<BTreeSet<_>>()
            .len()
    }

    /// The CSV of the module doc.
    pub fn to_csv(&self) -> String {
        let mut s =
            String::from("recording,target_id,prediction_time,model,step,time,x,y,true_x,true_y\n");
        for sc in &self.scenes {
            let rec = csv_field(&sc.recording);
            let id = csv_field(&sc.target_id);
            for (m, pred) in self.models.iter().zip(&sc.predicted) {
                let m = csv_field(m);
                for (k, p) in pred.iter().enumerate() {
                    let _ = write!(
                        s,
                        "{rec},{id},{},{m},{},{},{},{}",
                        round6(sc.prediction_time),
                        k + 1,
                        self.step_time(sc, k + 1),
                        self.out(p[0]),
                        self.out(p[1])
                    );
                    match sc.truth.as_ref().and_then(|t| t.get(k)).copied().flatten() {
                        Some(q) => {
                            let _ = writeln!(s, ",{},{}", self.out(q[0]), self.out(q[1]));
                        }
                        None => s.push_str(",,\n"),
                    }
                }
            }
        }
        s
    }

    /// The JSON of the module doc.
    pub fn to_json(&self) -> String {
        let pt = |p: &[f64; 2]| json!([self.out(p[0]), self.out(p[1])]);
        let scenes: Vec<Value> = self
            .scenes
            .iter()
            .map(|sc| {
                let mut o = serde_json::Map::new();
                o.insert("recording".into(), json!(sc.recording));
                o.insert("target_id".into(), json!(sc.target_id));
                o.insert("prediction_time".into(), json!(round6(sc.prediction_time)));
                o.insert(
                    "times".into(),
                    json!((1..=self.future_len).map(|k| self.step_time(sc, k)).collect::<Vec<_>>()),
                );
                o.insert(
                    "history".into(),
                    Value::Array(sc.history.iter().map(|h| h.as_ref().map_or(Value::Null, pt)).collect()),
                );
                if let Some(t) = &sc.truth {
                    o.insert(
                        "truth".into(),
                        Value::Array(t.iter().map(|p| p.as_ref().map_or(Value::Null, pt)).collect()),
                    );
                }
                o.insert(
                    "predictions".into(),
                    Value::Array(
                        self.models
                            .iter()
                            .zip(&sc.predicted)
                            .map(|(m, p)| json!({"model": m, "points": p.iter().map(pt).collect::<Vec<_>>()}))
                            .collect(),
                    ),
                );
                Value::Object(o)
            })
            .collect();
        let doc = json!({
            "format": "mtft.predictions",
            "version": 1,
            "frame": "log",
            "preset": self.preset,
            "rate_hz": self.rate_hz,
            "history_len": self.history_len,
            "future_len": self.future_len,
            "unit": self.unit,
            "time_unit": "s",
            "models": self.models,
            "scenes": [],
        });
        // Pretty at the top, one line per scene: readable, and diffs line up by scene.
        let head = serde_json::to_string_pretty(&doc).unwrap_or_default();
        let body = if scenes.is_empty() {
            "[]".to_string()
        } else {
            let lines: Vec<String> = scenes.iter().map(|v| format!("    {v}")).collect();
            format!("[\n{}\n  ]", lines.join(",\n"))
        };
        let mut s = head.replacen("\"scenes\": []", &format!("\"scenes\": {body}"), 1);
        s.push('\n');
        s
    }

    /// Reads the JSON of [`Predictions::to_json`] back (values converted to metres).
    pub fn from_json(text: &str) -> Result<Predictions> {
        #[derive(Deserialize)]
        struct Doc {
            format: String,
            preset: String,
            rate_hz: f64,
            history_len: usize,
            future_len: usize,
            unit: Unit,
            models: Vec<String>,
            scenes: Vec<DocScene>,
        }
        #[derive(Deserialize)]
        struct DocScene {
            recording: String,
            target_id: String,
            prediction_time: f64,
            history: Vec<Option<[f64; 2]>>,
            #[serde(default)]
            truth: Option<Vec<Option<[f64; 2]>>>,
            predictions: Vec<DocPred>,
        }
        #[derive(Deserialize)]
        struct DocPred {
            model: String,
            points: Vec<[f64; 2]>,
        }
        let doc: Doc = serde_json::from_str(text)
            .map_err(|e| Error::Input(format!("not a predictions JSON file: {e}")))?;
        if doc.format != "mtft.predictions" {
            return Err(Error::Input(format!(
                "`format` is `{}`, expected `mtft.predictions`",
                doc.format
            )));
        }
        let k = doc.unit.metres();
        let m = |p: [f64; 2]| [p[0] * k, p[1] * k];
        let mut scenes = Vec::with_capacity(doc.scenes.len());
        for (i, s) in doc.scenes.into_iter().enumerate() {
            let mut predicted = Vec::new();
            for model in &doc.models {
                let p = s
                    .predictions
                    .iter()
                    .find(|p| &p.model == model)
                    .ok_or_else(|| {
                        Error::Input(format!("scene {i} has no prediction of model `{model}`"))
                    })?;
                predicted.push(p.points.iter().copied().map(m).collect());
            }
            scenes.push(ScenePrediction {
                recording: s.recording,
                target_id: s.target_id,
                prediction_time: s.prediction_time,
                history: s.history.into_iter().map(|h| h.map(m)).collect(),
                truth: s.truth.map(|t| t.into_iter().map(|p| p.map(m)).collect()),
                predicted,
                neighbours: Vec::new(),
            });
        }
        Ok(Predictions {
            preset: doc.preset,
            rate_hz: doc.rate_hz,
            history_len: doc.history_len,
            future_len: doc.future_len,
            unit: doc.unit,
            models: doc.models,
            scenes,
        })
    }

    /// The MCAP file of the module doc, with the tracks of `recordings` (may be empty).
    pub fn to_mcap(&self, recordings: &[Recording]) -> Result<Vec<u8>> {
        self.mcap_bytes(recordings)
            .map_err(|e| Error::Input(format!("cannot write MCAP: {e}")))
    }

    fn mcap_bytes(
        &self,
        recordings: &[Recording],
    ) -> std::result::Result<Vec<u8>, ::mcap::McapError> {
        use crate::data::readers::mcap::{SCHEMA_JSON, SCHEMA_NAME, TOPIC};
        let mut w = ::mcap::WriteOptions::new()
            .compression(Some(::mcap::Compression::Zstd))
            .profile("")
            .library(format!("mtft {}", crate::VERSION))
            .create(Cursor::new(Vec::new()))?;
        let scene_schema_text = foxglove::scene_update_schema();
        let track_schema = w.add_schema(SCHEMA_NAME, "jsonschema", SCHEMA_JSON.as_bytes())?;
        let pred_schema = w.add_schema(
            PREDICTION_SCHEMA_NAME,
            "jsonschema",
            PREDICTION_SCHEMA_JSON.as_bytes(),
        )?;
        let scene_schema = w.add_schema(
            foxglove::SCENE_UPDATE,
            "jsonschema",
            scene_schema_text.as_bytes(),
        )?;
        let units = BTreeMap::from([("units".to_string(), "m".to_string())]);

        // Targets per recording, to colour them in the track view.
        let mut targets: HashMap<&str, BTreeSet<&str>> = HashMap::new();
        for s in &self.scenes {
            targets
                .entry(s.recording.as_str())
                .or_default()
                .insert(s.target_id.as_str());
        }
        // Messages are made in time order, one at a time, from these events:
        // (log time, topic order, serial, what). Memory holds indices, not message bodies.
        enum What {
            Frame {
                rec: usize,
                frame: usize,
                channel: u16,
            },
            Group(usize),
        }
        let mut events: Vec<(u64, u8, usize, What)> = Vec::new();
        let mut rec_frames = Vec::with_capacity(recordings.len());
        let tracks_scene = if recordings.is_empty() {
            None
        } else {
            Some(w.add_channel(scene_schema, TRACKS_SCENE_TOPIC, "json", &units)?)
        };
        for (ri, rec) in recordings.iter().enumerate() {
            let mut meta = BTreeMap::new();
            meta.insert("recording".to_string(), rec.name.clone());
            meta.insert("source_format".to_string(), rec.format.name().to_string());
            if let Some(t) = rec.prediction_time {
                meta.insert("prediction_time".to_string(), format!("{t:?}"));
            }
            if let Some(p) = rec.frame_period {
                meta.insert("frame_period".to_string(), format!("{p:?}"));
            }
            let channel = w.add_channel(track_schema, TOPIC, "json", &meta)?;
            let f = frames(rec);
            for (fi, frame) in f.iter().enumerate() {
                events.push((
                    foxglove::nanos(frame.0),
                    0,
                    events.len(),
                    What::Frame {
                        rec: ri,
                        frame: fi,
                        channel,
                    },
                ));
            }
            rec_frames.push(f);
        }
        let pred_channel = w.add_channel(pred_schema, PREDICTIONS_TOPIC, "json", &units)?;
        let pred_scene = w.add_channel(scene_schema, PREDICTIONS_SCENE_TOPIC, "json", &units)?;
        let horizon = self.future_len as f64 / self.rate_hz;
        let groups = self.groups(horizon);
        for (gi, g) in groups.iter().enumerate() {
            events.push((foxglove::nanos(g.1), 1, events.len(), What::Group(gi)));
        }
        events.sort_by_key(|e| (e.0, e.1, e.2));

        let mut seq: HashMap<u16, u32> = HashMap::new();
        let mut write =
            |w: &mut ::mcap::Writer<Cursor<Vec<u8>>>, channel: u16, ns: u64, body: &str| {
                let s = seq.entry(channel).or_insert(0);
                let data = body.as_bytes();
                let header = ::mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence: *s,
                    log_time: ns,
                    publish_time: ns,
                };
                *s = s.wrapping_add(1);
                w.write_to_known_channel(&header, data)
            };
        for (ns, _, _, what) in events {
            match what {
                What::Frame {
                    rec,
                    frame,
                    channel,
                } => {
                    let r = &recordings[rec];
                    let (t, lifetime, objects) = &rec_frames[rec][frame];
                    let (frame_msg, scene) =
                        track_frame(r, *t, *lifetime, objects, targets.get(r.name.as_str()));
                    write(&mut w, channel, ns, &frame_msg)?;
                    if let Some(c) = tracks_scene {
                        write(&mut w, c, ns, &scene)?;
                    }
                }
                What::Group(gi) => {
                    let (rec, t, lifetime, idx) = &groups[gi];
                    let (body, scene) = self.prediction_frame(rec, *t, *lifetime, idx);
                    write(&mut w, pred_channel, ns, &body)?;
                    write(&mut w, pred_scene, ns, &scene)?;
                }
            }
        }
        w.finish()?;
        Ok(w.into_inner().into_inner())
    }

    /// The `/mtft/predictions` message and the SceneUpdate of one prediction time.
    fn prediction_frame(
        &self,
        rec: &str,
        t: f64,
        lifetime: f64,
        idx: &[usize],
    ) -> (String, String) {
        #[derive(Serialize)]
        struct Point {
            time: f64,
            x: f64,
            y: f64,
        }
        #[derive(Serialize)]
        struct ModelPoints<'a> {
            model: &'a str,
            points: Vec<Point>,
        }
        #[derive(Serialize)]
        struct Target<'a> {
            target_id: &'a str,
            history: Vec<Point>,
            #[serde(skip_serializing_if = "Option::is_none")]
            truth: Option<Vec<Point>>,
            predictions: Vec<ModelPoints<'a>>,
        }
        #[derive(Serialize)]
        struct Frame<'a> {
            timestamp: f64,
            recording: &'a str,
            rate_hz: f64,
            targets: Vec<Target<'a>>,
        }
        let mut targets = Vec::with_capacity(idx.len());
        let mut entities = Vec::with_capacity(idx.len());
        for &i in idx {
            let sc = &self.scenes[i];
            let timed = |pts: &[[f64; 2]]| -> Vec<Point> {
                pts.iter()
                    .enumerate()
                    .map(|(k, p)| Point {
                        time: self.step_time(sc, k + 1),
                        x: p[0],
                        y: p[1],
                    })
                    .collect()
            };
            let l = sc.history.len();
            let history: Vec<Point> = sc
                .history
                .iter()
                .enumerate()
                .filter_map(|(s, p)| {
                    p.map(|p| Point {
                        time: round6(sc.prediction_time - (l - 1 - s) as f64 / self.rate_hz),
                        x: p[0],
                        y: p[1],
                    })
                })
                .collect();
            targets.push(Target {
                target_id: &sc.target_id,
                history,
                truth: sc.truth.as_deref().map(|t| {
                    t.iter()
                        .enumerate()
                        .filter_map(|(k, p)| {
                            p.map(|p| Point {
                                time: self.step_time(sc, k + 1),
                                x: p[0],
                                y: p[1],
                            })
                        })
                        .collect()
                }),
                predictions: self
                    .models
                    .iter()
                    .zip(&sc.predicted)
                    .map(|(m, p)| ModelPoints {
                        model: m,
                        points: timed(p),
                    })
                    .collect(),
            });

            let observed: Vec<[f64; 2]> = sc.history.iter().flatten().copied().collect();
            let mut lines = Vec::new();
            if observed.len() >= 2 {
                lines.push(foxglove::line_strip(&observed, 0.2, HISTORY, 3.0));
            }
            let start = observed.last().copied();
            if let Some(tr) = &sc.truth {
                let pts: Vec<[f64; 2]> = start
                    .into_iter()
                    .chain(tr.iter().flatten().copied())
                    .collect();
                lines.push(foxglove::line_strip(&pts, 0.2, TRUTH, 3.0));
            }
            for (m, p) in sc.predicted.iter().enumerate() {
                let pts: Vec<[f64; 2]> = start.into_iter().chain(p.iter().copied()).collect();
                lines.push(foxglove::line_strip(&pts, 0.3, model_color(m), 4.0));
            }
            let anchor = start
                .or_else(|| sc.predicted.first().and_then(|p| p.first().copied()))
                .unwrap_or([0.0; 2]);
            let label = format!("{} ({})", sc.target_id, self.models.join(", "));
            let ent = Entity {
                id: format!("{}/{}", sc.recording, sc.target_id),
                lines,
                texts: vec![foxglove::text(
                    anchor[0], anchor[1], 3.5, &label, LABEL, 14.0,
                )],
                metadata: vec![
                    ("target_id".into(), sc.target_id.clone()),
                    ("prediction_time".into(), format!("{}", sc.prediction_time)),
                    ("models".into(), self.models.join(",")),
                ],
                ..Entity::default()
            };
            entities.push(ent.json(t, lifetime));
        }
        let body = Frame {
            timestamp: t,
            recording: rec,
            rate_hz: self.rate_hz,
            targets,
        };
        (
            serde_json::to_string(&body).unwrap_or_default(),
            foxglove::scene_update(&entities),
        )
    }

    /// Scenes grouped by (recording, prediction time), in order of first appearance:
    /// `(recording, time, lifetime, scene indices)`. The lifetime runs to the recording's
    /// next prediction time (the whole horizon for its last).
    fn groups(&self, horizon: f64) -> Vec<(String, f64, f64, Vec<usize>)> {
        let mut index: HashMap<(&str, u64), usize> = HashMap::new();
        let mut groups: Vec<(String, f64, f64, Vec<usize>)> = Vec::new();
        for (i, s) in self.scenes.iter().enumerate() {
            let key = (s.recording.as_str(), s.prediction_time.to_bits());
            match index.get(&key) {
                Some(&g) => groups[g].3.push(i),
                None => {
                    index.insert(key, groups.len());
                    groups.push((s.recording.clone(), s.prediction_time, horizon, vec![i]));
                }
            }
        }
        let mut times: HashMap<&str, Vec<f64>> = HashMap::new();
        for g in &groups {
            times.entry(g.0.as_str()).or_default().push(g.1);
        }
        for v in times.values_mut() {
            v.sort_by(f64::total_cmp);
        }
        let lifetimes: Vec<f64> = groups
            .iter()
            .map(|g| {
                let next = times[g.0.as_str()].iter().find(|&&t| t > g.1 + 1e-9);
                next.map_or(horizon, |&n| n - g.1)
            })
            .collect();
        for (g, l) in groups.iter_mut().zip(lifetimes) {
            g.2 = l;
        }
        groups
    }
}

/// The `/mtft/tracks` message (our schema) and the SceneUpdate (boxes with id labels)
/// of one frame of a recording.
fn track_frame(
    rec: &Recording,
    t: f64,
    lifetime: f64,
    objects: &[(usize, usize)],
    targets: Option<&BTreeSet<&str>>,
) -> (String, String) {
    #[derive(Serialize)]
    struct Object<'a> {
        id: &'a str,
        x: f64,
        y: f64,
        #[serde(rename = "type", skip_serializing_if = "str::is_empty")]
        kind: &'a str,
        #[serde(skip_serializing_if = "Option::is_none")]
        length: Option<f64>,
        #[serde(skip_serializing_if = "Option::is_none")]
        width: Option<f64>,
        #[serde(skip_serializing_if = "Option::is_none")]
        lane: Option<i32>,
        #[serde(skip_serializing_if = "Option::is_none")]
        target: Option<bool>,
        #[serde(skip_serializing_if = "Option::is_none")]
        direction: Option<i8>,
        #[serde(skip_serializing_if = "Option::is_none")]
        axes: Option<[f64; 4]>,
    }
    #[derive(Serialize)]
    struct Frame<'a> {
        timestamp: f64,
        objects: Vec<Object<'a>>,
    }
    let mut objs = Vec::with_capacity(objects.len());
    let mut entities = Vec::with_capacity(objects.len());
    for &(ti, si) in objects {
        let tr = &rec.tracks[ti];
        let (x, y) = (tr.x[si], tr.y[si]);
        objs.push(Object {
            id: &tr.id,
            x,
            y,
            kind: &tr.kind,
            length: tr.size.map(|s| s[0]),
            width: tr.size.map(|s| s[1]),
            lane: tr
                .lane
                .get(si)
                .copied()
                .filter(|&l| l != crate::data::NO_LANE),
            target: tr.target.then_some(true),
            direction: (tr.direction != 0).then_some(tr.direction),
            axes: (tr.axes != IDENTITY).then_some(tr.axes),
        });
        let [len, wid] = tr.size.unwrap_or([4.5, 1.8]);
        let is_target = tr.target || targets.is_some_and(|s| s.contains(tr.id.as_str()));
        let color = if is_target { TARGET_BOX } else { OTHER_BOX };
        let ent = Entity {
            id: format!("{}/{}", rec.name, tr.id),
            cubes: vec![foxglove::cube(
                x,
                y,
                0.75,
                heading(tr, si),
                [len, wid, 1.5],
                color,
            )],
            texts: vec![foxglove::text(x, y, 2.5, &tr.id, LABEL, 12.0)],
            metadata: vec![
                ("track_id".into(), tr.id.clone()),
                ("type".into(), tr.kind.clone()),
            ],
            ..Entity::default()
        };
        entities.push(ent.json(t, lifetime));
    }
    let frame = Frame {
        timestamp: t,
        objects: objs,
    };
    (
        serde_json::to_string(&frame).unwrap_or_default(),
        foxglove::scene_update(&entities),
    )
}

/// One frame of a recording: time, lifetime until the next frame, (track, sample) of
/// each object in it.
type Frame = (f64, f64, Vec<(usize, usize)>);

/// The frames of a recording, in time order.
fn frames(rec: &Recording) -> Vec<Frame> {
    let mut all: Vec<(f64, usize, usize)> = rec
        .tracks
        .iter()
        .enumerate()
        .flat_map(|(ti, t)| t.t.iter().enumerate().map(move |(i, &time)| (time, ti, i)))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    let mut out: Vec<Frame> = Vec::new();
    for (t, ti, si) in all {
        match out.last_mut() {
            Some(last) if last.0 == t => last.2.push((ti, si)),
            _ => out.push((t, 0.0, vec![(ti, si)])),
        }
    }
    let period = rec.frame_period.unwrap_or(0.1);
    for i in 0..out.len() {
        out[i].1 = match out.get(i + 1) {
            Some(n) => n.0 - out[i].0,
            None => period,
        };
    }
    out
}

/// Heading of a track at a sample, from its neighbouring samples (0 for a lone one).
fn heading(tr: &crate::data::Track, i: usize) -> f64 {
    let a = i.saturating_sub(1);
    let b = (i + 1).min(tr.len() - 1);
    let (dx, dy) = (tr.x[b] - tr.x[a], tr.y[b] - tr.y[a]);
    if dx.hypot(dy) < 1e-6 {
        0.0
    } else {
        dy.atan2(dx)
    }
}

pub const TRACKS_SCENE_TOPIC: &str = "/mtft/tracks/scene";
pub const PREDICTIONS_TOPIC: &str = "/mtft/predictions";
pub const PREDICTIONS_SCENE_TOPIC: &str = "/mtft/predictions/scene";
pub const PREDICTION_SCHEMA_NAME: &str = "mtft.PredictionFrame";

/// The JSON schema of `/mtft/predictions` messages.
pub const PREDICTION_SCHEMA_JSON: &str = r#"{
  "$schema": "https://json-schema.org/draft/2020-12/schema",
  "title": "mtft.PredictionFrame",
  "description": "Every target predicted at one prediction time of one recording. Seconds on the log's clock, metres in the log's frame.",
  "type": "object",
  "required": ["timestamp", "recording", "targets"],
  "properties": {
    "timestamp": {"type": "number", "description": "Prediction time (the last history step), seconds"},
    "recording": {"type": "string", "description": "Recording name (as in /mtft/tracks channel metadata)"},
    "rate_hz": {"type": "number", "description": "Rate of the history and the predicted steps"},
    "targets": {
      "type": "array",
      "items": {
        "type": "object",
        "required": ["target_id", "predictions"],
        "properties": {
          "target_id": {"type": "string", "description": "Track id of the target"},
          "history": {"type": "array", "description": "Observed history steps", "items": {"type": "object", "required": ["time", "x", "y"], "properties": {"time": {"type": "number", "description": "seconds"}, "x": {"type": "number", "description": "metres"}, "y": {"type": "number", "description": "metres"}}}},
          "truth": {"type": "array", "description": "The target's real future, when known", "items": {"type": "object", "required": ["time", "x", "y"], "properties": {"time": {"type": "number", "description": "seconds"}, "x": {"type": "number", "description": "metres"}, "y": {"type": "number", "description": "metres"}}}},
          "predictions": {
            "type": "array",
            "items": {
              "type": "object",
              "required": ["model", "points"],
              "properties": {
                "model": {"type": "string", "description": "mtft, m-tf, v-tf, cv, kf-cv, kf-ca or a name given on the command line"},
                "points": {"type": "array", "items": {"type": "object", "required": ["time", "x", "y"], "properties": {"time": {"type": "number", "description": "seconds"}, "x": {"type": "number", "description": "metres"}, "y": {"type": "number", "description": "metres"}}}}
              }
            }
          }
        }
      }
    }
  }
}"#;

const HISTORY: Color = Color(0.75, 0.75, 0.75, 1.0);
const TRUTH: Color = Color(0.2, 0.8, 0.3, 1.0);
const LABEL: Color = Color(1.0, 1.0, 1.0, 1.0);
const TARGET_BOX: Color = Color(1.0, 0.6, 0.1, 0.8);
const OTHER_BOX: Color = Color(0.4, 0.55, 0.8, 0.6);

/// Colours of the models, in order (shared with the SVG plots).
pub const MODEL_COLORS: [(f64, f64, f64); 6] = [
    (0.90, 0.20, 0.20),
    (0.20, 0.45, 0.95),
    (0.65, 0.30, 0.85),
    (0.10, 0.70, 0.70),
    (0.95, 0.55, 0.10),
    (0.55, 0.35, 0.20),
];

fn model_color(m: usize) -> Color {
    let (r, g, b) = MODEL_COLORS[m % MODEL_COLORS.len()];
    Color(r, g, b, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch() -> Batch {
        // Two scenes of one row, L = 2, T = 2.
        let mut b = Batch {
            history: vec![-1.0, 0.0, 0.0, 0.0, 0.0, -2.0, 0.0, 0.0],
            observed: vec![1, 1, 1, 1],
            scene_sizes: vec![1, 1],
            history_len: 2,
            future: Some(vec![1.0, 0.0, 2.0, 0.0, 0.0, 2.0, 0.0, 4.0]),
            future_len: 2,
            ..Batch::default()
        };
        b.metadata
            .insert(keys::TARGET_IDS.into(), r#"["a","b"]"#.into());
        b.metadata
            .insert(keys::RECORDINGS.into(), r#"["r","r"]"#.into());
        b.metadata
            .insert(keys::PREDICTION_TIMES.into(), "[10.0,11.0]".into());
        // Scene 1 is turned: scene (lateral, longitudinal) -> log (y, x), origin (100, 5).
        b.metadata.insert(
            keys::SCENE_FRAMES.into(),
            "[[0,0,1,0,0,1],[100,5,0,1,1,0]]".into(),
        );
        b
    }

    #[test]
    fn maps_back_to_the_log_frame() {
        let b = batch();
        let pred = vec![1.0, 0.0, 2.0, 0.0, 0.0, 2.0, 0.0, 4.0];
        let p = Predictions::from_batch(&b, &[("cv".into(), pred)], 5.0, "x", false).unwrap();
        assert_eq!(p.scenes[1].predicted[0], vec![[102.0, 5.0], [104.0, 5.0]]);
        assert_eq!(
            p.scenes[1].history,
            vec![Some([98.0, 5.0]), Some([100.0, 5.0])]
        );
        let csv = p.to_csv();
        assert!(csv.contains("r,b,11,cv,2,11.4,104,5,104,5\n"), "{csv}");
        let back = Predictions::from_json(&p.to_json()).unwrap();
        assert_eq!(back.scenes[1].predicted, p.scenes[1].predicted);
        assert_eq!(back.scenes[0].truth, p.scenes[0].truth);
    }

    #[test]
    fn feet_output_divides_and_nan_is_refused() {
        let b = batch();
        let mut p = Predictions::from_batch(&b, &[("cv".into(), vec![0.3048; 8])], 5.0, "x", false)
            .unwrap();
        p.unit = Unit::Feet;
        assert!(p
            .to_csv()
            .lines()
            .nth(1)
            .unwrap()
            .starts_with("r,a,10,cv,1,10.2,1,1,"));
        let mut bad = vec![0.0; 8];
        bad[5] = f32::NAN;
        let e = Predictions::from_batch(&b, &[("m".into(), bad)], 5.0, "x", false)
            .unwrap_err()
            .to_string();
        assert!(e.contains("scene 1") && e.contains("`b`"), "{e}");
    }

    #[test]
    fn one_scene_update_per_prediction_time() {
        let b = batch();
        let p =
            Predictions::from_batch(&b, &[("cv".into(), vec![0.0; 8])], 5.0, "x", false).unwrap();
        let bytes = p.to_mcap(&[]).unwrap();
        let mut scene_updates = 0;
        for m in ::mcap::MessageStream::new(&bytes).unwrap() {
            let m = m.unwrap();
            if m.channel.topic == PREDICTIONS_SCENE_TOPIC {
                scene_updates += 1;
                let v: Value = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(v["entities"][0]["lines"].as_array().unwrap().len(), 3);
            }
        }
        assert_eq!(scene_updates, 2);
        assert_eq!(p.to_mcap(&[]).unwrap(), bytes, "deterministic");
    }
}
