//! `mtft stream` as a user runs it: the forecast after each frame equals `mtft predict
//! --at T` on the log cut at that frame; bad lines are named and skipped (or end the run
//! under --strict); a growing file is followed; convert writes the stream.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

use serde_json::Value;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn mtft(args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mtft"));
    c.args(args)
        .env("MTFT_MODELS", fixtures().join("../models"));
    c
}

fn run(args: &[&str]) -> Output {
    mtft(args).output().expect("run mtft")
}

fn ok(o: &Output) {
    assert!(
        o.status.success(),
        "exit {:?}: {}",
        o.status.code(),
        String::from_utf8_lossy(&o.stderr)
    );
}

/// `mtft stream` on `input` (text fed to stdin).
fn stream(args: &[&str], input: &[u8]) -> Output {
    let mut child = mtft(&[&["stream"], args].concat())
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run mtft stream");
    let mut stdin = child.stdin.take().unwrap();
    let input = input.to_vec();
    let writer = std::thread::spawn(move || {
        let _ = stdin.write_all(&input);
    });
    let out = child.wait_with_output().unwrap();
    writer.join().unwrap();
    out
}

/// Per target id, the points of the first model, from one `mtft.PredictionFrame`.
type Points = BTreeMap<String, Vec<[f64; 2]>>;

fn points(frame: &Value) -> Points {
    frame["targets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| {
            let pts = t["predictions"][0]["points"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| [p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap()])
                .collect();
            (t["target_id"].as_str().unwrap().to_string(), pts)
        })
        .collect()
}

/// The `/mtft/predictions` messages of an MCAP file written by `mtft predict`.
fn mcap_predictions(path: &Path) -> Vec<Value> {
    let bytes = std::fs::read(path).unwrap();
    mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| m.channel.topic == "/mtft/predictions")
        .map(|m| serde_json::from_slice(&m.data).unwrap())
        .collect()
}

/// A CSV log cut after time `t`: the header and the rows whose `column` (in seconds
/// times `scale`) is at most `t`.
fn cut_csv(text: &str, column: usize, scale: f64, t: f64, out: &Path) {
    let mut lines = text.lines();
    let mut kept = vec![lines.next().unwrap().to_string()];
    for line in lines {
        let v: f64 = line.split(',').nth(column).unwrap().trim().parse().unwrap();
        if v / scale <= t + 1e-9 {
            kept.push(line.to_string());
        }
    }
    std::fs::write(out, kept.join("\n") + "\n").unwrap();
}

/// Streams a log frame by frame and compares the forecasts at `frames` (indices) with
/// `mtft predict --at T` on the log cut at each T.
fn stream_matches_predict(log: &Path, column: usize, scale: f64, frames: &[usize]) {
    let dir = tempfile::tempdir().unwrap();
    let jsonl = dir.path().join("frames.jsonl");
    ok(&run(&[
        "convert",
        log.to_str().unwrap(),
        jsonl.to_str().unwrap(),
    ]));
    let o = run(&["stream", jsonl.to_str().unwrap(), "--backlog", "all", "-q"]);
    ok(&o);
    let text = String::from_utf8(o.stdout).unwrap();
    let out: Vec<Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let n_frames = std::fs::read_to_string(&jsonl).unwrap().lines().count();
    assert_eq!(out.len(), n_frames, "one forecast per frame");
    let log_text = std::fs::read_to_string(log).unwrap();
    let ext = log.extension().unwrap().to_str().unwrap();
    let mut compared = 0;
    let mut worst = 0f64;
    for &k in frames.iter().filter(|&&k| k < n_frames) {
        let frame = &out[k];
        let t = frame["timestamp"].as_f64().unwrap();
        let cut = dir.path().join(format!("cut{k}.{ext}"));
        cut_csv(&log_text, column, scale, t, &cut);
        let mcap = dir.path().join(format!("p{k}.mcap"));
        let at = format!("{t}");
        let o = run(&[
            "predict",
            "-i",
            cut.to_str().unwrap(),
            "--at",
            &at,
            "-o",
            mcap.to_str().unwrap(),
            "-q",
        ]);
        ok(&o);
        let reference = mcap_predictions(&mcap);
        assert_eq!(
            reference.len(),
            1,
            "{}: one prediction time at {t}",
            log.display()
        );
        assert_eq!(reference[0]["timestamp"].as_f64(), Some(t));
        let (got, want) = (points(frame), points(&reference[0]));
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{}: targets at frame {k} ({t} s)",
            log.display()
        );
        for (id, w) in &want {
            let g = &got[id];
            assert_eq!(g.len(), w.len());
            for (s, (a, b)) in g.iter().zip(w).enumerate() {
                let d = (a[0] - b[0]).hypot(a[1] - b[1]);
                worst = worst.max(d);
                assert!(
                    d <= 1e-5,
                    "{}: frame {k} ({t} s), target {id}, step {}: stream {a:?}, predict {b:?} ({d:e} m apart)",
                    log.display(),
                    s + 1
                );
            }
            compared += 1;
        }
    }
    assert!(compared > 0, "{}: nothing compared", log.display());
    eprintln!(
        "{}: {compared} targets compared, largest difference {worst:e} m",
        log.display()
    );
}

/// Early frames (a short history), the middle, and the end.
const FRAMES: [usize; 7] = [0, 3, 12, 19, 27, 38, 49];

#[test]
fn stream_equals_predict_on_the_argoverse_fixtures() {
    for name in ["1.csv", "10.csv", "148.csv", "240.csv"] {
        let log = fixtures().join("logs/argoverse1").join(name);
        stream_matches_predict(&log, 0, 1.0, &FRAMES);
    }
}

