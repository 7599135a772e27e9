//! The real `mtft predict` on the fixture logs: predictions in the log's frame and units,
//! every output format, the default-weights lookup, errors and exit codes.

use std::collections::{BTreeMap, BTreeSet};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use mtft_core::{Config, Preset};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn logs(rel: &str) -> PathBuf {
    fixtures().join("logs").join(rel)
}

fn tiny() -> PathBuf {
    fixtures().join("tiny/tiny.safetensors")
}

/// `args!["predict", path, ...]`: any mix of strings and paths.
macro_rules! args {
    ($($x:expr),* $(,)?) => { [$(std::ffi::OsString::from(&$x)),*] };
}

fn mtft<S: AsRef<OsStr>>(args: &[S]) -> Output {
    mtft_env(args, &[])
}

fn mtft_env<S: AsRef<OsStr>>(args: &[S], env: &[(&str, &OsStr)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_mtft"));
    c.args(args).env_remove("MTFT_MODELS");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run mtft")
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

/// A CSV written by `mtft predict`, as maps of column to text.
fn read_csv(path: &Path) -> Vec<BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<String> = lines.next().unwrap().split(',').map(String::from).collect();
    assert_eq!(
        head.join(","),
        "recording,target_id,prediction_time,model,step,time,x,y,true_x,true_y"
    );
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
    let v: f64 = row[key]
        .parse()
        .unwrap_or_else(|_| panic!("{key} = {:?} in {row:?}", row[key]));
    assert!(v.is_finite(), "{key} not finite in {row:?}");
    v
}

/// The highD fixture (fixtures/logs/make_synthetic.py): vehicles at constant speed;
/// centre x = x0 + v * t with t = (frame - 1) / 25, and the reader's clock frame / 25.
fn highd_truth(id: &str, time: f64) -> [f64; 2] {
    let (x0, v, lane_y) = match id {
        "1" => (50.0, 30.0, 24.5),
        "2" => (70.0, 30.0, 24.5),
        "3" => (40.0, 30.0, 21.0),
        "4" => (110.0, 30.0, 28.0),
        "5" => (60.0, -30.0, 3.5),
        "6" => (214.8, -28.0, 7.0),
        "7" => (20.0, 32.0, 24.5),
        "8" => (210.4, -30.0, 3.5),
        "9" => (30.0, 30.0, 21.0),
        _ => panic!("unknown vehicle {id}"),
    };
    [x0 + v * (time - 0.04), lane_y]
}

#[test]
fn cv_on_highd_predicts_the_straight_path_in_the_log_frame() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    let o = mtft(&args![
        "predict",
        "-i",
        logs("highd/01_tracks.csv"),
        "-o",
        out,
        "--model",
        "cv",
        "--future",
        "required"
    ]);
    ok(&o);
    let err = stderr(&o);
    assert!(
        err.contains("39 scenes") && err.contains("skipped: none") && err.contains("-> "),
        "{err}"
    );
    let rows = read_csv(&out);
    assert_eq!(rows.len(), 39 * 25);
    let mut towards_minus_x = 0;
    for r in &rows {
        let (t, x, y) = (num(r, "time"), num(r, "x"), num(r, "y"));
        let step = num(r, "step");
        assert!(
            (t - (num(r, "prediction_time") + step / 5.0)).abs() < 1e-6,
            "{r:?}"
        );
        let want = highd_truth(&r["target_id"], t);
        assert!(
            (x - want[0]).abs() < 1e-3 && (y - want[1]).abs() < 1e-3,
            "{r:?} vs {want:?}"
        );
        assert!(
            (num(r, "true_x") - x).abs() < 1e-3 && (num(r, "true_y") - y).abs() < 1e-3,
            "{r:?}"
        );
        if ["5", "6", "8"].contains(&r["target_id"].as_str()) {
            towards_minus_x += 1;
        }
    }
    assert!(
        towards_minus_x > 0,
        "the upper lanes (scene axes flipped) are covered"
    );
}

