//! The JSON writer and reader of [`Predictions`] (the layout is in the module doc of
//! [`super`]): `mtft plot` reads what `mtft predict -o FILE.json` wrote.

use super::*;

impl Predictions {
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
}
