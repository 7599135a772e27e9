//! The real `mtft` binary on hostile names and outputs: recordings of the same name,
//! ids and cells that hold control characters, formulas or megabytes, signals during
//! the write, long, read-only or special output paths, mistyped rules.

use std::ffi::OsStr;
use std::path::Path;
use std::process::{Command, Output, Stdio};

use mtft_core::data::{self, Format, Input, ReadOptions};

use super::{exits, logs, mtft, stderr};

/// `mtft predict -m cv -q -i INPUTS... -o OUT EXTRA...`.
fn predict(inputs: &[&Path], out: &Path, extra: &[&str]) -> Output {
    let mut a: Vec<&OsStr> = vec![
        "predict".as_ref(),
        "-m".as_ref(),
        "cv".as_ref(),
        "-q".as_ref(),
    ];
    for i in inputs {
        a.extend(["-i".as_ref(), i.as_os_str()]);
    }
    a.extend(["-o".as_ref(), out.as_os_str()]);
    a.extend(extra.iter().map(OsStr::new));
    mtft(&a)
}

/// The distinct values of a CSV output's first column.
fn recordings(csv: &str) -> Vec<String> {
    let mut r: Vec<String> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().to_string())
        .collect();
    r.sort();
    r.dedup();
    r
}

/// A generic CSV log: `tracks` vehicles 100 m apart, `steps` samples at 10 Hz.
fn generic_log(path: &Path, tracks: usize, steps: usize) {
    let mut s = String::from("time,id,x,y\n");
    for t in 0..steps {
        for i in 0..tracks {
            s.push_str(&format!(
                "{:.1},v{i},{:.2},{:.1}\n",
                t as f64 / 10.0,
                i as f64 * 100.0 + t as f64 * 1.5,
                i as f64 * 7.0
            ));
        }
    }
    std::fs::write(path, s).unwrap();
}

