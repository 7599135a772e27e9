//! The real `mtft` binary on hostile input: forged batch files, absurd coordinates,
//! damaged logs, outputs that are the user's own files or special files. No case may
//! panic (exit 101), write a non-finite number, or replace a file it was not asked to.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use safetensors::tensor::TensorView;
use safetensors::Dtype;

// Recordings of the same name, text that is hostile to terminals, XML or spreadsheets,
// signals during the write, hostile output paths.
#[path = "hostile_input/names_and_outputs.rs"]
mod names_and_outputs;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn logs(rel: &str) -> PathBuf {
    fixtures().join("logs").join(rel)
}

fn mtft<S: AsRef<OsStr>>(args: &[S]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(args)
        .output()
        .expect("run mtft")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Exit code `code`, and never a panic.
fn exits(o: &Output, code: i32) {
    let err = stderr(o);
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(o.status.code(), Some(code), "{err}");
}

/// A batch file written by hand (no validation by the library under test).
fn raw_batch(path: &Path, n: usize, l: usize, sizes: &[i64], history: Option<Vec<f32>>) {
    let history: Vec<u8> = history
        .unwrap_or_else(|| (0..n * l * 2).map(|i| i as f32 * 0.1).collect())
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let observed = vec![1u8; n * l];
    let sizes_bytes: Vec<u8> = sizes.iter().flat_map(|v| v.to_le_bytes()).collect();
    let views = vec![
        (
            "history",
            TensorView::new(Dtype::F32, vec![n, l, 2], &history).unwrap(),
        ),
        (
            "observed",
            TensorView::new(Dtype::U8, vec![n, l], &observed).unwrap(),
        ),
        (
            "scene_sizes",
            TensorView::new(Dtype::I64, vec![sizes.len()], &sizes_bytes).unwrap(),
        ),
    ];
    let meta = Some(
        [("mtft.preset".to_string(), "highd".to_string())]
            .into_iter()
            .collect(),
    );
    std::fs::write(path, safetensors::serialize(views, meta).unwrap()).unwrap();
}

/// Every number of a CSV output parses as finite (empty cells allowed).
fn all_finite_csv(text: &str) {
    for (i, line) in text.lines().enumerate().skip(1) {
        for cell in line.split(',') {
            if let Ok(v) = cell.parse::<f64>() {
                assert!(v.is_finite(), "line {}: {line}", i + 1);
            }
        }
    }
}

#[test]
fn scene_sizes_that_wrap_around_are_an_error_not_a_panic() {
    let dir = tempfile::tempdir().unwrap();
    let b = dir.path().join("wrap.safetensors");
    raw_batch(&b, 9, 15, &[i64::MAX, i64::MAX, 11], None);
    for model in ["cv", "kf-ca"] {
        let o = mtft(&[
            OsStr::new("predict"),
            "-i".as_ref(),
            b.as_os_str(),
            "-m".as_ref(),
            model.as_ref(),
            "-o".as_ref(),
            dir.path().join("p.csv").as_os_str(),
        ]);
        exits(&o, 1);
        assert!(stderr(&o).contains("scene_sizes"), "{}", stderr(&o));
        assert!(!dir.path().join("p.csv").exists());
    }
    let o = mtft(&[OsStr::new("info"), "--batch".as_ref(), b.as_os_str()]);
    exits(&o, 1);
    assert!(stderr(&o).contains("wrap.safetensors"), "{}", stderr(&o));
}

/// A copy of the Argoverse fixture folder with `value` as X on line `line` of 148.csv.
fn folder_with_bad_x(dir: &Path, value: &str, line: usize) -> PathBuf {
    let logs_dir = dir.join("logs");
    std::fs::create_dir(&logs_dir).unwrap();
    for f in ["1.csv", "10.csv", "148.csv"] {
        std::fs::copy(logs(&format!("argoverse1/{f}")), logs_dir.join(f)).unwrap();
    }
    let p = logs_dir.join("148.csv");
    let text = std::fs::read_to_string(&p).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let mut cells: Vec<String> = lines[line - 1].split(',').map(str::to_string).collect();
    cells[3] = value.to_string();
    lines[line - 1] = cells.join(",");
    std::fs::write(&p, lines.join("\n") + "\n").unwrap();
    logs_dir
}

#[test]
fn an_out_of_range_coordinate_is_a_malformed_row_named_by_file_and_line() {
    for value in ["1e39", "1e308", "-4.5e12"] {
        let dir = tempfile::tempdir().unwrap();
        // Line 300 of 148.csv lies in the AGENT's future window of some scene.
        let folder = folder_with_bad_x(dir.path(), value, 300);
        let out = dir.path().join("p.csv");
        let o = predict_cv(&folder, &out, &[]);
        exits(&o, 1);
        assert!(
            stderr(&o).contains("148.csv:300:4 (column `X`)")
                && stderr(&o).contains("out of range"),
            "{value}: {}",
            stderr(&o)
        );
        assert!(!out.exists());
        let o = predict_cv(&folder, &out, &["--skip-bad-rows".as_ref()]);
        exits(&o, 0);
        assert!(stderr(&o).contains("1 malformed rows"), "{}", stderr(&o));
        let csv = std::fs::read_to_string(&out).unwrap();
        all_finite_csv(&csv);
        // The other files' scenes are there too.
        for rec in ["1,", "10,", "148,"] {
            assert!(csv.lines().any(|l| l.starts_with(rec)), "{rec}");
        }
        // prepare: the same error, and the same skip.
        let o = mtft(&[
            OsStr::new("prepare"),
            folder.as_os_str(),
            "--preset".as_ref(),
            "argoverse".as_ref(),
            "-o".as_ref(),
            dir.path().join("prep").as_os_str(),
        ]);
        exits(&o, 1);
        assert!(stderr(&o).contains("148.csv:300:4"), "{}", stderr(&o));
    }
}

fn predict_cv(input: &Path, output: &Path, extra: &[&OsStr]) -> Output {
    let mut a: Vec<&OsStr> = vec![
        "predict".as_ref(),
        "-i".as_ref(),
        input.as_os_str(),
        "-m".as_ref(),
        "cv".as_ref(),
        "-o".as_ref(),
        output.as_os_str(),
    ];
    a.extend_from_slice(extra);
    mtft(&a)
}

#[test]
fn an_output_that_is_an_input_is_refused_before_anything_is_read() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("a.csv");
    std::fs::copy(logs("argoverse1/1.csv"), &log).unwrap();
    let before = std::fs::read(&log).unwrap();
    let o = predict_cv(&log, &log, &[]);
    exits(&o, 2);
    assert!(stderr(&o).contains("is the input"), "{}", stderr(&o));
    // Through another spelling of the path, a hard link, and a symlink.
    let other = dir.path().join(".").join("a.csv");
    exits(&predict_cv(&log, &other, &[]), 2);
    std::fs::hard_link(&log, dir.path().join("b.csv")).unwrap();
    exits(&predict_cv(&log, &dir.path().join("b.csv"), &[]), 2);
    std::os::unix::fs::symlink(&log, dir.path().join("c.csv")).unwrap();
    exits(&predict_cv(&log, &dir.path().join("c.csv"), &[]), 2);
    // A log inside an input folder.
    exits(&predict_cv(dir.path(), &log, &[]), 2);
    // convert, and two outputs of one run.
    let o = mtft(&[OsStr::new("convert"), log.as_os_str(), log.as_os_str()]);
    exits(&o, 2);
    let p = dir.path().join("p.csv");
    let o = predict_cv(&log, &p, &["--plot".as_ref(), p.as_os_str()]);
    exits(&o, 2);
    assert!(
        stderr(&o).contains("the same file as the --output output"),
        "{}",
        stderr(&o)
    );
    assert!(!p.exists());
    assert_eq!(std::fs::read(&log).unwrap(), before);
}

