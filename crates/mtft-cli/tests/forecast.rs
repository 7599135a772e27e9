//! `mtft predict` as a forecaster: prediction times up to a log's last timestamp, every
//! track observed in the window a target (gaps, occlusion at the prediction time), the
//! truth only where the log holds it, one Foxglove scene per prediction time.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

macro_rules! args {
    ($($x:expr),* $(,)?) => { [$(std::ffi::OsString::from(&$x)),*] };
}

fn mtft<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(args)
        .env_remove("MTFT_MODELS")
        .output()
        .expect("run mtft")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status.code(),
        stderr(o)
    );
}

/// The rows of a predictions CSV as maps of column to text.
fn read_csv(path: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    lines
        .map(|l| {
            head.iter()
                .cloned()
                .zip(l.split(',').map(String::from))
                .collect()
        })
        .collect()
}

fn num(row: &BTreeMap<String, String>, key: &str) -> f64 {
    row[key]
        .parse()
        .unwrap_or_else(|_| panic!("{key} = {:?} in {row:?}", row[key]))
}

/// The Argoverse fixture cut after its first 20 timestamps (2 s): returns the cut file,
/// its last timestamp, and the number of rows of each track.
fn cut_argoverse(dir: &Path) -> (PathBuf, f64, BTreeMap<String, usize>) {
    let text = std::fs::read_to_string(fixtures().join("logs/argoverse1/1.csv")).unwrap();
    let mut lines = text.lines();
    let head = lines.next().unwrap();
    let mut times: Vec<f64> = Vec::new();
    let mut kept = vec![head.to_string()];
    let mut rows: BTreeMap<String, usize> = BTreeMap::new();
    for l in lines {
        let f: Vec<&str> = l.split(',').collect();
        let t: f64 = f[0].parse().unwrap();
        if !times.iter().any(|&u| (u - t).abs() < 1e-6) {
            if times.len() == 20 {
                break;
            }
            times.push(t);
        }
        *rows.entry(f[1].to_string()).or_default() += 1;
        kept.push(l.to_string());
    }
    let path = dir.join("cut.csv");
    std::fs::write(&path, kept.join("\n") + "\n").unwrap();
    (path, times.iter().cloned().fold(f64::MIN, f64::max), rows)
}

#[test]
fn a_log_cut_after_two_seconds_is_forecast_at_its_last_timestamp() {
    let dir = tempfile::tempdir().unwrap();
    let (log, last, rows) = cut_argoverse(dir.path());
    let out = dir.path().join("f.csv");
    for at in [None, Some("end")] {
        let mut a: Vec<std::ffi::OsString> =
            args!["predict", "-i", log, "-m", "cv,kf-cv", "-o", out].to_vec();
        if let Some(at) = at {
            a.extend(args!["--at", at]);
        }
        let o = mtft(&a);
        ok(&o);
        let all = read_csv(&out);
        let ids = |rows: &[BTreeMap<String, String>]| -> BTreeSet<String> {
            rows.iter().map(|r| r["target_id"].clone()).collect()
        };
        let err = stderr(&o);
        let any = ids(&all);
        let seen = format!("tracks: {} seen, {} predicted", rows.len(), any.len());
        assert!(err.contains(&seen), "{err}");
        if any.len() < rows.len() {
            assert!(
                err.contains("tracks observed in no prediction window"),
                "{err}"
            );
        } else {
            assert!(err.contains("skipped: none"), "{err}");
        }
        // Without --at, every second back from the end is a prediction time too.
        let at_end = |r: &BTreeMap<String, String>| (num(r, "prediction_time") - last).abs() < 1e-6;
        if at.is_some() {
            assert!(all.iter().all(at_end));
        }
        let csv: Vec<_> = all.into_iter().filter(at_end).collect();
        let predicted = ids(&csv);
        // Every track with two or more observations is forecast at the end; the others
        // are predicted too or counted as skipped.
        for (id, &n) in &rows {
            assert!(
                n < 2 || predicted.contains(id),
                "track {id} ({n} rows) missing"
            );
        }
        // All at the last timestamp, 30 steps of 0.1 s, no truth (the log ends there).
        assert_eq!(csv.len(), predicted.len() * 2 * 30);
        for r in &csv {
            let pt = num(r, "prediction_time");
            assert!((pt - last).abs() < 1e-6, "{r:?} vs {last}");
            let step = num(r, "step");
            assert!((1.0..=30.0).contains(&step));
            assert!((num(r, "time") - (pt + 0.1 * step)).abs() < 2e-6, "{r:?}");
            assert!(r["true_x"].is_empty() && r["true_y"].is_empty(), "{r:?}");
            assert!(num(r, "x").is_finite() && num(r, "y").is_finite());
        }
    }
}

