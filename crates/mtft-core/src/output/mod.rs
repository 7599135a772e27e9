//! Predictions in the log's own frame, and their writers: CSV, JSON and MCAP (our
//! prediction schema plus `foxglove.SceneUpdate` drawings, protobuf through Foxglove's SDK).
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

mod csv;
pub mod foxglove;
mod json;
mod mcap;
pub mod plot;

pub use mcap::{
    frame_scene, PREDICTIONS_SCENE_TOPIC, PREDICTIONS_TOPIC, PREDICTION_SCHEMA_JSON, PREDICTION_SCHEMA_NAME,
    TRACKS_SCENE_TOPIC,
};

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::Cursor;

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::batch::{Batch, PRESET_KEY};
use crate::data::scene::{keys, scene_to_log};
use crate::data::{Recording, FEET, IDENTITY};
use crate::error::{Error, Result};
use self::foxglove::{Color, Entity};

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

/// Concatenates batches, keeping the per-scene metadata of each (which
/// [`Batch::concat`] drops), so that predictions map back to every batch's frames.
/// `metas[i]` is that of `batches[i]` ([`SceneMeta::of`]).
pub fn concat_with_metadata(batches: Vec<Batch>, metas: &[SceneMeta]) -> Result<Batch> {
    if metas.len() != batches.len() {
        return Err(Error::Input(format!(
            "{} scene metadata for {} batches",
            metas.len(),
            batches.len()
        )));
    }
    let mut out = Batch::concat(batches)?;
    let cat = |f: &dyn Fn(&SceneMeta) -> Value| {
        Value::Array(
            metas
                .iter()
                .flat_map(|m| f(m).as_array().cloned().unwrap_or_default())
                .collect(),
        )
        .to_string()
    };
    out.metadata
        .insert(keys::TARGET_IDS.into(), cat(&|m| json!(m.target_ids)));
    out.metadata
        .insert(keys::RECORDINGS.into(), cat(&|m| json!(m.recordings)));
    out.metadata
        .insert(keys::ROW_IDS.into(), cat(&|m| json!(m.row_ids)));
    out.metadata.insert(
        keys::PREDICTION_TIMES.into(),
        cat(&|m| json!(m.prediction_times)),
    );
    out.metadata
        .insert(keys::SCENE_FRAMES.into(), cat(&|m| json!(m.frames)));
    Ok(out)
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
}

/// Colours of the models, in order (shared with the SVG plots).
pub const MODEL_COLORS: [(f64, f64, f64); 6] = [
    (0.90, 0.20, 0.20),
    (0.20, 0.45, 0.95),
    (0.65, 0.30, 0.85),
    (0.10, 0.70, 0.70),
    (0.95, 0.55, 0.10),
    (0.55, 0.35, 0.20),
];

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
    fn concatenated_batches_keep_every_scene_s_metadata() {
        // One batch with the builder's metadata, one without (its recording is its name).
        let with = batch();
        let mut without = batch();
        without.metadata.clear();
        let metas = [
            SceneMeta::of(&with, "first").unwrap(),
            SceneMeta::of(&without, "second").unwrap(),
        ];
        let out = concat_with_metadata(vec![with, without], &metas).unwrap();
        assert_eq!(out.num_scenes(), 4);
        let m = SceneMeta::of(&out, "unused").unwrap();
        assert_eq!(m.recordings, ["r", "r", "second", "second"]);
        assert_eq!(m.target_ids, ["a", "b", "0", "1"]);
        assert_eq!(m.prediction_times, [10.0, 11.0, 0.0, 0.0]);
        assert_eq!(m.frames[1], [100.0, 5.0, 0.0, 1.0, 1.0, 0.0]);
        assert_eq!(m.frames[3], metas[1].frames[1]);
        assert_eq!(m.row_ids[2], ["0"]);
        assert!(concat_with_metadata(vec![batch()], &[]).is_err());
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
                assert_eq!(m.channel.message_encoding, "protobuf");
                let v = <::foxglove::messages::SceneUpdate as ::foxglove::Decode>::decode(
                    &m.data[..],
                )
                .unwrap();
                assert_eq!(v.entities[0].lines.len(), 3);
            }
        }
        assert_eq!(scene_updates, 2);
        assert_eq!(p.to_mcap(&[]).unwrap(), bytes, "deterministic");
    }
}