#[test]
fn ngsim_predictions_are_in_feet_unless_metres_are_asked_for() {
    let dir = tempfile::tempdir().unwrap();
    let ft = dir.path().join("ft.csv");
    let m = dir.path().join("m.csv");
    let input = logs("ngsim/trajectories-0400-0415.txt");
    ok(&mtft(&args!["predict", "-i", input, "-o", ft, "-m", "cv"]));
    ok(&mtft(&args![
        "predict", "-i", input, "-o", m, "-m", "cv", "--units", "m"
    ]));
    let (ft, m) = (read_csv(&ft), read_csv(&m));
    assert_eq!(ft.len(), m.len());
    // make_synthetic.py: Local_X = 6 + 12 (lane - 1) ft, Local_Y = y0 + v t ft, t from frame 1.
    let vehicles: BTreeMap<&str, (f64, f64, f64)> = [
        ("11", (2.0, 100.0, 50.0)),
        ("12", (2.0, 160.0, 50.0)),
        ("13", (3.0, 80.0, 55.0)),
        ("14", (1.0, 130.0, 45.0)),
        ("15", (4.0, 120.0, 50.0)),
        ("16", (2.0, 20.0, 60.0)),
    ]
    .into_iter()
    .collect();
    let t0 = 1_113_433_136.1;
    for (a, b) in ft.iter().zip(&m) {
        let (lane, y0, v) = vehicles[a["target_id"].as_str()];
        let t = num(a, "time") - t0;
        assert!(
            (num(a, "x") - (6.0 + 12.0 * (lane - 1.0))).abs() < 1e-3,
            "{a:?}"
        );
        assert!((num(a, "y") - (y0 + v * t)).abs() < 2e-3, "{a:?} (t = {t})");
        assert!(
            (num(b, "y") - num(a, "y") * 0.3048).abs() < 1e-3,
            "{a:?} {b:?}"
        );
    }
}

#[test]
fn json_output_holds_history_truth_and_every_model() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.json");
    ok(&mtft(&args![
        "predict",
        "-i",
        logs("argoverse1"),
        "-o",
        out,
        "--model",
        "cv,kf-cv,kf-ca",
        "--targets",
        "dataset"
    ]));
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["format"], "mtft.predictions");
    assert_eq!(v["unit"], "m");
    let scenes = v["scenes"].as_array().unwrap();
    assert_eq!(scenes.len(), 4, "one AGENT per Argoverse sequence");
    for s in scenes {
        assert_eq!(s["history"].as_array().unwrap().len(), 20);
        assert_eq!(s["truth"].as_array().unwrap().len(), 30);
        let preds = s["predictions"].as_array().unwrap();
        assert_eq!(
            preds
                .iter()
                .map(|p| p["model"].as_str().unwrap())
                .collect::<Vec<_>>(),
            ["cv", "kf-cv", "kf-ca"]
        );
        for p in preds {
            let pts = p["points"].as_array().unwrap();
            assert_eq!(pts.len(), 30);
            // Argoverse maps are in city coordinates (thousands of metres): in the log frame.
            assert!(pts
                .iter()
                .all(|q| q[0].as_f64().unwrap().abs() > 100.0 && q[1].is_f64()));
        }
    }
}

#[test]
fn outputs_are_deterministic_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    for ext in ["csv", "json", "mcap", "svg"] {
        let mut runs = Vec::new();
        for k in 0..2 {
            let out = dir
                .path()
                .join(format!("p{k}.{}", if ext == "svg" { "csv" } else { ext }));
            let svg = dir.path().join(format!("p{k}.svg"));
            let mut args: Vec<std::ffi::OsString> = args![
                "predict",
                "-i",
                logs("highd/01_tracks.csv"),
                "-o",
                out,
                "-w",
                tiny(),
                "-m",
                "mtft,kf-ca",
            ]
            .to_vec();
            if ext == "svg" {
                args.extend(args!["--plot", svg]);
            }
            ok(&mtft(&args));
            runs.push(std::fs::read(if ext == "svg" { &svg } else { &out }).unwrap());
        }
        assert!(!runs[0].is_empty());
        assert_eq!(runs[0], runs[1], "{ext} differs between runs");
    }
}