#[test]
fn stream_equals_predict_on_a_held_out_log() {
    // A sequence not used while the stream was written (fixtures/logs/argoverse1/.stream).
    let log = fixtures().join("logs/argoverse1/.stream/2000.csv");
    stream_matches_predict(&log, 0, 1.0, &[0, 1, 7, 19, 20, 33, 49]);
}

#[test]
fn stream_equals_predict_on_generic_and_interaction_logs() {
    stream_matches_predict(
        &fixtures().join("logs/generic/jittered.csv"),
        0,
        1.0,
        &[0, 4, 9, 15, 22],
    );
    stream_matches_predict(
        &fixtures().join("logs/interaction/vehicle_tracks_000.csv"),
        2,
        1000.0,
        &[0, 5, 19, 30, 40],
    );
}

fn frame_line(t: f64, objects: &[(&str, f64, f64)]) -> String {
    let objs: Vec<Value> = objects
        .iter()
        .map(|(id, x, y)| serde_json::json!({"id": id, "x": x, "y": y}))
        .collect();
    serde_json::json!({"timestamp": t, "objects": objs}).to_string()
}

#[test]
fn bad_lines_are_named_and_skipped_or_end_a_strict_run() {
    let mut lines = Vec::new();
    for f in 0..10 {
        let t = f as f64 * 0.1;
        lines.push(frame_line(t, &[("a", t * 10.0, 0.0), ("b", 5.0, t * 3.0)]));
    }
    lines.insert(3, "{\"timestamp\": 0.25, \"objects\": [".into()); // line 4: malformed
    lines.insert(6, frame_line(0.05, &[("a", 0.0, 0.0)])); // line 7: older
    lines.insert(8, frame_line(0.55, &[("a", 1.0, 0.0), ("a", 2.0, 0.0)])); // line 9: twice
    lines.insert(
        10,
        r#"{"timestamp": 0.65, "objects": [{"id": "a", "x": 1e300, "y": 0}]}"#.into(),
    ); // line 11
    let input = lines.join("\n") + "\n";
    let o = stream(&["-m", "cv", "--backlog", "all"], input.as_bytes());
    ok(&o);
    let err = String::from_utf8_lossy(&o.stderr);
    for (line, what) in [
        (4, "not a valid mtft.TrackFrame"),
        (7, "not newer than the last frame"),
        (9, "track `a` appears twice"),
        (11, "out of range"),
    ] {
        assert!(
            err.lines()
                .any(|l| l.contains(&format!("line {line}:")) && l.contains(what)),
            "line {line} ({what}) not reported: {err}"
        );
    }
    assert!(
        err.contains("10 frames") && err.contains("4 bad lines"),
        "{err}"
    );
    let out = String::from_utf8(o.stdout).unwrap();
    assert_eq!(out.lines().count(), 10);
    for l in out.lines() {
        let v: Value = serde_json::from_str(l).unwrap();
        assert!(
            v["targets"].as_array().is_some_and(|t| !t.is_empty()),
            "{l}"
        );
    }
    let o = stream(
        &["-m", "cv", "--strict", "--backlog", "all"],
        input.as_bytes(),
    );
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("line 4:"), "{err}");
    assert_eq!(
        String::from_utf8(o.stdout).unwrap().lines().count(),
        3,
        "forecasts before the bad line"
    );
    // Nothing readable: exit 3.
    let o = stream(&["-m", "cv"], b"not json\n");
    assert_eq!(
        o.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn stride_and_ids_pick_the_forecasts() {
    let lines: Vec<String> = (0..12)
        .map(|f| {
            let t = f as f64 * 0.1;
            frame_line(t, &[("a", t * 10.0, 0.0), ("b", 5.0, t * 3.0)])
        })
        .collect();
    let input = lines.join("\n") + "\n";
    let o = stream(
        &[
            "-m",
            "kf-cv",
            "--backlog",
            "all",
            "--stride",
            "5",
            "--ids",
            "b",
        ],
        input.as_bytes(),
    );
    ok(&o);
    let out: Vec<Value> = String::from_utf8(o.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let times: Vec<f64> = out
        .iter()
        .map(|v| v["timestamp"].as_f64().unwrap())
        .collect();
    assert_eq!(times, [0.0, 0.5, 1.0]);
    for v in &out {
        assert_eq!(points(v).keys().collect::<Vec<_>>(), ["b"]);
    }
}

#[test]
fn a_growing_file_is_followed_until_it_is_removed() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("live.jsonl");
    std::fs::write(&path, frame_line(0.0, &[("a", 0.0, 0.0)]) + "\n").unwrap();
    let mut child = mtft(&["stream", path.to_str().unwrap(), "--follow", "-m", "cv"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    use std::io::BufRead;
    stdout.read_line(&mut line).unwrap();
    assert!(line.contains("\"timestamp\":0.0"), "{line}");
    // A frame written in two pieces is read once it is whole.
    let second = frame_line(0.1, &[("a", 1.0, 0.0)]);
    let (head, tail) = second.split_at(10);
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(&path)
        .unwrap();
    f.write_all(head.as_bytes()).unwrap();
    f.flush().unwrap();
    std::thread::sleep(std::time::Duration::from_millis(100));
    f.write_all(format!("{tail}\n").as_bytes()).unwrap();
    f.flush().unwrap();
    line.clear();
    stdout.read_line(&mut line).unwrap();
    let v: Value = serde_json::from_str(&line).unwrap();
    assert_eq!(v["timestamp"].as_f64(), Some(0.1));
    let p = &points(&v)["a"];
    // Constant velocity 10 m/s along x.
    assert!((p[0][0] - 2.0).abs() < 1e-6, "{p:?}");
    std::fs::remove_file(&path).unwrap();
    let status = child.wait().unwrap();
    assert!(status.success());
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(err.contains("2 frames, 2 forecasts"), "{err}");
}