#[test]
fn devices_and_fifos_are_written_into_symlinks_and_modes_are_kept() {
    use std::os::unix::fs::{FileTypeExt, PermissionsExt};
    let dir = tempfile::tempdir().unwrap();
    let log = logs("argoverse1/1.csv");
    // /dev/null stays the device.
    let o = predict_cv(&log, Path::new("/dev/null"), &[]);
    exits(&o, 0);
    assert!(std::fs::metadata("/dev/null")
        .unwrap()
        .file_type()
        .is_char_device());
    // A FIFO: its reader gets the whole CSV, the FIFO stays a FIFO.
    let fifo = dir.path().join("out.csv");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let reader = {
        let fifo = fifo.clone();
        std::thread::spawn(move || std::fs::read_to_string(fifo).unwrap())
    };
    exits(&predict_cv(&log, &fifo, &[]), 0);
    let text = reader.join().unwrap();
    assert!(text.starts_with("recording,target_id"), "{text}");
    all_finite_csv(&text);
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
    // A symlink into another folder: the link stays, its target is replaced, and no
    // temporary file is left in either folder.
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir(&elsewhere).unwrap();
    let target = elsewhere.join("real.csv");
    std::fs::write(&target, "old").unwrap();
    std::fs::set_permissions(&target, std::fs::Permissions::from_mode(0o600)).unwrap();
    let link = dir.path().join("link.csv");
    std::os::unix::fs::symlink("elsewhere/real.csv", &link).unwrap();
    exits(&predict_cv(&log, &link, &[]), 0);
    assert!(std::fs::symlink_metadata(&link)
        .unwrap()
        .file_type()
        .is_symlink());
    let text = std::fs::read_to_string(&target).unwrap();
    assert!(text.starts_with("recording,target_id"));
    // The 0600 file stays 0600.
    let mode = std::fs::metadata(&target).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o600, "{mode:o}");
    for d in [dir.path(), elsewhere.as_path()] {
        for e in std::fs::read_dir(d).unwrap() {
            let name = e.unwrap().file_name().to_string_lossy().into_owned();
            assert!(!name.ends_with(".tmp"), "{name}");
        }
    }
}

