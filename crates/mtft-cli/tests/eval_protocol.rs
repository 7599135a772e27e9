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

/// Two highd scenes of a lone target driving 6 m per step along y (L = 15, T steps),
/// observed where `observed(scene, step)`; and predictions off the truth by
/// `off(scene, step)` (steps 1..=T).
fn straight_ahead(
    t: usize,
    observed: impl Fn(usize, usize) -> bool,
    off: impl Fn(usize, usize) -> (f32, f32),
) -> (Batch, Vec<f32>) {
    let l = 15;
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
            b.observed.push(u8::from(observed(s, i)));
        }
        b.scene_sizes.push(1);
        for k in 1..=t {
            let y = k as f32 * 6.0;
            b.future.as_mut().unwrap().extend([0.0, y]);
            let (dx, dy) = off(s, k);
            pred.extend([dx, y + dy]);
        }
    }
    b.metadata.insert(PRESET_KEY.into(), "highd".into());
    (b, pred)
}

/// Writes [`straight_ahead`]'s scenes and predictions into `dir`.
fn write_case(dir: &Path, (b, pred): (Batch, Vec<f32>), name: &str) -> (PathBuf, PathBuf) {
    let (bp, pp) = (
        dir.join("b.safetensors"),
        dir.join(format!("{name}.safetensors")),
    );
    b.write(&bp).unwrap();
    write_prediction(&pp, &pred, b.future_len, &BTreeMap::new()).unwrap();
    (bp, pp)
}