#[test]
fn mcap_output_opens_in_python_with_one_scene_update_per_prediction_time() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.mcap");
    let csv = dir.path().join("p.csv");
    for o in [&out, &csv] {
        ok(&mtft(&args![
            "predict",
            "-i",
            logs("highd/01_tracks.csv"),
            "-o",
            o,
            "-w",
            tiny(),
            "-m",
            "mtft,cv",
            "--future",
            "required"
        ]));
    }
    let times: BTreeSet<String> = read_csv(&csv)
        .iter()
        .map(|r| r["prediction_time"].clone())
        .collect();
    let script = r#"
import json, sys
try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except ImportError:
    sys.exit("the Python `mcap` and `mcap-protobuf-support` packages are missing: pip install -r requirements-dev.txt")
counts, times, prev = {}, [], 0
with open(sys.argv[1], "rb") as f:
    reader = make_reader(f)
    factory = DecoderFactory()
    for schema, channel, message in reader.iter_messages():
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        assert message.log_time >= prev, "messages in time order"
        prev = message.log_time
        if channel.topic.endswith("/scene"):
            assert schema.name == "foxglove.SceneUpdate" and schema.encoding == "protobuf"
            assert channel.message_encoding == "protobuf"
            # Decoded with the protobuf descriptor the file carries (the SDK's).
            decoded = factory.decoder_for(channel.message_encoding, schema)(message.data)
            assert type(decoded).DESCRIPTOR.full_name == "foxglove.SceneUpdate"
        if channel.topic == "/mtft/predictions/scene":
            times.append(message.log_time)
            for e in decoded.entities:
                assert e.frame_id == "map" and e.timestamp.ToNanoseconds() == message.log_time
                assert len(e.lines) == 4, "history, truth, mtft, cv"
                assert all(len(l.points) >= 2 for l in e.lines)
        if channel.topic == "/mtft/tracks/scene":
            assert all(len(e.cubes) == 1 and len(e.texts) == 1 for e in decoded.entities)
        if channel.topic == "/mtft/predictions":
            body = json.loads(message.data)
            assert schema.name == "mtft.PredictionFrame"
            assert all(len(t["predictions"]) == 2 for t in body["targets"])
print(json.dumps({"counts": counts, "scene_updates": len(times), "distinct": len(set(times))}))
"#;
    let o = match Command::new("python3")
        .arg("-c")
        .arg(script)
        .arg(&out)
        .output()
    {
        Ok(o) => o,
        Err(e) => {
            panic!("this test needs python3 with the `mcap` package (requirements-dev.txt): {e}")
        }
    };
    assert!(
        o.status.success(),
        "python: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        v["scene_updates"].as_u64().unwrap() as usize,
        times.len(),
        "{v}"
    );
    assert_eq!(v["distinct"], v["scene_updates"]);
    assert_eq!(v["counts"]["/mtft/tracks"], 300, "every frame of the log");
    assert_eq!(
        v["counts"]["/mtft/predictions"].as_u64().unwrap() as usize,
        times.len()
    );
}

#[test]
fn the_mcap_output_reads_back_as_the_same_tracks() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("p.mcap");
    let a = dir.path().join("a.csv");
    let b = dir.path().join("b.csv");
    let input = logs("interaction/vehicle_tracks_000.csv");
    ok(&mtft(&args![
        "predict", "-i", input, "-o", mcap, "-m", "cv"
    ]));
    ok(&mtft(&args!["predict", "-i", input, "-o", a, "-m", "cv"]));
    ok(&mtft(&args!["predict", "-i", mcap, "-o", b, "-m", "cv"]));
    let strip = |p: &Path| -> Vec<String> {
        read_csv(p)
            .into_iter()
            .map(|r| {
                r.into_iter()
                    .filter(|(k, _)| k != "recording")
                    .map(|(_, v)| v)
                    .collect::<Vec<_>>()
                    .join(",")
            })
            .collect()
    };
    assert_eq!(strip(&a), strip(&b));
}