/// The Argoverse fixture as MCAP in small uncompressed chunks (so that a cut keeps the
/// chunks before it), and a copy cut at `keep` of its length.
fn mcap_and_cut(dir: &Path, keep: f64) -> (PathBuf, PathBuf) {
    use mtft_core::data::{self, Format, Input, ReadOptions};
    let input = Input {
        path: logs("argoverse1/10.csv"),
        format: Format::Argoverse,
    };
    let recs = data::read_input(&input, &ReadOptions::default()).unwrap();
    let bytes = data::readers::mcap::to_bytes_with(&recs, None, Some(4096)).unwrap();
    let whole = dir.join("whole.mcap");
    std::fs::write(&whole, &bytes).unwrap();
    let cut = dir.join("cut.mcap");
    std::fs::write(&cut, &bytes[..(bytes.len() as f64 * keep) as usize]).unwrap();
    (whole, cut)
}

#[test]
fn skip_bad_rows_reads_a_damaged_mcap_in_predict_and_eval() {
    let dir = tempfile::tempdir().unwrap();
    let (_, cut) = mcap_and_cut(dir.path(), 0.9);
    let out = dir.path().join("p.csv");
    let o = predict_cv(&cut, &out, &[]);
    exits(&o, 1);
    let o = mtft(&[
        OsStr::new("predict"),
        "-i".as_ref(),
        cut.as_os_str(),
        "-m".as_ref(),
        "cv".as_ref(),
        "-o".as_ref(),
        out.as_os_str(),
        "--skip-bad-rows".as_ref(),
        "--targets".as_ref(),
        "all".as_ref(),
    ]);
    let err = stderr(&o);
    // Either the damage left a scene (exit 0, with a warning) or none (exit 3); never
    // the strict read's error.
    assert!(!err.contains("panicked"), "{err}");
    assert!(matches!(o.status.code(), Some(0) | Some(3)), "{err}");
    assert!(
        err.contains("warning") || o.status.code() == Some(3),
        "{err}"
    );
    let o = mtft(&[
        OsStr::new("eval"),
        "-i".as_ref(),
        cut.as_os_str(),
        "-m".as_ref(),
        "cv".as_ref(),
        "--skip-bad-rows".as_ref(),
        "--targets".as_ref(),
        "all".as_ref(),
    ]);
    let err = stderr(&o);
    assert!(matches!(o.status.code(), Some(0) | Some(3)), "{err}");
}

#[test]
fn an_mcap_cut_inside_its_summary_is_reported() {
    let dir = tempfile::tempdir().unwrap();
    let (whole, _) = mcap_and_cut(dir.path(), 1.0);
    let bytes = std::fs::read(&whole).unwrap();
    // Cut 20 bytes before the end: inside the footer, after every message.
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() - 20]).unwrap();
    let out = dir.path().join("x.csv");
    let o = mtft(&[OsStr::new("convert"), cut.as_os_str(), out.as_os_str()]);
    exits(&o, 1);
    assert!(stderr(&o).contains("summary or footer"), "{}", stderr(&o));
    let o = mtft(&[
        OsStr::new("convert"),
        cut.as_os_str(),
        out.as_os_str(),
        "--skip-bad-rows".as_ref(),
    ]);
    exits(&o, 0);
    let all = String::from_utf8_lossy(&o.stdout).into_owned() + &stderr(&o);
    assert!(
        all.contains("warning") && all.contains("summary or footer"),
        "{all}"
    );
}

