//! The real `mtft` binary on the fixture files: predict, import, info.

use std::path::PathBuf;
use std::process::{Command, Output};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn mtft(args: &[&std::ffi::OsStr]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(args)
        .output()
        .expect("run mtft")
}

fn s(p: &std::path::Path) -> &std::ffi::OsStr {
    p.as_os_str()
}

fn arg(a: &str) -> &std::ffi::OsStr {
    std::ffi::OsStr::new(a)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `expected_prediction` of a fixture case, read without the library under test.
fn expected_prediction(path: &std::path::Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.tensor("expected_prediction")
        .unwrap()
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[test]
fn predict_writes_the_reference_prediction() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pred.safetensors");
    let case = fixtures().join("tiny/tiny_case.safetensors");
    let o = mtft(&[
        arg("predict"),
        arg("--weights"),
        s(&fixtures().join("tiny/tiny.safetensors")),
        arg("--input"),
        s(&case),
        arg("--output"),
        s(&out),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (pred, t) = mtft_core::batch::read_prediction(&out).unwrap();
    assert_eq!(t, 25);
    let want = expected_prediction(&case);
    let diff = pred
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert_eq!(pred.len(), want.len());
    assert!(diff < 1e-5, "{diff}");
}

#[test]
fn import_converts_a_pth_checkpoint_that_then_predicts() {
    let dir = tempfile::tempdir().unwrap();
    let st = dir.path().join("tiny.safetensors");
    let o = mtft(&[
        arg("import"),
        s(&fixtures().join("tiny/tiny.pth")),
        arg("--preset"),
        arg("highd"),
        arg("-o"),
        s(&st),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("48 tensors"), "{}", stderr(&o));
    // -q: the same file, nothing printed.
    let quiet = dir.path().join("quiet.safetensors");
    let o = mtft(&[
        arg("import"),
        s(&fixtures().join("tiny/tiny.pth")),
        arg("--preset"),
        arg("highd"),
        arg("-o"),
        s(&quiet),
        arg("-q"),
    ]);
    assert!(o.status.success() && o.stderr.is_empty() && o.stdout.is_empty());
    assert_eq!(std::fs::read(&quiet).unwrap(), std::fs::read(&st).unwrap());
    // The imported file records its preset: no --preset needed any more.
    let o = mtft(&[arg("info"), arg("--weights"), s(&st)]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success() && stdout.contains("preset highd") && stdout.contains("D = 16"),
        "{stdout}"
    );
    let pred = dir.path().join("p.safetensors");
    let case = fixtures().join("tiny/tiny_case.safetensors");
    let o = mtft(&[
        arg("predict"),
        arg("-w"),
        s(&st),
        arg("-i"),
        s(&case),
        arg("-o"),
        s(&pred),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn a_bad_checkpoint_fails_naming_the_tensor_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bad.safetensors");
    let o = mtft(&[
        arg("import"),
        s(&fixtures().join("tiny/tiny_bad_shape.pth")),
        arg("--preset"),
        arg("highd"),
        arg("-o"),
        s(&out),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("enc_l1.weight"), "{}", stderr(&o));
    assert!(!out.exists());
    assert_eq!(
        std::fs::read_dir(dir.path()).unwrap().count(),
        0,
        "no temporary file left"
    );
}

#[test]
fn predict_refuses_a_batch_of_another_preset() {
    let dir = tempfile::tempdir().unwrap();
    let o = mtft(&[
        arg("predict"),
        arg("-w"),
        s(&fixtures().join("tiny/tiny.safetensors")),
        arg("-i"),
        s(&fixtures().join("parity/argoverse.safetensors")),
        arg("-o"),
        s(&dir.path().join("p.safetensors")),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("argoverse preset, but the weights are a highd model"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn usage_errors_exit_2_and_missing_files_exit_1_naming_them() {
    assert_eq!(mtft(&[arg("predict")]).status.code(), Some(2));
    let o = mtft(&[
        arg("predict"),
        arg("-w"),
        arg("/nonexistent/w.safetensors"),
        arg("-i"),
        arg("x"),
        arg("-o"),
        arg("y.csv"),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        stderr(&o).contains("/nonexistent/w.safetensors"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn info_usage_shows_both_forms() {
    let o = mtft(&[arg("info"), arg("--help")]);
    let help = String::from_utf8_lossy(&o.stdout);
    assert!(help.contains("mtft info --batch <FILE>"), "{help}");
    assert!(help.contains("mtft info --weights <FILE>"), "{help}");
    let o = mtft(&[
        arg("info"),
        arg("--batch"),
        s(&fixtures().join("tiny/tiny_case.safetensors")),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = mtft(&[arg("info")]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
}

#[test]
fn info_names_the_frame_options_of_the_shipped_default() {
    let default = fixtures().join("../models/argoverse.safetensors");
    let o = mtft(&[arg("info"), arg("--weights"), s(&default)]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", stderr(&o));
    for option in [
        "(align_heading)",
        "(prior)",
        "(history_skip)",
        "(recentre)",
        "(mirror_average)",
        "(still_baseline)",
    ] {
        assert!(stdout.contains(option), "{option}: {stdout}");
    }
    // The tiny fixture is a release-shaped model: none of ours.
    let tiny = fixtures().join("tiny/tiny.safetensors");
    let o = mtft(&[arg("info"), arg("--weights"), s(&tiny)]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success()
            && !stdout.contains("(recentre)")
            && !stdout.contains("(mirror_average)")
    );
}

/// `mtft options` sets the options around a network and copies its weights and record
/// byte for byte; bad values are usage errors, and an ensemble is refused.
#[test]
fn options_set_the_forecast_options_and_keep_the_weights() {
    let dir = tempfile::tempdir().unwrap();
    let tiny = fixtures().join("tiny/tiny.safetensors");
    let out = dir.path().join("o.safetensors");
    let set = |from: &std::path::Path, mirror: &str, still: &str, to: &std::path::Path| {
        let o = mtft(&[
            arg("options"),
            s(from),
            arg("--mirror-average"),
            arg(mirror),
            arg("--still-baseline"),
            arg(still),
            arg("-o"),
            s(to),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    };
    set(&tiny, "on", "kf-cv", &out);
    let o = mtft(&[arg("info"), arg("--weights"), s(&out)]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("(mirror_average)") && stdout.contains("by kf-cv (still_baseline)"),
        "{stdout}"
    );
    assert!(!stdout.contains("(recentre)"), "not asked for: {stdout}");
    let (a, b) = (std::fs::read(&tiny).unwrap(), std::fs::read(&out).unwrap());
    let (a, b) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    assert_eq!(a.len(), b.len());
    for (name, t) in a.tensors() {
        let u = b.tensor(&name).unwrap();
        assert_eq!(
            (t.dtype(), t.shape(), t.data()),
            (u.dtype(), u.shape(), u.data()),
            "{name}"
        );
    }
    // And back: off and none undo them.
    let back = dir.path().join("back.safetensors");
    set(&out, "off", "none", &back);
    let o = mtft(&[arg("info"), arg("--weights"), s(&back)]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        !stdout.contains("(mirror_average)") && !stdout.contains("(still_baseline)"),
        "{stdout}"
    );

    for bad in [["--mirror-average", "yes"], ["--still-baseline", "kf-xx"]] {
        let o = mtft(&[
            arg("options"),
            s(&tiny),
            arg(bad[0]),
            arg(bad[1]),
            arg("-o"),
            s(&back),
        ]);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {}", stderr(&o));
    }
    // Over its own input: refused before anything is written.
    let o = mtft(&[arg("options"), s(&out), arg("-o"), s(&out)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    // An ensemble's networks are set before joining them.
    let ens = dir.path().join("ens.safetensors");
    let o = mtft(&[arg("ensemble"), s(&tiny), s(&out), arg("-o"), s(&ens)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = mtft(&[
        arg("options"),
        s(&ens),
        arg("--recentre"),
        arg("on"),
        arg("-o"),
        s(&back),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("ensemble of 2 networks"),
        "{}",
        stderr(&o)
    );
}
