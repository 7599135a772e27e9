//! The real `mtft eval` on fixture logs and hand-made batches: metrics equal to values
//! computed by hand, the buckets and rules, determinism, and its errors.

use std::collections::BTreeMap;
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use mtft_core::batch::{write_prediction, PRESET_KEY};
use mtft_core::Batch;

macro_rules! args {
    ($($x:expr),* $(,)?) => { [$(std::ffi::OsString::from(&$x)),*] };
}

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn logs(rel: &str) -> PathBuf {
    fixtures().join("logs").join(rel)
}

fn tiny() -> PathBuf {
    fixtures().join("tiny/tiny.safetensors")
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

/// Rows of a table CSV keyed by (bucket, model).
fn table(path: &Path) -> BTreeMap<(String, String), BTreeMap<String, String>> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    lines
        .map(|l| {
            let row: BTreeMap<String, String> =
                head.iter().map(|h| h.to_string()).zip(split(l)).collect();
            assert_eq!(row.len(), head.len(), "{l}");
            ((row["bucket"].clone(), row["model"].clone()), row)
        })
        .collect()
}

/// Splits one CSV line, honouring double quotes.
fn split(line: &str) -> Vec<String> {
    let (mut out, mut cur, mut quoted) = (Vec::new(), String::new(), false);
    for c in line.chars() {
        match c {
            '"' => quoted = !quoted,
            ',' if !quoted => out.push(std::mem::take(&mut cur)),
            c => cur.push(c),
        }
    }
    out.push(cur);
    out
}

fn num(row: &BTreeMap<String, String>, key: &str) -> f64 {
    row[key]
        .parse()
        .unwrap_or_else(|_| panic!("{key} = {:?}", row[key]))
}

fn close(a: f64, b: f64) {
    assert!((a - b).abs() < 1e-9, "{a} != {b}");
}

/// Two scenes at 5 Hz, T = 10 (2 s), ground truth straight ahead; predictions off by:
///   scene 0: (3, 4) at every step          -> 5 m at every step
///   scene 1: 0 at steps 1-5, (6, 8) at 6-10 -> 0 m, then 10 m
fn hand_made(dir: &Path) -> (PathBuf, PathBuf) {
    let (l, t) = (15, 10);
    let mut b = Batch {
        history_len: l,
        future_len: t,
        future: Some(Vec::new()),
        ..Batch::default()
    };
    let mut pred = Vec::new();
    for s in 0..2 {
        for i in 0..l {
            b.history.extend([0.0, (i as f32 - 14.0) * 6.0]);
            b.observed.push(u8::from(i % 3 != 0 || s == 0));
        }
        b.scene_sizes.push(1);
        for k in 1..=t {
            let y = k as f32 * 6.0;
            b.future.as_mut().unwrap().extend([0.0, y]);
            let (dx, dy) = match (s, k) {
                (0, _) => (3.0, 4.0),
                (_, k) if k <= 5 => (0.0, 0.0),
                _ => (6.0, 8.0),
            };
            pred.extend([dx, y + dy]);
        }
    }
    b.metadata.insert(PRESET_KEY.into(), "highd".into());
    let (bp, pp) = (dir.join("b.safetensors"), dir.join("theirs.safetensors"));
    b.write(&bp).unwrap();
    write_prediction(&pp, &pred, t, &BTreeMap::new()).unwrap();
    (bp, pp)
}