#[test]
fn a_huge_line_is_not_echoed_into_the_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.csv");
    std::fs::write(&p, vec![b'a'; 20 << 20]).unwrap();
    let o = predict_cv(&p, &dir.path().join("p.csv"), &[]);
    exits(&o, 1);
    assert!(o.stderr.len() < 4096, "{} bytes on stderr", o.stderr.len());
    let o = mtft(&[
        OsStr::new("prepare"),
        p.as_os_str(),
        "--preset".as_ref(),
        "argoverse".as_ref(),
        "-o".as_ref(),
        dir.path().join("prep").as_os_str(),
    ]);
    exits(&o, 1);
    assert!(o.stderr.len() < 4096, "{} bytes on stderr", o.stderr.len());
}

#[test]
fn usage_errors_exit_2_and_no_scene_exits_3_for_every_command() {
    let dir = tempfile::tempdir().unwrap();
    let log = logs("argoverse1/1.csv");
    let out = dir.path().join("p.csv");
    for extra in [
        &["-m", "bogus"][..],
        &["--radius", "nan"],
        &["-m", "cv", "--min-history", "99"],
    ] {
        let mut a: Vec<&OsStr> = vec![
            "predict".as_ref(),
            "-i".as_ref(),
            log.as_os_str(),
            "-o".as_ref(),
            out.as_os_str(),
        ];
        a.extend(extra.iter().map(OsStr::new));
        exits(&mtft(&a), 2);
    }
    exits(&predict_cv(&log, &dir.path().join("p.txt"), &[]), 2);
    for extra in [
        &["--buckets", "abc"][..],
        &["-o", "t.xlsx"],
        &["--miss-threshold", "-1"],
    ] {
        let mut a: Vec<&OsStr> = vec![
            "eval".as_ref(),
            "-i".as_ref(),
            log.as_os_str(),
            "-m".as_ref(),
            "cv".as_ref(),
        ];
        a.extend(extra.iter().map(OsStr::new));
        exits(&mtft(&a), 2);
    }
    exits(
        &mtft(&[
            OsStr::new("convert"),
            log.as_os_str(),
            dir.path().join("x.bin").as_os_str(),
        ]),
        2,
    );
    // No scene: 3 for predict and prepare alike, and prepare leaves no empty folder.
    // (A short log is still forecast; with a required future it has no scene.)
    let short = dir.path().join("short.csv");
    let text = std::fs::read_to_string(&log).unwrap();
    std::fs::write(
        &short,
        text.lines().take(30).collect::<Vec<_>>().join("\n") + "\n",
    )
    .unwrap();
    exits(&predict_cv(&short, &out, &[]), 0);
    exits(
        &predict_cv(&short, &out, &["--future".as_ref(), "required".as_ref()]),
        3,
    );
    let prep = dir.path().join("prep");
    let o = mtft(&[
        OsStr::new("prepare"),
        short.as_os_str(),
        "--preset".as_ref(),
        "argoverse".as_ref(),
        "-o".as_ref(),
        prep.as_os_str(),
    ]);
    exits(&o, 3);
    assert!(!prep.exists());
    // An empty batch file: no scene, 3.
    let empty = dir.path().join("empty.safetensors");
    raw_batch(&empty, 0, 15, &[], Some(Vec::new()));
    exits(&predict_cv(&empty, &out, &[]), 3);
}

#[test]
fn extra_fields_and_non_utf8_ids_are_malformed_rows_in_every_reader() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read(logs("argoverse1/1.csv")).unwrap();
    let lines: Vec<&[u8]> = text.split(|&c| c == b'\n').collect();
    for (what, bad, column) in [
        ("an extra field", [lines[4], b",extra"].concat(), ":5:7"),
        (
            "a non-UTF-8 id",
            [&b"315971499.0250085,00\xff00"[..], &lines[4][24..]].concat(),
            ":5:2",
        ),
    ] {
        let mut rows: Vec<Vec<u8>> = lines.iter().map(|l| l.to_vec()).collect();
        rows[4] = bad;
        let p = dir.path().join("bad.csv");
        std::fs::write(&p, rows.join(&b'\n')).unwrap();
        let out = dir.path().join("p.csv");
        let o = predict_cv(&p, &out, &[]);
        exits(&o, 1);
        assert!(
            stderr(&o).contains(&format!("bad.csv{column}")),
            "{what}: {}",
            stderr(&o)
        );
        let o = predict_cv(&p, &out, &["--skip-bad-rows".as_ref()]);
        exits(&o, 0);
        assert!(
            stderr(&o).contains("1 malformed rows"),
            "{what}: {}",
            stderr(&o)
        );
    }
}