#[test]
fn default_weights_come_from_mtft_models_and_their_absence_is_explained() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir(&models).unwrap();
    let input = logs("highd/01_tracks.csv");
    let out = dir.path().join("p.csv");
    let args = args!["predict", "-i", input, "-o", out];
    // No highd model anywhere: the error says which weights and how to get them.
    let o = mtft_env(&args, &[("MTFT_MODELS", models.as_os_str())]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    for want in [
        "no weights for the highd preset",
        "--weights",
        "No trained highd model ships",
        "mtft train",
        "mtft import",
        "--model cv",
    ] {
        assert!(e.contains(want), "missing `{want}` in: {e}");
    }
    assert!(!out.exists());
    // With $MTFT_MODELS/highd.safetensors it is used, as if given with --weights.
    std::fs::copy(tiny(), models.join("highd.safetensors")).unwrap();
    ok(&mtft_env(&args, &[("MTFT_MODELS", models.as_os_str())]));
    let explicit = dir.path().join("q.csv");
    ok(&mtft(&args![
        "predict",
        "-i",
        input,
        "-o",
        explicit,
        "-w",
        tiny()
    ]));
    assert_eq!(
        std::fs::read(&out).unwrap(),
        std::fs::read(&explicit).unwrap()
    );
}

#[test]
fn a_batch_file_in_gives_csv_in_the_scene_frame() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    ok(&mtft(&args![
        "predict",
        "-w",
        tiny(),
        "-i",
        fixtures().join("tiny/tiny_case.safetensors"),
        "-o",
        out
    ]));
    let rows = read_csv(&out);
    assert_eq!(rows.len(), 3 * 25);
    assert_eq!(
        rows.iter()
            .map(|r| r["target_id"].clone())
            .collect::<BTreeSet<_>>(),
        ["0", "1", "2"].map(String::from).into()
    );
    assert!(rows
        .iter()
        .all(|r| r["true_x"].is_empty() && num(r, "x").abs() < 10.0));
}

