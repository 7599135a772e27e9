//! `mtft prepare` and `mtft convert` as a user runs them: the real binary on fixture
//! logs and on files the tests break on purpose.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn mtft() -> Command {
    Command::new(env!("CARGO_BIN_EXE_mtft"))
}

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs")
}

fn run(args: &[&str]) -> Output {
    mtft().args(args).output().expect("run mtft")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn batch_files(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    v.sort();
    v
}

#[test]
fn prepare_argoverse_folder_writes_splits_and_manifest() {
    let out = tempfile::tempdir().unwrap();
    let o = run(&[
        "prepare",
        logs().join("argoverse1").to_str().unwrap(),
        "--preset",
        "argoverse",
        "-o",
        out.path().to_str().unwrap(),
        "--split",
        "50/0/50",
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    // The summary goes to stderr, as every command's: stdout is for data.
    assert!(stdout.is_empty(), "{stdout}");
    assert!(stderr.contains("4 inputs (argoverse)"), "{stderr}");
    assert!(
        stderr.contains("split by sequence: train 2, val 0, test 2"),
        "{stderr}"
    );
    assert_eq!(
        batch_files(out.path()),
        ["manifest.json", "test.safetensors", "train.safetensors"]
    );
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.path().join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["report"]["build"]["scenes"], 4);
    assert_eq!(manifest["builder"]["history_len"], 20);
    // `mtft info` reads what prepare wrote.
    let o = run(&[
        "info",
        "--batch",
        out.path().join("train.safetensors").to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stdout.contains("2 scenes"), "{stdout}");
    assert!(stdout.contains("mtft.preset = argoverse"), "{stdout}");
}

#[test]
fn same_input_same_bytes() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    for (dir, threads) in [(&a, "1"), (&b, "2")] {
        let o = mtft()
            .env("RAYON_NUM_THREADS", threads)
            .args([
                "prepare",
                logs().join("highd").to_str().unwrap(),
                logs().join("ngsim").to_str().unwrap(),
                "--preset",
                "highd",
                "--stride",
                "1",
                "-q",
                "-o",
                dir.path().to_str().unwrap(),
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", text(&o).1);
        assert!(o.stdout.is_empty(), "-q prints nothing");
    }
    for f in [
        "train.safetensors",
        "val.safetensors",
        "test.safetensors",
        "manifest.json",
    ] {
        let (x, y) = (
            std::fs::read(a.path().join(f)).unwrap(),
            std::fs::read(b.path().join(f)).unwrap(),
        );
        assert!(x == y, "{f} differs between runs");
    }
}

#[test]
fn bad_row_fails_with_file_line_column_and_leaves_no_output() {
    let dir = tempfile::tempdir().unwrap();
    let src = std::fs::read_to_string(logs().join("argoverse1/1.csv")).unwrap();
    let mut lines: Vec<&str> = src.lines().collect();
    let bad_line =
        "315971499.0250085,00000000-0000-0000-0000-000000070303,OTHERS,12.5.3,1133.77,PIT";
    lines[9] = bad_line;
    let bad = dir.path().join("bad.csv");
    std::fs::write(&bad, lines.join("\n")).unwrap();
    let out = dir.path().join("out");
    let o = run(&[
        "prepare",
        bad.to_str().unwrap(),
        "--preset",
        "argoverse",
        "-o",
        out.to_str().unwrap(),
        "--split",
        "none",
    ]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!(
            "{}:10:4 (column `X`): not a number: `12.5.3`",
            bad.display()
        )),
        "{stderr}"
    );
    assert!(
        !out.join("all.safetensors").exists(),
        "nothing written on error"
    );
    assert!(!out.join("manifest.json").exists());
    // --skip-bad-rows counts it and goes on.
    let o = run(&[
        "prepare",
        bad.to_str().unwrap(),
        "--preset",
        "argoverse",
        "-o",
        out.to_str().unwrap(),
        "--split",
        "none",
        "--skip-bad-rows",
    ]);
    let (_, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("rows: 1 skipped as malformed"), "{stderr}");
    assert!(
        stderr.contains("skipped: ") && stderr.contains(":10:4"),
        "{stderr}"
    );
    assert!(out.join("all.safetensors").exists());
}

#[test]
fn empty_and_unusable_inputs_say_so() {
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.csv");
    std::fs::write(&empty, "").unwrap();
    let o = run(&[
        "prepare",
        empty.to_str().unwrap(),
        "--preset",
        "ngsim",
        "-o",
        dir.path().join("o").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o).1.contains("empty.csv: the file is empty"),
        "{}",
        text(&o).1
    );
    // A log too short for any window.
    let short = dir.path().join("short.csv");
    std::fs::write(&short, "time,id,x,y\n0,a,0,0\n0.1,a,1,0\n").unwrap();
    let o = run(&[
        "prepare",
        short.to_str().unwrap(),
        "--preset",
        "ngsim",
        "-o",
        dir.path().join("o").to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(3));
    assert!(stderr.contains("no scene could be built"), "{stderr}");
    assert!(
        !dir.path().join("o").exists(),
        "the folder it created is removed"
    );
    // With --skip-bad-rows, the empty file is skipped with a warning and the rest used.
    let o = run(&[
        "prepare",
        empty.to_str().unwrap(),
        logs().join("argoverse1/1.csv").to_str().unwrap(),
        "--preset",
        "argoverse",
        "--split",
        "none",
        "--skip-bad-rows",
        "-o",
        dir.path().join("o2").to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(stderr.contains("1 inputs skipped as unusable"), "{stderr}");
    assert!(
        stderr.contains("warning: skipped input: ")
            && stderr.contains("empty.csv: the file is empty"),
        "{stderr}"
    );
    assert!(
        stderr.contains("split by vehicle: all 1") || stderr.contains("all 1"),
        "{stderr}"
    );
    // A usage error is exit code 2.
    let o = run(&[
        "prepare",
        short.to_str().unwrap(),
        "--preset",
        "nope",
        "-o",
        "x",
    ]);
    assert_eq!(o.status.code(), Some(2));
    let o = run(&[
        "prepare",
        short.to_str().unwrap(),
        "--preset",
        "ngsim",
        "-o",
        "x",
        "--targets",
        "ids:",
    ]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn generic_csv_flags_choose_columns_and_units() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("log.csv");
    let mut s = String::from("stamp;who;east;north\n");
    for k in 0..60 {
        s += &format!("{};car;{};0\n", k * 100, k as f64 * 3.0);
    }
    std::fs::write(&f, s).unwrap();
    let out = dir.path().join("o");
    let o = run(&[
        "prepare",
        f.to_str().unwrap(),
        "--preset",
        "argoverse",
        "-o",
        out.to_str().unwrap(),
        "--split",
        "none",
        "--time-column",
        "stamp",
        "--time-unit",
        "ms",
        "--id-column",
        "who",
        "--x-column",
        "east",
        "--y-column",
        "north",
        "--length-unit",
        "ft",
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}{stderr}");
    assert!(stderr.contains("split by vehicle: all 2"), "{stderr}");
    let b = mtft_core::Batch::read(out.join("all.safetensors")).unwrap();
    // 3 ft per 0.1 s: the first future step is 0.9144 m ahead.
    assert!((b.future.as_ref().unwrap()[0] - 0.9144).abs() < 1e-5);
}

#[test]
fn iargoverse_plot_draws_the_missing_share_histogram() {
    let out = tempfile::tempdir().unwrap();
    let svg = out.path().join("fig4.svg");
    let dir = out.path().join("prepared");
    let argoverse = logs().join("argoverse1");
    let o = run(&[
        "prepare",
        argoverse.to_str().unwrap(),
        "--preset",
        "iargoverse",
        "-o",
        dir.to_str().unwrap(),
        "--split",
        "none",
        "--plot",
        svg.to_str().unwrap(),
    ]);
    let (stdout, stderr) = text(&o);
    assert!(o.status.success(), "{stdout}\n{stderr}");
    let drawn = std::fs::read_to_string(&svg).unwrap();
    // The fixture gives one incomplete target, in the 0-10% bin (its text histogram too).
    assert!(
        stderr.contains("1 selected of 201 tracks examined"),
        "{stderr}"
    );
    assert!(
        drawn.starts_with("<svg") && drawn.contains(">1 (100.0%)<") && drawn.contains(">0-10%<"),
        "{drawn}"
    );
    // Another target rule has no such histogram: refused before anything is written.
    let other = out.path().join("other");
    let o = run(&[
        "prepare",
        argoverse.to_str().unwrap(),
        "--preset",
        "argoverse",
        "-o",
        other.to_str().unwrap(),
        "--plot",
        svg.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(
        text(&o).1.contains("--plot draws the missing shares"),
        "{}",
        text(&o).1
    );
    assert!(!other.exists());
}