/// Two vehicles at constant velocity in a generic CSV at 10 Hz for 3 s; `gone` misses
/// its last 5 frames (occluded at the end).
fn occlusion_log(dir: &Path) -> PathBuf {
    let mut s = String::from("time,id,type,x,y\n");
    for f in 0..30 {
        let t = 50.0 + f as f64 * 0.1;
        s += &format!("{t:.3},seen,car,{:.3},2\n", 10.0 * (t - 50.0));
        if f < 25 {
            s += &format!(
                "{t:.3},gone,car,{:.3},{:.3}\n",
                5.0 + 8.0 * (t - 50.0),
                -3.0 + 1.0 * (t - 50.0)
            );
        }
    }
    let path = dir.join("occluded.csv");
    std::fs::write(&path, s).unwrap();
    path
}

#[test]
fn an_occluded_track_is_forecast_from_its_last_observed_position() {
    let dir = tempfile::tempdir().unwrap();
    let log = occlusion_log(dir.path());
    let out = dir.path().join("f.csv");
    ok(&mtft(&args![
        "predict", "-i", log, "-m", "cv", "--at", "end", "-o", out
    ]));
    let csv = read_csv(&out);
    let gone: Vec<_> = csv.iter().filter(|r| r["target_id"] == "gone").collect();
    assert_eq!(gone.len(), 30, "one forecast of 30 steps");
    let t = num(gone[0], "prediction_time");
    assert!(
        (t - 52.9).abs() < 1e-6,
        "the log's last timestamp, not the track's: {t}"
    );
    // Step 1 is t + 0.1 s, six steps after the last observation (t = 52.4 s): constant
    // velocity carries the vehicle 0.6 s beyond its last observed position.
    let first = gone[0];
    assert_eq!(num(first, "step"), 1.0);
    assert!((num(first, "time") - 53.0).abs() < 1e-6);
    let (x_last, y_last) = (5.0 + 8.0 * 2.4, -3.0 + 2.4);
    assert!(
        (num(first, "x") - (x_last + 8.0 * 0.6)).abs() < 1e-3,
        "{first:?}"
    );
    assert!((num(first, "y") - (y_last + 0.6)).abs() < 1e-3, "{first:?}");

    // The scene's frame is that last observed position: the target row is (0, 0) there,
    // and its last 5 history steps are missing.
    let st = dir.path().join("f.safetensors");
    ok(&mtft(&args![
        "predict", "-i", log, "-m", "cv", "--at", "end", "-o", st
    ]));
    let text = std::fs::read(&st).unwrap();
    let tensors = safetensors::SafeTensors::deserialize(&text).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&text).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let ids: Vec<String> = serde_json::from_str(&meta["mtft.target_ids"]).unwrap();
    let frames: Vec<[f64; 6]> = serde_json::from_str(&meta["mtft.scene_frames"]).unwrap();
    let s = ids.iter().position(|i| i == "gone").unwrap();
    assert!((frames[s][0] - x_last).abs() < 1e-9 && (frames[s][1] - y_last).abs() < 1e-9);
    let pred = tensors.tensor("prediction").unwrap();
    assert_eq!(pred.shape(), [ids.len(), 30, 2]);
}