#[test]
fn metrics_of_hand_made_predictions_equal_the_hand_computed_values() {
    let dir = tempfile::tempdir().unwrap();
    let (b, p) = hand_made(dir.path());
    for ext in ["csv", "json"] {
        let out = dir.path().join(format!("t.{ext}"));
        let o = mtft(&args!["eval", "-i", b, "--predictions", p, "-o", out]);
        ok(&o);
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(stdout.contains("as observed  theirs"), "{stdout}");
        let (rmse1, rmse2) = (2.5, 18.75f64.sqrt());
        let (step1, step2) = (12.5f64.sqrt(), 62.5f64.sqrt());
        if ext == "csv" {
            let t = table(&out);
            let r = &t[&("as observed".to_string(), "theirs".to_string())];
            // Paper RMSE at 1 s: (5 steps x 25) over 2 samples x 5 steps x 2 coordinates.
            close(num(r, "paper_rmse_1s"), rmse1);
            // At 2 s: (10 x 25 + 5 x 100) / 40.
            close(num(r, "paper_rmse_2s"), rmse2);
            // Per-step at step 5: sqrt((25 + 0) / 2); at step 10: sqrt((25 + 100) / 2).
            close(num(r, "per_step_rmse_1s"), step1);
            close(num(r, "per_step_rmse_2s"), step2);
            // ADE, FDE, MR over the first 1 s: scene 0 is off by 5 m, scene 1 exact.
            close(num(r, "ade_1s"), 2.5);
            close(num(r, "fde_1s"), 2.5);
            close(num(r, "mr_1s"), 0.5);
            close(num(r, "ade_2s"), 5.0);
            close(num(r, "fde_2s"), 7.5);
            close(num(r, "mr_2s"), 1.0);
            close(num(r, "ade"), 5.0); // (5 + (0 * 5 + 10 * 5) / 10) / 2
            close(num(r, "fde"), 7.5); // (5 + 10) / 2
            close(num(r, "mr"), 1.0); // both above 2 m
            close(num(r, "missing_share_mean"), 2.5 / 15.0); // scene 1 misses 5 of 15
            assert!(!t.keys().any(|k| k.1 != "theirs"));
        } else {
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
            let m = &v["rows"][0]["metrics"];
            close(
                m["horizons"][1]["metrics"]["paper_rmse"].as_f64().unwrap(),
                rmse2,
            );
            close(m["overall"]["fde"].as_f64().unwrap(), 7.5);
            assert_eq!(v["rate_hz"], 5.0);
        }
    }
}

#[test]
fn cv_is_exact_on_constant_speed_logs_in_every_bucket_and_rule() {
    let dir = tempfile::tempdir().unwrap();
    for rule in ["released", "exact"] {
        let out = dir.path().join(format!("{rule}.csv"));
        ok(&mtft(&args![
            "eval",
            "-i",
            logs("highd/01_tracks.csv"),
            "--model",
            "cv,kf-cv,kf-ca",
            "--rule",
            rule,
            "-o",
            out
        ]));
        let t = table(&out);
        assert_eq!(t.len(), 4 * 3, "as observed + 3 buckets, 3 models");
        for ((bucket, model), r) in &t {
            assert_eq!(r["rule"], rule);
            if bucket != "as observed" {
                assert_eq!(
                    format!(
                        "({},{}%]",
                        num(r, "bucket_lo") * 100.0,
                        num(r, "bucket_hi") * 100.0
                    ),
                    *bucket
                );
            }
            if model == "cv" {
                for k in ["paper_rmse_5s", "per_step_rmse_5s", "ade", "fde"] {
                    assert!(num(r, k) < 1e-4, "{bucket} {model} {k} = {}", r[k]);
                }
            }
            assert!(num(r, "mr") <= 1.0 && num(r, "ade").is_finite());
            let (lo, hi, scenes) = (
                num(r, "missing_share_min"),
                num(r, "missing_share_max"),
                num(r, "scenes"),
            );
            assert!(scenes > 0.0, "{bucket}");
            match (rule, bucket.as_str()) {
                (_, "as observed") => assert_eq!(hi, 0.0, "highway fixture targets are complete"),
                // The released rule hides k in int(L*lo)..int(L*hi)-1 of L = 15 steps.
                ("released", "(0,30%]") => {
                    assert!(lo >= 0.0 && hi <= 3.0 / 15.0 + 1e-12, "{lo} {hi}")
                }
                ("released", "(30,60%]") => assert!(
                    lo >= 4.0 / 15.0 - 1e-12 && hi <= 8.0 / 15.0 + 1e-12,
                    "{lo} {hi}"
                ),
                ("released", "(60,90%]") => assert!(
                    lo >= 9.0 / 15.0 - 1e-12 && hi <= 12.0 / 15.0 + 1e-12,
                    "{lo} {hi}"
                ),
                // The exact rule lands in (lo, hi].
                ("exact", "(0,30%]") => assert!(lo > 0.0 && hi <= 0.3 + 1e-12, "{lo} {hi}"),
                ("exact", "(30,60%]") => assert!(lo > 0.3 && hi <= 0.6 + 1e-12, "{lo} {hi}"),
                ("exact", "(60,90%]") => assert!(lo > 0.6 && hi <= 0.9 + 1e-12, "{lo} {hi}"),
                other => panic!("unexpected row {other:?}"),
            }
        }
        // The Kalman filters lose accuracy as more is hidden; the table shows it.
        let fde = |b: &str| num(&t[&(b.to_string(), "kf-ca".to_string())], "fde");
        assert!(fde("(60,90%]") > fde("as observed"));
    }
}