/// Two scenes at 5 Hz, T = 10 (2 s), ground truth straight ahead; predictions off by:
///   scene 0: (3, 4) at every step          -> 5 m at every step
///   scene 1: 0 at steps 1-5, (6, 8) at 6-10 -> 0 m, then 10 m
fn hand_made(dir: &Path) -> (PathBuf, PathBuf) {
    let case = straight_ahead(
        10,
        |s, i| i % 3 != 0 || s == 0,
        |s, k| match (s, k) {
            (0, _) => (3.0, 4.0),
            (_, k) if k <= 5 => (0.0, 0.0),
            _ => (6.0, 8.0),
        },
    );
    write_case(dir, case, "theirs")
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
        let words = |l: &str| l.split_whitespace().take(3).collect::<Vec<_>>().join(" ");
        assert!(
            stdout.lines().any(|l| words(l) == "as observed theirs"),
            "{stdout}"
        );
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
        assert_eq!(
            t.len(),
            5 * 3,
            "as observed + 3 buckets + last step missing, 3 models"
        );
        for ((bucket, model), r) in &t {
            assert_eq!(r["rule"], rule);
            if bucket != "as observed" && bucket != "last step missing" {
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
                // Copies of the bucket rows: (0, 90%] by either rule.
                (_, "last step missing") => assert!(lo > 0.0 && hi <= 0.9 + 1e-12, "{lo} {hi}"),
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

/// `--draws N` hides every scene N times in each bucket and pools the copies: the first
/// draw is the single draw's, draw k is the same whatever N, so a row of N draws is the
/// mean of its draws' rows (the released rule keeps every copy and the futures are
/// whole, so each draw weighs the same).
#[test]
fn draws_pool_independent_hidings_whose_first_is_the_single_draw() {
    let dir = tempfile::tempdir().unwrap();
    let run = |draws: &str| {
        let out = dir.path().join(format!("draws{draws}.csv"));
        let o = mtft(&args![
            "eval",
            "-i",
            logs("argoverse1"),
            "-m",
            "kf-cv,kf-ca",
            "--draws",
            draws,
            "-o",
            out
        ]);
        ok(&o);
        (String::from_utf8_lossy(&o.stdout).into_owned(), table(&out))
    };
    let (text1, one) = run("1");
    let (_, two) = run("2");
    let (text3, three) = run("3");
    assert!(!text1.contains("draws"), "{text1}");
    assert!(
        text3.contains("3 hiding draws per scene and bucket"),
        "{text3}"
    );
    for ((bucket, model), row1) in &one {
        let (row2, row3) = (
            &two[&(bucket.clone(), model.clone())],
            &three[&(bucket.clone(), model.clone())],
        );
        assert_eq!(row3["draws"], "3");
        if bucket == "as observed" {
            // Nothing is hidden there: one copy, the same numbers.
            for (col, v) in row1 {
                if col != "draws" {
                    assert_eq!(&row3[col], v, "{bucket} {model} {col}");
                }
            }
            continue;
        }
        if bucket == "last step missing" {
            continue; // its copies per draw differ in number
        }
        let scenes = num(row1, "scenes");
        assert_eq!(num(row3, "scenes"), 3.0 * scenes, "{bucket} {model}");
        for col in ["ade", "fde", "missing_share_mean"] {
            let d0 = num(row1, col);
            let d1 = 2.0 * num(row2, col) - d0;
            let d2 = 3.0 * num(row3, col) - 2.0 * num(row2, col);
            assert!(
                d1 > 0.0 && d2 > 0.0,
                "{bucket} {model} {col}: {d0} {d1} {d2}"
            );
            assert!(
                (d1 - d0).abs() > 1e-6 && (d2 - d1).abs() > 1e-6,
                "{bucket} {model} {col}: the draws hide other steps ({d0} {d1} {d2})"
            );
        }
    }
    // A bad count is a usage error, and draws mean nothing for given predictions.
    let o = mtft(&args![
        "eval",
        "-i",
        logs("argoverse1"),
        "-m",
        "kf-cv",
        "--draws",
        "0"
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let o = mtft(&args![
        "eval",
        "-i",
        logs("argoverse1"),
        "--predictions",
        "p.safetensors",
        "--draws",
        "2"
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("--predictions"), "{}", stderr(&o));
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
    assert_eq!(t.len(), 3 * 2);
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
    for origin in ["last-observed", "current"] {
        let (a, b) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
        ok(&mtft(&args![
            "eval",
            "-i",
            logs("highd/01_tracks.csv"),
            "-m",
            "kf-cv",
            "--rule",
            "exact",
            "--origin",
            origin,
            "-o",
            a
        ]));
        ok(&mtft(&args![
            "eval", "-i", prepared, "-m", "kf-cv", "--rule", "exact", "--origin", origin, "-o", b
        ]));
        assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        assert!(table(&b).values().all(|r| r["origin"] == origin));
    }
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
    for (flag, bad) in [("--origin", "nowhere"), ("--hide-pattern", "sometimes")] {
        let o = mtft(&args![
            "eval",
            "-i",
            logs("highd/01_tracks.csv"),
            "-m",
            "cv",
            flag,
            bad
        ]);
        assert_eq!(o.status.code(), Some(2), "{flag}");
        assert!(stderr(&o).contains(bad), "{}", stderr(&o));
    }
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

/// The tables of the main binary before the origin and the hiding patterns existed
/// (`tests/expected/*.csv`, each written by that binary with the command in its name's
/// comment below): `--origin current` with the default pattern must give every one of
/// their cells, byte for byte for the baselines. The model's cells agree to 1e-9
/// relative: the engine sums in the CPU's SIMD width (pulp: AVX-512, AVX2 or none), so
/// their last digits differ between machines. The Argoverse table's mtft rows were of an
/// earlier default model and are left out; its Kalman rows still pin the protocol (the
/// same hidden steps and origin), and the shipped model is checked against NumPy in
/// `shipped_model.rs`.
#[test]
fn origin_current_reproduces_the_released_tables() {
    let expected = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/expected");
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, Vec<std::ffi::OsString>); 2] = [
        // mtft eval -i fixtures/logs/highd/01_tracks.csv -w fixtures/tiny/tiny.safetensors
        //   -m mtft,cv,kf-cv,kf-ca -o eval-highd-tiny-released.csv
        (
            "eval-highd-tiny-released.csv",
            args![
                "eval",
                "-i",
                logs("highd/01_tracks.csv"),
                "-w",
                tiny(),
                "-m",
                "mtft,cv,kf-cv,kf-ca"
            ]
            .to_vec(),
        ),
        // mtft eval -i fixtures/logs/argoverse1 -m mtft,kf-cv,kf-ca --rule exact
        //   -o eval-argoverse-exact.csv (its mtft rows since removed)
        (
            "eval-argoverse-exact.csv",
            args![
                "eval",
                "-i",
                logs("argoverse1"),
                "-m",
                "kf-cv,kf-ca",
                "--rule",
                "exact"
            ]
            .to_vec(),
        ),
    ];
    for (name, mut a) in cases {
        let out = dir.path().join(name);
        a.extend(args!["--origin", "current", "-o", out]);
        ok(&mtft(&a));
        let (want, got) = (table(&expected.join(name)), table(&out));
        assert!(!want.is_empty());
        for (key, row) in &want {
            let ours = got
                .get(key)
                .unwrap_or_else(|| panic!("{name}: no row {key:?}"));
            for (col, v) in row {
                let close = match (key.1.as_str(), ours[col].parse::<f64>(), v.parse::<f64>()) {
                    ("mtft", Ok(a), Ok(b)) => (a - b).abs() <= 1e-9 * b.abs().max(1.0),
                    _ => &ours[col] == v,
                };
                assert!(close, "{name} {key:?} {col}: {} against {v}", ours[col]);
            }
            assert_eq!(ours["origin"], "current");
            assert_eq!(ours["pattern"], "uniform");
        }
        // The only rows added are "last step missing", one per model.
        let models: std::collections::BTreeSet<_> = want.keys().map(|k| &k.1).collect();
        let extra: Vec<_> = got.keys().filter(|k| !want.contains_key(*k)).collect();
        assert_eq!(extra.len(), models.len(), "{extra:?}");
        assert!(
            extra.iter().all(|k| k.0 == "last step missing"),
            "{extra:?}"
        );
    }
}

/// Two scenes of one target and one neighbour at 5 Hz (L = 15, T = 25): the target at
/// (0.25 (i - 14), 6 (i - 14)) at step i, the neighbour 3 m to its side, the frame's
/// origin at the target's true position at the prediction time (step 14). Scene 1's
/// target misses its last 3 steps. `recentred` gives the same scenes moved by hand to
/// the 4th-last step, (-0.75, -18): every position of both rows and the future
/// + (0.75, 18). (All values are exact in f32.)
fn gap_scenes(recentred: bool) -> Batch {
    let (l, t) = (15, 25);
    let mut b = Batch {
        history_len: l,
        future_len: t,
        future: Some(Vec::new()),
        ..Batch::default()
    };
    for s in 0..2 {
        let (sx, sy) = if recentred && s == 1 {
            (0.75, 18.0)
        } else {
            (0.0, 0.0)
        };
        for row in 0..2 {
            for i in 0..l {
                let d = i as f32 - 14.0;
                let (x, y) = (0.25 * d + 3.0 * row as f32, 6.0 * d + 1.5 * row as f32);
                b.history.extend([x + sx, y + sy]);
                b.observed.push(u8::from(!(s == 1 && row == 0 && i >= 12)));
            }
        }
        b.scene_sizes.push(2);
        for k in 1..=t {
            let k = k as f32;
            b.future
                .as_mut()
                .unwrap()
                .extend([0.25 * k + sx, 6.0 * k + sy]);
        }
    }
    b.metadata.insert(PRESET_KEY.into(), "highd".into());
    b
}

#[test]
fn the_last_observed_origin_re_centres_on_the_fourth_last_step_with_neighbours_and_future() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (
        dir.path().join("gap.safetensors"),
        dir.path().join("recentred.safetensors"),
    );
    gap_scenes(false).write(&a).unwrap();
    gap_scenes(true).write(&b).unwrap();
    let run = |input: &Path, origin: &str, name: &str| {
        let out = dir.path().join(name);
        ok(&mtft(&args![
            "eval",
            "-i",
            input,
            "-w",
            tiny(),
            "-m",
            "mtft,kf-cv",
            "--buckets",
            "none",
            "--origin",
            origin,
            "-o",
            out
        ]));
        table(&out)
    };
    let last = run(&a, "last-observed", "a.csv");
    let by_hand = run(&b, "current", "b.csv");
    let current = run(&a, "current", "c.csv");
    let metrics = |t: &BTreeMap<(String, String), BTreeMap<String, String>>, row: &str| {
        let r = &t[&(row.to_string(), "mtft".to_string())];
        ["ade", "fde", "paper_rmse_2s", "per_step_rmse_1s"].map(|k| r[k].clone())
    };
    // The model sees exactly the scenes moved by hand: the target's history, its
    // neighbour (through the interaction) and the future all moved by (0, 18).
    for row in ["as observed", "last step missing"] {
        assert_eq!(metrics(&last, row), metrics(&by_hand, row), "{row}");
    }
    // The released frame is another input for MTFT (it is not translation invariant).
    assert_ne!(
        metrics(&last, "last step missing"),
        metrics(&current, "last step missing")
    );
    // Only scene 1 lacks its last step.
    let r = &last[&("last step missing".to_string(), "kf-cv".to_string())];
    assert_eq!(r["scenes"], "1");
    close(num(r, "missing_share_mean"), 3.0 / 15.0);
    assert_eq!(r["origin"], "last-observed");
}

/// Scene 0: complete history, predictions off by (3, 4) m at every step; scene 1: its
/// target's last step missing, predicted exactly. The "last step missing" row is scene 1.
#[test]
fn the_last_step_missing_row_holds_the_scenes_without_their_last_step() {
    let dir = tempfile::tempdir().unwrap();
    let case = straight_ahead(
        25,
        |s, i| s == 0 || i != 14,
        |s, _| if s == 0 { (3.0, 4.0) } else { (0.0, 0.0) },
    );
    let (bp, pp) = write_case(dir.path(), case, "p");
    let out = dir.path().join("t.csv");
    let o = mtft(&args!["eval", "-i", bp, "--predictions", pp, "-o", out]);
    ok(&o);
    assert!(String::from_utf8_lossy(&o.stdout).contains("\nlast step missing  p "));
    let tab = table(&out);
    let obs = &tab[&("as observed".to_string(), "p".to_string())];
    let last = &tab[&("last step missing".to_string(), "p".to_string())];
    close(num(obs, "ade"), 2.5);
    assert_eq!(last["scenes"], "1");
    close(num(last, "ade"), 0.0);
    close(num(last, "missing_share_mean"), 1.0 / 15.0);

    // Through the protocol: trailing hiding with the exact rule hides at least the last
    // step of every target, so the row pools the one real gap (as observed) and every
    // scene of the bucket; uniform hiding leaves some last steps.
    let run = |pattern: &str| {
        let out = dir.path().join(format!("{pattern}.json"));
        ok(&mtft(&args![
            "eval",
            "-i",
            bp,
            "-m",
            "cv",
            "--rule",
            "exact",
            "--buckets",
            "0-30",
            "--hide-pattern",
            pattern,
            "-o",
            out
        ]));
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        assert_eq!(v["pattern"], pattern);
        assert_eq!(v["origin"], "last-observed");
        let rows = v["rows"].as_array().unwrap().clone();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[2]["bucket"], "last step missing");
        rows[2]["scenes"].as_u64().unwrap()
    };
    assert_eq!(run("trailing"), 1 + 2);
    assert!(run("uniform") >= 1);
}

#[test]
fn every_pattern_hides_the_rule_s_share_and_trailing_hides_the_last_step() {
    let dir = tempfile::tempdir().unwrap();
    let mut last_rows = BTreeMap::new();
    for pattern in ["uniform", "contiguous", "trailing", "mix"] {
        let out = dir.path().join(format!("{pattern}.csv"));
        let o = mtft(&args![
            "eval",
            "-i",
            logs("highd/01_tracks.csv"),
            "-m",
            "cv",
            "--rule",
            "exact",
            "--hide-pattern",
            pattern,
            "-o",
            out
        ]);
        ok(&o);
        assert!(
            stderr(&o).contains(&format!("pattern {pattern}, origin last-observed")),
            "{}",
            stderr(&o)
        );
        let t = table(&out);
        assert_eq!(t.len(), 5, "as observed, 3 buckets, last step missing");
        let mut bucket_scenes = 0.0;
        for ((bucket, _), r) in &t {
            let (lo, hi) = (num(r, "missing_share_min"), num(r, "missing_share_max"));
            match bucket.as_str() {
                "(0,30%]" => assert!(lo > 0.0 && hi <= 0.3 + 1e-12, "{pattern} {lo} {hi}"),
                "(30,60%]" => assert!(lo > 0.3 && hi <= 0.6 + 1e-12, "{pattern} {lo} {hi}"),
                "(60,90%]" => assert!(lo > 0.6 && hi <= 0.9 + 1e-12, "{pattern} {lo} {hi}"),
                _ => continue,
            }
            bucket_scenes += num(r, "scenes");
            // CV does not care where the origin is: still exact on constant speed.
            assert!(num(r, "ade") < 1e-4, "{pattern} {bucket}");
        }
        let last = num(
            &t[&("last step missing".to_string(), "cv".to_string())],
            "scenes",
        );
        if pattern == "trailing" {
            assert_eq!(
                last, bucket_scenes,
                "every hidden copy misses its last step"
            );
        } else {
            assert!(last < bucket_scenes, "{pattern}");
        }
        last_rows.insert(pattern, last);
    }
    assert!(
        last_rows["uniform"] < last_rows["trailing"] && last_rows["mix"] < last_rows["trailing"]
    );
}

/// `mtft eval --future optional` against the truth that `mtft predict` writes beside its
/// forecasts, scored here by hand: every track at every whole second, each horizon over the
/// targets known at its last step and their known steps.
#[test]
fn incomplete_futures_are_scored_over_their_known_steps() {
    let dir = tempfile::tempdir().unwrap();
    let (pred, tab) = (dir.path().join("p.csv"), dir.path().join("t.csv"));
    let common = args![
        "-i",
        logs("argoverse1"),
        "-m",
        "kf-cv",
        "--targets",
        "all",
        "--future",
        "optional"
    ];
    let mut predict = args!["predict", "-q", "-o", pred].to_vec();
    predict.extend(common.clone());
    ok(&mtft(&predict));
    let mut eval = args!["eval", "-q", "--buckets", "none", "-o", tab].to_vec();
    eval.extend(common);
    ok(&mtft(&eval));

    // Per target: the Euclidean error at each step whose truth the log holds.
    let text = std::fs::read_to_string(&pred).unwrap();
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap().split(',').collect();
    let col = |name: &str| head.iter().position(|h| *h == name).unwrap();
    let mut errors: BTreeMap<(String, String, String), Vec<Option<f64>>> = BTreeMap::new();
    for line in lines {
        let r = split(line);
        let key = (
            r[col("recording")].clone(),
            r[col("target_id")].clone(),
            r[col("prediction_time")].clone(),
        );
        let step: usize = r[col("step")].parse().unwrap();
        let e = errors.entry(key).or_insert_with(|| vec![None; 30]);
        if !r[col("true_x")].is_empty() {
            let v = |c: &str| r[col(c)].parse::<f64>().unwrap();
            e[step - 1] = Some((v("x") - v("true_x")).hypot(v("y") - v("true_y")));
        }
    }
    let at = |steps: usize| {
        let scored: Vec<&Vec<Option<f64>>> =
            errors.values().filter(|e| e[steps - 1].is_some()).collect();
        let ade = scored
            .iter()
            .map(|e| {
                let known: Vec<f64> = e[..steps].iter().flatten().copied().collect();
                known.iter().sum::<f64>() / known.len() as f64
            })
            .sum::<f64>()
            / scored.len() as f64;
        let fde = scored.iter().map(|e| e[steps - 1].unwrap()).sum::<f64>() / scored.len() as f64;
        (scored.len(), ade, fde)
    };
    let rows = table(&tab);
    let row = &rows[&("as observed".to_string(), "kf-cv".to_string())];
    assert_eq!(num(row, "scenes") as usize, errors.len());
    let (n3, ade3, fde3) = at(30);
    let (n1, ade1, fde1) = at(10);
    // Some targets leave the log early: the horizons score fewer of them, fewer the later.
    assert!(n3 < n1 && n1 < errors.len(), "{n3} {n1} {}", errors.len());
    assert_eq!(num(row, "scored") as usize, n3);
    assert_eq!(num(row, "scored_3s") as usize, n3);
    assert_eq!(num(row, "scored_1s") as usize, n1);
    // The CSV of predict rounds positions; the errors agree to well under a millimetre.
    let near = |a: f64, b: f64| assert!((a - b).abs() < 1e-4, "{a} != {b}");
    near(num(row, "ade"), ade3);
    near(num(row, "fde"), fde3);
    near(num(row, "ade_1s"), ade1);
    near(num(row, "fde_1s"), fde1);
}

#[test]
fn the_default_re_centres_so_both_origins_agree_and_single_pass_differs() {
    // The shipped default records re-centring and mirror averaging: with the origin at
    // a hidden target's true position (current) it forecasts exactly as with the origin
    // at its last observed position; --single-pass runs one pass and scores otherwise.
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, extra: &[&str]| {
        let out = dir.path().join(name);
        let mut a: Vec<std::ffi::OsString> = ["eval", "-i"].iter().map(Into::into).collect();
        a.push(logs("argoverse1").into());
        a.extend(["-m", "mtft,kf-ca", "-q", "-o"].iter().map(Into::into));
        a.push(out.clone().into());
        a.extend(extra.iter().map(Into::into));
        ok(&mtft(&a));
        table(&out)
    };
    let last = run("last.csv", &["--origin", "last-observed"]);
    let current = run("current.csv", &["--origin", "current"]);
    let single = run("single.csv", &["--origin", "current", "--single-pass"]);
    let hidden = ("(60,90%]".to_string(), "mtft".to_string());
    // Equal up to f32 rounding of the two frames' positions (micrometres).
    for key in last.keys().filter(|k| k.1 == "mtft") {
        for col in ["ade", "fde"] {
            let (a, b) = (num(&last[key], col), num(&current[key], col));
            assert!((a - b).abs() < 1e-5, "{key:?} {col}: {a} != {b}");
        }
    }
    assert!((num(&current[&hidden], "ade") - num(&single[&hidden], "ade")).abs() > 1e-3);
    // The baseline is not a model: it has no passes to drop.
    let kf = ("(60,90%]".to_string(), "kf-ca".to_string());
    close(num(&current[&kf], "ade"), num(&single[&kf], "ade"));
}
