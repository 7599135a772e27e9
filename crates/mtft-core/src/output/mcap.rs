//! The MCAP writer of [`Predictions`]: our prediction schema and `foxglove.SceneUpdate`
//! drawings, one message of each per recording and prediction time, with the input
//! tracks (the topics are in the module doc of [`super`]).

use super::*;

impl Predictions {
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
        let (scene_schema_sdk, scene_encoding) = foxglove::scene_update_schema();
        let track_schema = w.add_schema(SCHEMA_NAME, "jsonschema", SCHEMA_JSON.as_bytes())?;
        let pred_schema = w.add_schema(
            PREDICTION_SCHEMA_NAME,
            "jsonschema",
            PREDICTION_SCHEMA_JSON.as_bytes(),
        )?;
        let scene_schema = w.add_schema(
            &scene_schema_sdk.name,
            &scene_schema_sdk.encoding,
            &scene_schema_sdk.data,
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
            Some(w.add_channel(scene_schema, TRACKS_SCENE_TOPIC, &scene_encoding, &units)?)
        };
        for (ri, rec) in recordings.iter().enumerate() {
            let meta = crate::data::readers::mcap::channel_metadata(rec);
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
        let pred_scene =
            w.add_channel(scene_schema, PREDICTIONS_SCENE_TOPIC, &scene_encoding, &units)?;
        let horizon = self.future_len as f64 / self.rate_hz;
        let groups = self.groups(horizon);
        for (gi, g) in groups.iter().enumerate() {
            events.push((foxglove::nanos(g.1), 1, events.len(), What::Group(gi)));
        }
        events.sort_by_key(|e| (e.0, e.1, e.2));

        let mut seq: HashMap<u16, u32> = HashMap::new();
        let mut write =
            |w: &mut ::mcap::Writer<Cursor<Vec<u8>>>, channel: u16, ns: u64, data: &[u8]| {
                let s = seq.entry(channel).or_insert(0);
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
                    write(&mut w, channel, ns, frame_msg.as_bytes())?;
                    if let Some(c) = tracks_scene {
                        write(&mut w, c, ns, &scene)?;
                    }
                }
                What::Group(gi) => {
                    let (rec, t, lifetime, idx) = &groups[gi];
                    write(
                        &mut w,
                        pred_channel,
                        ns,
                        self.prediction_message(rec, *t, idx).as_bytes(),
                    )?;
                    write(
                        &mut w,
                        pred_scene,
                        ns,
                        &foxglove::encode(&self.prediction_scene(*t, *lifetime, idx)),
                    )?;
                }
            }
        }
        w.finish()?;
        Ok(w.into_inner().into_inner())
    }

    /// The `/mtft/predictions` message ([`PREDICTION_SCHEMA_JSON`]) of the scenes `idx`
    /// of recording `rec` at prediction time `t` (also what `mtft stream` prints).
    pub fn prediction_message(&self, rec: &str, t: f64, idx: &[usize]) -> String {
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
        }
        let body = Frame {
            timestamp: t,
            recording: rec,
            rate_hz: self.rate_hz,
            targets,
        };
        serde_json::to_string(&body).unwrap_or_default()
    }

    /// The `/mtft/predictions/scene` SceneUpdate of the scenes `idx` at time `t`, shown
    /// for `lifetime` seconds (also what `mtft stream --foxglove` serves).
    pub fn prediction_scene(
        &self,
        t: f64,
        lifetime: f64,
        idx: &[usize],
    ) -> ::foxglove::messages::SceneUpdate {
        let mut entities = Vec::with_capacity(idx.len());
        for &i in idx {
            let sc = &self.scenes[i];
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
            entities.push(ent.at(t, lifetime));
        }
        foxglove::scene_update(entities)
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
) -> (String, Vec<u8>) {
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
        let is_target = tr.target || targets.is_some_and(|s| s.contains(tr.id.as_str()));
        entities.push(
            track_box(&rec.name, &tr.id, &tr.kind, [x, y], heading(tr, si), tr.size, is_target)
                .at(t, lifetime),
        );
    }
    let frame = Frame {
        timestamp: t,
        objects: objs,
    };
    (
        serde_json::to_string(&frame).unwrap_or_default(),
        foxglove::encode(&foxglove::scene_update(entities)),
    )
}

/// The box and label of one tracked object at `xy`, turned by `yaw`, in recording `rec`
/// (the SceneUpdate entities of `/mtft/tracks/scene`).
fn track_box(
    rec: &str,
    id: &str,
    kind: &str,
    xy: [f64; 2],
    yaw: f64,
    size: Option<[f64; 2]>,
    is_target: bool,
) -> Entity {
    let [len, wid] = size.unwrap_or([4.5, 1.8]);
    let color = if is_target { TARGET_BOX } else { OTHER_BOX };
    let [x, y] = xy;
    Entity {
        id: format!("{rec}/{id}"),
        cubes: vec![foxglove::cube(x, y, 0.75, yaw, [len, wid, 1.5], color)],
        texts: vec![foxglove::text(x, y, 2.5, id, LABEL, 12.0)],
        metadata: vec![
            ("track_id".into(), id.to_string()),
            ("type".into(), kind.to_string()),
        ],
        ..Entity::default()
    }
}

/// The `/mtft/tracks/scene` SceneUpdate of one live frame of recording `rec`: a box and
/// label for each object with a position, shown for `lifetime` seconds; `yaw(id, xy)` is
/// the heading to draw it with.
pub fn frame_scene(
    rec: &str,
    frame: &crate::data::readers::mcap::TrackFrame,
    lifetime: f64,
    mut yaw: impl FnMut(&str, [f64; 2]) -> f64,
) -> ::foxglove::messages::SceneUpdate {
    let entities = frame
        .objects
        .iter()
        .filter_map(|o| {
            let xy = o.xy?;
            let kind = o.kind.as_deref().unwrap_or("");
            let e = track_box(rec, &o.id, kind, xy, yaw(&o.id, xy), o.size, o.target);
            Some(e.at(frame.timestamp, lifetime))
        })
        .collect();
    foxglove::scene_update(entities)
}

/// One frame of a recording: time, lifetime until the next frame, (track, sample) of
/// each object in it.
type Frame = (f64, f64, Vec<(usize, usize)>);

/// The frames of a recording, in time order.
fn frames(rec: &Recording) -> Vec<Frame> {
    let mut out: Vec<Frame> = Vec::new();
    for (ti, si) in crate::data::readers::generic::frame_order(rec) {
        let t = rec.tracks[ti].t[si];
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

fn model_color(m: usize) -> Color {
    let (r, g, b) = MODEL_COLORS[m % MODEL_COLORS.len()];
    Color(r, g, b, 1.0)
}