#[test]
fn the_same_seed_gives_the_same_bytes_and_another_seed_other_masks() {
    let dir = tempfile::tempdir().unwrap();
    let run = |seed: &str, name: &str| {
        let out = dir.path().join(name);
        let o = mtft(&args![
            "eval",
            "-i",
            logs("ngsim/trajectories-0400-0415.txt"),
            "-w",
            tiny(),
            "--model",
            "mtft,kf-cv",
            "--seed",
            seed,
            "-o",
            out
        ]);
        ok(&o);
        (o.stdout, std::fs::read(&out).unwrap())
    };
    let a = run("7", "a.json");
    let b = run("7", "b.json");
    assert_eq!(a, b, "same seed, same stdout and file");
    let c = run("8", "c.json");
    assert_ne!(a.1, c.1, "another seed hides other steps");
    let v: serde_json::Value = serde_json::from_slice(&a.1).unwrap();
    assert_eq!(
        v["preset"], "highd",
        "the weights' preset (a 5 Hz highway model on NGSIM logs)"
    );
    assert_eq!(v["models"], serde_json::json!(["mtft", "kf-cv"]));
    assert_eq!(
        v["horizons_s"],
        serde_json::json!([1.0, 2.0, 3.0, 4.0, 5.0])
    );
}

#[test]
fn urban_presets_report_up_to_three_seconds() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("t.csv");
    let o = mtft(&args![
        "eval",
        "-i",
        logs("argoverse1"),
        "--model",
        "cv,kf-ca",
        "--buckets",
        "0-30",
        "-o",
        out
    ]);
    ok(&o);
    let head = std::fs::read_to_string(&out).unwrap();
    let head = head.lines().next().unwrap();
    assert!(
        head.contains("paper_rmse_3s") && !head.contains("paper_rmse_4s"),
        "{head}"
    );
    let t = table(&out);
    assert_eq!(t.len(), 2 * 2);
    assert_eq!(
        num(&t[&("(0,30%]".to_string(), "cv".to_string())], "scenes"),
        4.0
    );
    let err = stderr(&o);
    assert!(
        err.contains("evaluated 4 scenes (4 targets) from 4 inputs")
            && err.contains("skipped: none"),
        "{err}"
    );
}

#[test]
fn a_prepared_folder_gives_the_same_table_as_its_logs() {
    let dir = tempfile::tempdir().unwrap();
    let prepared = dir.path().join("prepared");
    ok(&mtft(&args![
        "prepare",
        logs("highd/01_tracks.csv"),
        "--preset",
        "highd",
        "--split",
        "none",
        "-o",
        prepared,
        "-q"
    ]));
    let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
    ok(&mtft(&args![
        "eval",
        "-i",
        logs("highd/01_tracks.csv"),
        "-m",
        "kf-cv",
        "--rule",
        "exact",
        "-o",
        a
    ]));
    ok(&mtft(&args![
        "eval", "-i", prepared, "-m", "kf-cv", "--rule", "exact", "-o", b
    ]));
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
}