#[test]
fn errors_name_the_file_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    // A malformed log.
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, "time,id,x,y\n0.0,a,1.0,2.0\n0.1,a,oops,2.0\n").unwrap();
    let o = mtft(&args!["predict", "-i", bad, "-o", out, "-m", "cv"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("bad.csv:3"), "{}", stderr(&o));
    // A log too short for any scene (3 steps, 5 asked for): exit code 3.
    let short = dir.path().join("short.csv");
    std::fs::write(
        &short,
        "time,id,x,y\n0.0,a,1.0,2.0\n0.1,a,2.0,2.0\n0.2,a,3.0,2.0\n",
    )
    .unwrap();
    let o = mtft(&args![
        "predict",
        "-i",
        short,
        "-o",
        out,
        "-m",
        "cv",
        "--min-history",
        "5"
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("no scene could be built"),
        "{}",
        stderr(&o)
    );
    // An output format we cannot tell.
    let o = mtft(&args![
        "predict",
        "-i",
        short,
        "-o",
        dir.path().join("p.txt"),
        "-m",
        "cv"
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("p.txt") && stderr(&o).contains(".csv, .json, .mcap or .safetensors"),
        "{}",
        stderr(&o)
    );
    // An output folder that does not exist: named, nothing left behind.
    let o = mtft(&args![
        "predict",
        "-i",
        logs("highd/01_tracks.csv"),
        "-o",
        dir.path().join("no/such/p.csv"),
        "-m",
        "cv"
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no/such/p.csv"), "{}", stderr(&o));
    // Unknown model names are usage-level mistakes explained in words.
    let o = mtft(&args!["predict", "-i", short, "-o", out, "-m", "lstm"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--model `lstm`"), "{}", stderr(&o));
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(left.len(), 2, "only the two input logs: {left:?}");
}

#[test]
fn plots_draw_the_chosen_targets() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("p.json");
    let svg = dir.path().join("p.svg");
    ok(&mtft(&args![
        "predict",
        "-i",
        logs("highd/01_tracks.csv"),
        "-o",
        json,
        "-m",
        "cv,kf-ca",
        "--plot",
        svg,
        "--plot-targets",
        "1,5",
    ]));
    let s = std::fs::read_to_string(&svg).unwrap();
    assert!(
        s.starts_with("<svg")
            && s.contains("target 1")
            && s.contains("target 5")
            && !s.contains("target 7")
    );
    let from_json = dir.path().join("q.svg");
    ok(&mtft(&args![
        "plot",
        json,
        "-o",
        from_json,
        "--targets",
        "7",
        "--max",
        "2"
    ]));
    let s = std::fs::read_to_string(&from_json).unwrap();
    assert_eq!(s.matches("<clipPath").count(), 2);
    let o = mtft(&args![
        "plot",
        json,
        "-o",
        from_json,
        "--targets",
        "7",
        "--max",
        "2",
        "-q"
    ]);
    ok(&o);
    assert!(o.stderr.is_empty(), "-q prints nothing");
    assert_eq!(std::fs::read_to_string(&from_json).unwrap(), s);
    let o = mtft(&args!["plot", json, "-o", from_json, "--targets", "99"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no prediction for target 99"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn an_imported_pth_checkpoint_takes_the_preset_of_the_input() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
    let input = logs("highd/01_tracks.csv");
    ok(&mtft(&args![
        "predict",
        "-i",
        input,
        "-o",
        a,
        "-w",
        fixtures().join("tiny/tiny.pth")
    ]));
    ok(&mtft(&args!["predict", "-i", input, "-o", b, "-w", tiny()]));
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn urban_logs_use_the_shipped_default_model_without_weights() {
    // models/argoverse.safetensors ships: found beside the binary (target/release/../../models).
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    ok(&mtft(&args![
        "predict",
        "-i",
        logs("argoverse1"),
        "-o",
        out,
        "--targets",
        "dataset"
    ]));
    let rows = read_csv(&out);
    assert_eq!(rows.len(), 4 * 30, "4 AGENT scenes, 30 steps each");
    assert!(rows.iter().all(|r| r["model"] == "mtft"));
    // Positions are in the log's frame (map coordinates in the thousands of metres), and
    // the 3 s prediction of each scene ends within 30 m of the truth.
    for r in rows.iter().filter(|r| r["step"] == "30") {
        let miss = (num(r, "x") - num(r, "true_x")).hypot(num(r, "y") - num(r, "true_y"));
        assert!(num(r, "x").abs() > 100.0 && miss < 30.0, "{r:?}");
    }
}

/// A model file of `c` with seeded random weights (two seeds forecast apart).
fn random_model(dir: &Path, name: &str, c: &Config, seed: u64) -> PathBuf {
    let path = dir.join(name);
    let w = mtft_core::weights::init(c, seed).unwrap();
    mtft_core::weights::save(&path, &w, c, &BTreeMap::new(), mtft_core::Storage::F32).unwrap();
    path
}

/// `NAME=A+B` forecasts the step-by-step mean of A's and B's forecasts; members that do
/// not fit together are refused with the member's file named.
#[test]
fn an_ensemble_forecasts_the_mean_of_its_members() {
    let dir = tempfile::tempdir().unwrap();
    let save = |name: &str, c: &Config, seed: u64| random_model(dir.path(), name, c, seed);
    let c = Config::preset(Preset::Highd).with_hidden(16);
    let (a, b) = (save("a.safetensors", &c, 3), save("b.safetensors", &c, 4));
    let out = dir.path().join("p.csv");
    let predict = |models: &str| {
        mtft(&args![
            "predict",
            "-i",
            logs("highd/01_tracks.csv"),
            "-o",
            out,
            "-m",
            models
        ])
    };
    let models = format!(
        "a={},b={},ab={}+{}",
        a.display(),
        b.display(),
        a.display(),
        b.display()
    );
    let o = predict(&models);
    ok(&o);
    let rows = read_csv(&out);
    let mut by_model: BTreeMap<String, Vec<[f64; 2]>> = BTreeMap::new();
    for r in &rows {
        by_model
            .entry(r["model"].clone())
            .or_default()
            .push([num(r, "x"), num(r, "y")]);
    }
    let (pa, pb, pab) = (&by_model["a"], &by_model["b"], &by_model["ab"]);
    assert!(!pab.is_empty() && pa.len() == pab.len() && pb.len() == pab.len());
    let mut apart = 0.0f64;
    for ((pa, pb), pab) in pa.iter().zip(pb).zip(pab) {
        for k in 0..2 {
            // f32 forecasts in the log's frame, hundreds of metres from its origin.
            assert!(
                (pab[k] - 0.5 * (pa[k] + pb[k])).abs() < 2e-3,
                "{pa:?} {pb:?} {pab:?}"
            );
            apart = apart.max((pa[k] - pb[k]).abs());
        }
    }
    assert!(
        apart > 0.1,
        "the members should differ, by {apart} m at most"
    );

    // A member of another preset (10 Hz): an error naming the ensemble and the file.
    let other = save(
        "urban.safetensors",
        &Config::preset(Preset::Argoverse).with_hidden(16),
        5,
    );
    let models = format!("ab={}+{}", a.display(), other.display());
    let o = predict(&models);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("`ab` (") && stderr(&o).contains("urban.safetensors"),
        "{}",
        stderr(&o)
    );
    // An empty member is a usage error.
    let models = format!("ab={}+", a.display());
    let o = predict(&models);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("empty file name"), "{}", stderr(&o));
}

/// `mtft ensemble A B -o AB` writes one file whose forecasts are the mean of A's and B's;
/// `--single-pass` runs its first network alone; files that do not fit together, a
/// training start from an ensemble and forged member counts are refused, naming why.
#[test]
fn an_ensemble_file_forecasts_the_mean_of_its_networks() {
    let dir = tempfile::tempdir().unwrap();
    let save = |name: &str, c: &Config, seed: u64| random_model(dir.path(), name, c, seed);
    let c = Config::preset(Preset::Highd).with_hidden(16);
    let (a, b) = (save("a.safetensors", &c, 3), save("b.safetensors", &c, 4));
    let ab = dir.path().join("ab.safetensors");
    ok(&mtft(&args!["ensemble", a, b, "-o", ab]));
    let out = dir.path().join("p.csv");
    let forecasts = |extra: &[&str]| {
        let models = format!("a={},b={},ab={}", a.display(), b.display(), ab.display());
        let mut call = args![
            "predict",
            "-i",
            logs("highd/01_tracks.csv"),
            "-o",
            out,
            "-m",
            models
        ]
        .to_vec();
        call.extend(extra.iter().map(std::ffi::OsString::from));
        ok(&mtft(&call));
        let mut by_model: BTreeMap<String, Vec<[f64; 2]>> = BTreeMap::new();
        for r in &read_csv(&out) {
            let xy = [num(r, "x"), num(r, "y")];
            by_model.entry(r["model"].clone()).or_default().push(xy);
        }
        by_model
    };
    let close = |p: &[f64; 2], q: [f64; 2]| (0..2).all(|k| (p[k] - q[k]).abs() < 2e-3);
    let f = forecasts(&[]);
    let (pa, pb, pab) = (&f["a"], &f["b"], &f["ab"]);
    assert!(!pab.is_empty() && pa.len() == pab.len() && pb.len() == pab.len());
    for ((pa, pb), pab) in pa.iter().zip(pb).zip(pab) {
        let mean = [0.5 * (pa[0] + pb[0]), 0.5 * (pa[1] + pb[1])];
        assert!(close(pab, mean), "{pa:?} {pb:?} {pab:?}");
    }
    assert!(
        pa.iter().zip(pb).any(|(p, q)| !close(p, *q)),
        "the networks should differ"
    );
    // One pass: the first network alone.
    let f = forecasts(&["--single-pass"]);
    assert_eq!(f["ab"], f["a"]);
    let o = mtft(&args!["info", "--weights", ab]);
    ok(&o);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("an ensemble of 2 networks"), "{text}");
    assert!(text.contains("  member1.enc_l1.weight [16, 2]"), "{text}");

    // A 10 Hz network does not average with a 5 Hz one: the error names its file.
    let urban = save(
        "urban.safetensors",
        &Config::preset(Preset::Argoverse).with_hidden(16),
        5,
    );
    let o = mtft(&args![
        "ensemble",
        a,
        urban,
        "-o",
        dir.path().join("x.safetensors")
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("urban.safetensors"), "{}", stderr(&o));
    assert!(!dir.path().join("x.safetensors").exists());
    // One file is no ensemble: a usage error.
    let o = mtft(&args![
        "ensemble",
        a,
        "-o",
        dir.path().join("x.safetensors")
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // Training starts from one network.
    let prep = dir.path().join("prep");
    ok(&mtft(&args![
        "prepare",
        logs("argoverse1"),
        "--preset",
        "argoverse",
        "--split",
        "none",
        "-o",
        prep,
        "-q"
    ]));
    let o = mtft(&args![
        "train",
        "--train",
        prep.join("all.safetensors"),
        "--val",
        prep.join("all.safetensors"),
        "--init",
        ab,
        "-o",
        dir.path().join("t.safetensors"),
        "--epochs",
        "1"
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("ensemble of 2 networks"),
        "{}",
        stderr(&o)
    );

    // A forged file is refused by predict, saying why.
    let refused = |weights: &Path, says: &str| {
        let o = mtft(&args![
            "predict",
            "-i",
            logs("highd/01_tracks.csv"),
            "-w",
            weights,
            "-o",
            dir.path().join("forged.csv")
        ]);
        assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
        assert!(stderr(&o).contains(says), "{}", stderr(&o));
    };
    // A second network whose config says another preset: refused, naming its key.
    let bytes = std::fs::read(&ab).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = meta.metadata().clone().unwrap();
    let config = meta["member1.mtft.config"].replace(r#""preset":"highd""#, r#""preset":"ngsim""#);
    assert_ne!(config, meta["member1.mtft.config"]);
    meta.insert("member1.mtft.config".into(), config);
    let forged = dir.path().join("forged-preset.safetensors");
    safetensors::serialize_to_file(file.tensors(), Some(meta), &forged).unwrap();
    refused(&forged, "`member1.mtft.config`: a network for ngsim");

    // Forged counts of networks (as long as the true one, so the header stays valid).
    let key = br#""mtft.members":"1""#;
    let at = bytes
        .windows(key.len())
        .position(|w| w == key)
        .expect("the count in the header");
    for (count, says) in [
        (b'0', "`mtft.members`: \"0\" is not a count"),
        (
            b'2',
            "`member2.mtft.config`: network 2 of the ensemble has no config",
        ),
        (b'x', "`mtft.members`: \"x\" is not a count"),
    ] {
        let mut forged = bytes.clone();
        forged[at + key.len() - 2] = count;
        let path = dir
            .path()
            .join(format!("forged-{}.safetensors", count as char));
        std::fs::write(&path, &forged).unwrap();
        refused(&path, says);
    }
}