#[test]
fn a_log_with_futures_keeps_the_truth_where_it_has_it() {
    let dir = tempfile::tempdir().unwrap();
    let log = occlusion_log(dir.path());
    let out = dir.path().join("f.csv");
    // Prediction times every 0.5 s up to 52.9 s: the early ones have part of their future.
    let o = mtft(&args![
        "predict", "-i", log, "-m", "cv", "--stride", "5", "-o", out
    ]);
    ok(&o);
    let csv = read_csv(&out);
    let times: BTreeSet<u64> = csv
        .iter()
        .map(|r| (num(r, "prediction_time") * 10.0).round() as u64)
        .collect();
    assert_eq!(times.iter().max(), Some(&529));
    assert!(times.len() >= 5, "{times:?}");
    let mut with_truth = 0;
    for r in csv.iter().filter(|r| r["target_id"] == "seen") {
        let t = num(r, "time");
        if t <= 52.9 + 1e-6 {
            // The log holds this step: its truth is the vehicle's real position.
            assert!((num(r, "true_x") - 10.0 * (t - 50.0)).abs() < 1e-3, "{r:?}");
            assert_eq!(num(r, "true_y"), 2.0);
            with_truth += 1;
        } else {
            assert!(r["true_x"].is_empty(), "{r:?}");
        }
    }
    assert!(with_truth > 0);
}

#[test]
fn times_outside_the_log_are_a_usage_error_naming_its_span() {
    let dir = tempfile::tempdir().unwrap();
    let log = occlusion_log(dir.path());
    let out = dir.path().join("f.csv");
    let o = mtft(&args![
        "predict", "-i", log, "-m", "cv", "--at", "60", "-o", out
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("60") && err.contains("50") && err.contains("52.9"),
        "{err}"
    );
    assert!(!out.exists());
    let o = mtft(&args![
        "predict", "-i", log, "-m", "cv", "--at", "soon", "-o", out
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // Two given times, one inside: both prediction times.
    ok(&mtft(&args![
        "predict", "-i", log, "-m", "cv", "--at", "51.5,end", "-o", out
    ]));
    let times: BTreeSet<String> = read_csv(&out)
        .iter()
        .map(|r| r["prediction_time"].clone())
        .collect();
    assert_eq!(times.into_iter().collect::<Vec<_>>(), ["51.5", "52.9"]);
}

#[test]
fn the_mcap_of_a_whole_log_has_one_scene_update_per_prediction_time() {
    let dir = tempfile::tempdir().unwrap();
    let log = occlusion_log(dir.path());
    let out = dir.path().join("f.mcap");
    let csv = dir.path().join("f.csv");
    ok(&mtft(&args![
        "predict", "-i", log, "-m", "cv", "--stride", "5", "-o", out
    ]));
    ok(&mtft(&args![
        "predict", "-i", log, "-m", "cv", "--stride", "5", "-o", csv
    ]));
    let times: BTreeSet<String> = read_csv(&csv)
        .iter()
        .map(|r| r["prediction_time"].clone())
        .collect();
    let bytes = std::fs::read(&out).unwrap();
    let mut updates = BTreeMap::<String, usize>::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        *updates.entry(m.channel.topic.clone()).or_default() += 1;
    }
    assert_eq!(
        updates.get("/mtft/predictions/scene"),
        Some(&times.len()),
        "{updates:?}"
    );
    assert_eq!(
        updates.get("/mtft/predictions"),
        Some(&times.len()),
        "{updates:?}"
    );
}

#[test]
fn the_replay_rules_stay_available() {
    // `--targets dataset`: Argoverse's AGENT at its 2 s mark with its 3 s future.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.csv");
    let log = fixtures().join("logs/argoverse1/1.csv");
    ok(&mtft(&args![
        "predict",
        "-i",
        log,
        "-m",
        "cv",
        "--targets",
        "dataset",
        "-o",
        out
    ]));
    let csv = read_csv(&out);
    assert_eq!(csv.len(), 30);
    assert!(csv.iter().all(|r| !r["true_x"].is_empty()));
    // And a required future with every track: complete windows and futures only.
    ok(&mtft(&args![
        "predict", "-i", log, "-m", "cv", "--future", "required", "-o", out
    ]));
    assert!(read_csv(&out).iter().all(|r| !r["true_x"].is_empty()));
}