#[test]
fn errors_are_explained() {
    let dir = tempfile::tempdir().unwrap();
    // The default models include mtft: without weights for highd, say what is needed.
    let o = mtft(&args!["eval", "-i", logs("highd/01_tracks.csv")]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("no weights for the highd preset") && stderr(&o).contains("--model cv"),
        "{}",
        stderr(&o)
    );
    // Weights of another rate than the logs'.
    let o = mtft(&args![
        "eval",
        "-i",
        logs("argoverse1"),
        "-w",
        tiny(),
        "--preset",
        "argoverse"
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("tiny.safetensors"), "{}", stderr(&o));
    // A table format we cannot tell, before any work.
    let o = mtft(&args![
        "eval",
        "-i",
        logs("highd/01_tracks.csv"),
        "-m",
        "cv",
        "-o",
        dir.path().join("t.xlsx")
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("t.xlsx"), "{}", stderr(&o));
    // Bad buckets and rules.
    let o = mtft(&args![
        "eval",
        "-i",
        logs("highd/01_tracks.csv"),
        "-m",
        "cv",
        "--buckets",
        "30-10"
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--buckets `30-10`"), "{}", stderr(&o));
    assert_eq!(
        mtft(&args![
            "eval",
            "-i",
            logs("highd/01_tracks.csv"),
            "--rule",
            "sometimes"
        ])
        .status
        .code(),
        Some(2)
    );
    // Nothing to evaluate: exit code 3.
    let short = dir.path().join("short.csv");
    std::fs::write(&short, "time,id,x,y\n0.0,a,1.0,2.0\n0.1,a,2.0,2.0\n").unwrap();
    let o = mtft(&args!["eval", "-i", short, "-m", "cv"]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    // A batch without ground truth.
    let o = mtft(&args![
        "eval",
        "-i",
        fixtures().join("tiny/tiny_case.safetensors"),
        "-m",
        "cv"
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("no ground truth"), "{}", stderr(&o));
}

#[test]
fn ablations_named_on_the_command_line_share_one_table() {
    use mtft_core::{weights, Config, Preset, Storage, Variant};
    let dir = tempfile::tempdir().unwrap();
    let mut files = Vec::new();
    for (name, variant) in [("m-tf", Variant::MTf), ("v-tf", Variant::VTf)] {
        let c = Config::preset(Preset::Highd)
            .with_variant(variant)
            .with_hidden(16);
        let path = dir.path().join(format!("{name}.safetensors"));
        weights::save(
            &path,
            &weights::init(&c, 3).unwrap(),
            &c,
            &BTreeMap::new(),
            Storage::F32,
        )
        .unwrap();
        files.push(path);
    }
    let out = dir.path().join("t.csv");
    let models = format!(
        "mtft,m-tf={},v-tf={},cv",
        files[0].display(),
        files[1].display()
    );
    let o = mtft(&args![
        "eval",
        "-i",
        logs("highd/01_tracks.csv"),
        "-w",
        tiny(),
        "--model",
        models,
        "--buckets",
        "60-90",
        "-o",
        out
    ]);
    ok(&o);
    let t = table(&out);
    let names: Vec<&str> = t
        .keys()
        .filter(|k| k.0 == "(60,90%]")
        .map(|k| k.1.as_str())
        .collect();
    assert_eq!(names.len(), 4);
    for m in ["mtft", "m-tf", "v-tf", "cv"] {
        assert!(names.contains(&m), "{names:?}");
    }
    // Different weights, different numbers; the same masks for all (same scenes, same shares).
    let row = |m: &str| &t[&("(60,90%]".to_string(), m.to_string())];
    assert_ne!(row("m-tf")["ade"], row("v-tf")["ade"]);
    assert_eq!(
        row("m-tf")["missing_share_mean"],
        row("cv")["missing_share_mean"]
    );
    // A name given twice is refused.
    let o = mtft(&args![
        "eval",
        "-i",
        logs("highd/01_tracks.csv"),
        "--model",
        "cv,cv"
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("`cv` is given twice"), "{}", stderr(&o));
}