/// A generic CSV log of two vehicles whose ids are `a` and `b`.
fn two_ids(path: &Path, a: &str, b: &str) {
    let mut s = String::from("time,id,x,y\n");
    for t in 0..30 {
        let t = t as f64 / 10.0;
        s.push_str(&format!(
            "{t:.1},{a},{:.2},-5\n{t:.1},{b},-{:.2},40\n",
            t * 15.0,
            t * 10.0
        ));
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn a_file_given_twice_is_read_once_and_same_stems_are_named_by_their_folders() {
    let dir = tempfile::tempdir().unwrap();
    let logs_dir = dir.path().join("logs");
    for sub in ["a", "b"] {
        std::fs::create_dir_all(logs_dir.join(sub)).unwrap();
        std::fs::copy(logs("argoverse1/1.csv"), logs_dir.join(sub).join("1.csv")).unwrap();
    }
    let a1 = logs_dir.join("a/1.csv");
    let once = dir.path().join("once.csv");
    exits(&predict(&[&a1], &once, &[]), 0);
    // The same file twice, also through another spelling: every row once.
    let twice = dir.path().join("twice.csv");
    let other = logs_dir.join("b/../a/1.csv");
    exits(&predict(&[&a1, &a1, &other], &twice, &[]), 0);
    assert_eq!(
        std::fs::read(&once).unwrap(),
        std::fs::read(&twice).unwrap()
    );
    // a/1.csv and b/1.csv: two recordings, `a/1` and `b/1`; a file alone and in its
    // folder counts once.
    let both = dir.path().join("both.csv");
    exits(&predict(&[&a1, &logs_dir], &both, &[]), 0);
    let text = std::fs::read_to_string(&both).unwrap();
    assert_eq!(recordings(&text), ["a/1", "b/1"]);
    let once_rows = std::fs::read_to_string(&once).unwrap().lines().count() - 1;
    assert_eq!(text.lines().count() - 1, 2 * once_rows);
    // prepare names them the same way.
    let prep = dir.path().join("prep");
    let o = mtft(&[
        OsStr::new("prepare"),
        logs_dir.as_os_str(),
        "--preset".as_ref(),
        "argoverse".as_ref(),
        "--split".as_ref(),
        "none".as_ref(),
        "-o".as_ref(),
        prep.as_os_str(),
    ]);
    exits(&o, 0);
    let b = mtft_core::Batch::read(&prep.join("all.safetensors")).unwrap();
    let names = &b.metadata[mtft_core::data::scene::keys::RECORDINGS];
    assert!(
        names.contains("\"a/1\"") && names.contains("\"b/1\""),
        "{names}"
    );
    // Same stem, same folder, other extension: named with the extension.
    let mcap = logs_dir.join("a/1.mcap");
    let rec = data::read_input(
        &Input {
            path: a1.clone(),
            format: Format::Argoverse,
        },
        &ReadOptions::default(),
    )
    .unwrap();
    data::readers::mcap::write(&rec, &mcap).unwrap();
    let mixed = dir.path().join("mixed.csv");
    exits(&predict(&[&a1, &mcap], &mixed, &[]), 0);
    assert_eq!(
        recordings(&std::fs::read_to_string(&mixed).unwrap()),
        ["a/1.csv", "a/1.mcap"]
    );
}

#[test]
fn mcap_channels_that_name_the_same_recording_are_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let rec = data::read_input(
        &Input {
            path: logs("argoverse1/1.csv"),
            format: Format::Argoverse,
        },
        &ReadOptions::default(),
    )
    .unwrap()
    .remove(0);
    // Another channel (the writer merges identical channels: other metadata) of the
    // same recording name.
    let mut other = rec.clone();
    other.format = Format::Csv;
    for t in &mut other.tracks {
        t.id = format!("{}-other", t.id);
    }
    let one = dir.path().join("one.mcap");
    data::readers::mcap::write(&[rec.clone(), other], &one).unwrap();
    let out = dir.path().join("p.csv");
    let o = predict(&[&one], &out, &[]);
    exits(&o, 1);
    assert!(
        stderr(&o).contains("recording `1` is also the name of another recording of this file")
            && stderr(&o).contains("one.mcap"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    // Two files, one channel each, both named `1`.
    let x = dir.path().join("x.mcap");
    let y = dir.path().join("y.mcap");
    data::readers::mcap::write(std::slice::from_ref(&rec), &x).unwrap();
    data::readers::mcap::write(std::slice::from_ref(&rec), &y).unwrap();
    let o = predict(&[&x, &y], &out, &[]);
    exits(&o, 1);
    assert!(
        stderr(&o).contains("y.mcap: recording `1` is also the name of a recording of")
            && stderr(&o).contains("x.mcap"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn control_characters_are_escaped_in_errors_and_replaced_in_plots() {
    let dir = tempfile::tempdir().unwrap();
    // An escape sequence in a cell that is reported.
    let log = dir.path().join("bad.csv");
    std::fs::write(
        &log,
        "time,id,x,y\n0,a,1,2\n0.1,a,\x1b]0;owned\x07\x1b[2J,2\n",
    )
    .unwrap();
    let o = predict(&[&log], &dir.path().join("p.csv"), &[]);
    exits(&o, 1);
    let err = stderr(&o);
    assert!(!err.contains('\x1b') && !err.contains('\x07'), "{err:?}");
    assert!(err.contains("\\x1b]0;owned\\x07\\x1b[2J"), "{err}");
    // Ids holding control characters: the SVG holds none of them.
    let ids = dir.path().join("ids.csv");
    two_ids(&ids, "car\x1b[31m", "bus\x01\x0c");
    let svg = dir.path().join("p.svg");
    exits(
        &predict(
            &[&ids],
            &dir.path().join("p.json"),
            &["--plot", svg.to_str().unwrap()],
        ),
        0,
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        !text.chars().any(|c| c.is_control() && c != '\n'),
        "{text:?}"
    );
    assert!(text.contains("car\u{fffd}[31m"), "{text}");
    // mtft plot draws the JSON the same way.
    let svg2 = dir.path().join("q.svg");
    let o = mtft(&[
        OsStr::new("plot"),
        dir.path().join("p.json").as_os_str(),
        "-o".as_ref(),
        svg2.as_os_str(),
    ]);
    exits(&o, 0);
    let text = std::fs::read_to_string(&svg2).unwrap();
    assert!(
        !text.chars().any(|c| c.is_control() && c != '\n'),
        "{text:?}"
    );
}

#[test]
fn formula_cells_get_an_apostrophe_and_numbers_stay_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("=HYPERLINK.csv");
    two_ids(&log, "=cmd|' /C calc'!A0", "-7");
    let out = dir.path().join("p.csv");
    exits(&predict(&[&log], &out, &[]), 0);
    let text = std::fs::read_to_string(&out).unwrap();
    let rows: Vec<Vec<&str>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert!(rows.iter().all(|r| r[0] == "'=HYPERLINK"), "{text}");
    assert!(rows.iter().any(|r| r[1] == "'=cmd|' /C calc'!A0"), "{text}");
    assert!(rows.iter().any(|r| r[1] == "-7"), "{text}");
    // Negative coordinates are numbers, as written.
    assert!(
        rows.iter()
            .any(|r| r[1] == "-7" && r[6].starts_with('-') && r[6].parse::<f64>().is_ok()),
        "{text}"
    );
}

#[test]
fn a_mistyped_target_rule_is_a_usage_error_naming_the_closest_rule() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    let log = logs("argoverse1/1.csv");
    let o = predict(&[&log], &out, &["--targets", "dataest"]);
    exits(&o, 2);
    let err = stderr(&o);
    assert!(
        err.contains("did you mean `dataset`?") && err.contains("ids:"),
        "{err}"
    );
    let o = predict(&[&log], &out, &["--targets", "everything"]);
    exits(&o, 2);
    assert!(!stderr(&o).contains("did you mean"), "{}", stderr(&o));
    // Ids: with the prefix, a comma list, or a single number.
    let text = std::fs::read_to_string(&log).unwrap();
    let id = text
        .lines()
        .nth(2)
        .unwrap()
        .split(',')
        .nth(1)
        .unwrap()
        .to_string();
    for rule in [format!("ids:{id}"), format!("{id},nonexistent")] {
        exits(&predict(&[&log], &out, &["--targets", &rule]), 0);
        let csv = std::fs::read_to_string(&out).unwrap();
        assert!(
            csv.lines()
                .skip(1)
                .all(|l| l.split(',').nth(1) == Some(id.as_str())),
            "{rule}"
        );
    }
    let o = predict(&[&log], &out, &["--targets", "12345"]);
    exits(&o, 3);
}

#[test]
fn an_id_longer_than_256_bytes_is_an_error_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    for len in [257, 50 << 20] {
        let log = dir.path().join("long.csv");
        two_ids(&log, "a", "b");
        let mut text = std::fs::read_to_string(&log).unwrap();
        text.push_str(&format!("3.0,{},1,1\n", "x".repeat(len)));
        std::fs::write(&log, text).unwrap();
        let o = predict(&[&log], &out, &[]);
        exits(&o, 1);
        let err = stderr(&o);
        assert!(
            err.contains("long.csv:62:2") && err.contains("at most 256 bytes"),
            "{}",
            &err[..err.len().min(2000)]
        );
        assert!(
            err.len() < 1000,
            "the id is not echoed: {} bytes",
            err.len()
        );
        assert!(!out.exists());
    }
    // 256 bytes is an id.
    let log = dir.path().join("ok.csv");
    two_ids(&log, &"y".repeat(256), "b");
    exits(&predict(&[&log], &out, &[]), 0);
}

#[test]
fn long_output_names_fit_and_read_only_outputs_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let log = logs("argoverse1/1.csv");
    for len in [247, 255] {
        let out = dir.path().join(format!("{}.csv", "n".repeat(len - 4)));
        exits(&predict(&[&log], &out, &[]), 0);
        assert!(std::fs::read_to_string(&out)
            .unwrap()
            .starts_with("recording,"));
    }
    use std::os::unix::fs::PermissionsExt;
    let ro = dir.path().join("ro.csv");
    std::fs::write(&ro, "mine").unwrap();
    std::fs::set_permissions(&ro, std::fs::Permissions::from_mode(0o444)).unwrap();
    let o = predict(&[&log], &ro, &[]);
    exits(&o, 1);
    assert!(
        stderr(&o).contains("ro.csv: the file is read-only"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(&ro).unwrap(), "mine");
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

#[test]
fn stdout_outputs_fail_loudly_and_plot_dash_is_stdout() {
    let dir = tempfile::tempdir().unwrap();
    let log = logs("argoverse1/1.csv");
    let bin = env!("CARGO_BIN_EXE_mtft");
    // `--plot -` with a file output: the SVG on stdout, no file named `-`.
    let o = Command::new(bin)
        .current_dir(dir.path())
        .args([
            "predict", "-m", "cv", "-q", "-o", "p.csv", "--plot", "-", "-i",
        ])
        .arg(&log)
        .output()
        .unwrap();
    exits(&o, 0);
    assert!(String::from_utf8_lossy(&o.stdout).starts_with("<svg"));
    assert!(!dir.path().join("-").exists());
    // Both on stdout: a usage error.
    let o = Command::new(bin)
        .current_dir(dir.path())
        .args(["predict", "-m", "cv", "-o", "-", "--plot", "-", "-i"])
        .arg(&log)
        .output()
        .unwrap();
    exits(&o, 2);
    assert!(!dir.path().join("-").exists());
    // stdout closed.
    let o = Command::new("sh")
        .arg("-c")
        .arg(format!(
            "exec '{bin}' predict -m cv -q -i '{}' -o - >&-",
            log.display()
        ))
        .output()
        .unwrap();
    exits(&o, 1);
    assert!(stderr(&o).contains("stdout is closed"), "{}", stderr(&o));
    // A reader that goes away: a broken pipe, exit 1 saying the output is incomplete.
    let mut child = Command::new(bin)
        .args([
            "predict", "-m", "cv", "-q", "--stride", "1", "-o", "-", "-i",
        ])
        .arg(&log)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    exits(&o, 1);
    assert!(stderr(&o).contains("incomplete"), "{}", stderr(&o));
}

/// Starts a run that writes a 46 MB CSV, sends `signal` as soon as its temporary file
/// exists; its exit code, or None when the run ended before the temporary was seen.
fn signal_during_write(dir: &Path, log: &Path, signal: &str) -> Option<i32> {
    let out = dir.join("big.csv");
    let mut child = Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args([
            "predict",
            "-m",
            "cv,kf-cv,kf-ca",
            "-q",
            "--stride",
            "1",
            "-i",
        ])
        .arg(log)
        .arg("-o")
        .arg(&out)
        .spawn()
        .unwrap();
    let start = std::time::Instant::now();
    loop {
        let tmp = std::fs::read_dir(dir)
            .unwrap()
            .any(|e| e.unwrap().file_name().to_string_lossy().ends_with(".tmp"));
        if tmp {
            let pid = child.id().to_string();
            assert!(Command::new("kill")
                .args([signal, &pid])
                .status()
                .unwrap()
                .success());
            let status = child.wait().unwrap();
            if out.exists() && status.success() {
                // The rename came first: too late, try again.
                std::fs::remove_file(&out).unwrap();
                return None;
            }
            assert!(!out.exists(), "no output after {signal}");
            return status.code();
        }
        if child.try_wait().unwrap().is_some() || start.elapsed().as_secs() > 120 {
            let _ = child.kill();
            let _ = child.wait();
            let _ = std::fs::remove_file(&out);
            return None;
        }
    }
}

#[test]
fn sigint_and_sigterm_during_the_write_leave_no_temporary_file() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("many.csv");
    generic_log(&log, 200, 60);
    let out_dir = dir.path().join("out");
    std::fs::create_dir(&out_dir).unwrap();
    for (signal, code) in [("-TERM", 143), ("-INT", 130)] {
        // The temporary lives while 46 MB are written and synced: caught at once, or
        // on a later try.
        let got = (0..5).find_map(|_| signal_during_write(&out_dir, &log, signal));
        assert_eq!(got, Some(code), "{signal}");
        let left: Vec<_> = std::fs::read_dir(&out_dir)
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert!(left.is_empty(), "{signal}: {left:?}");
    }
}
