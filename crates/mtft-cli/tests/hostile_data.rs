//! The real `mtft` binary on hostile data and options: sizes beyond reason, files that
//! never end or block, deep pickles, damaged MCAP chunks, skewed axes, times in the
//! wrong unit. Each ends in time with exit 1 or 2 and a message naming what is wrong.

use std::ffi::OsStr;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

/// Runs `mtft`, killed (and the test failed) when it takes more than 60 s.
fn mtft<S: AsRef<OsStr>>(args: &[S]) -> (i32, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run mtft");
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            child.kill().unwrap();
            panic!("mtft did not end within 60 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let Output { status, stderr, .. } = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&stderr).into_owned();
    assert!(!err.contains("panicked"), "{err}");
    (status.code().expect("killed by a signal"), err)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn a_huge_stride_ends_at_once_and_a_zero_stride_is_a_usage_error() {
    let dir = tempfile::tempdir().unwrap();
    let log = fixtures().join("logs/argoverse1/1.csv");
    let out = dir.path().join("x.csv");
    for stride in [
        "18446744073709551615",
        "9223372036854775807",
        "9223372036854775808",
    ] {
        let (code, err) = mtft(&[
            "predict",
            "-i",
            s(&log),
            "-m",
            "kf-cv",
            "--stride",
            stride,
            "-o",
            s(&out),
        ]);
        assert_eq!(code, 0, "{err}");
        assert!(err.contains("at 1 prediction time"), "{err}");
    }
    let (code, err) = mtft(&[
        "predict",
        "-i",
        s(&log),
        "-m",
        "cv",
        "--stride",
        "0",
        "-o",
        s(&out),
    ]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("stride 0"), "{err}");
}

#[test]
fn a_weight_file_with_an_absurd_config_is_an_error_in_info_and_predict() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(fixtures().join("tiny/tiny.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut metadata = meta.metadata().clone().unwrap();
    let mut config: serde_json::Value = serde_json::from_str(&metadata["mtft.config"]).unwrap();
    config["future_len"] = serde_json::json!(1_000_000_000_000u64);
    metadata.insert("mtft.config".into(), config.to_string());
    let w = dir.path().join("big.safetensors");
    std::fs::write(
        &w,
        safetensors::serialize(st.tensors(), Some(metadata)).unwrap(),
    )
    .unwrap();
    let (code, err) = mtft(&["info", "--weights", s(&w)]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("big.safetensors") && err.contains("future_len 1000000000000"),
        "{err}"
    );
    let log = fixtures().join("logs/highd/01_tracks.csv");
    let out = dir.path().join("p.csv");
    let (code, err) = mtft(&["predict", "-i", s(&log), "-w", s(&w), "-o", s(&out)]);
    assert_eq!(code, 1, "{err}");
    assert!(!out.exists());
}

#[test]
fn a_pth_nesting_a_million_tuples_is_refused_by_import_and_info() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("deep.pth");
    let mut z = zip::ZipWriter::new(std::fs::File::create(&p).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", stored).unwrap();
    let mut pk = b"\x80\x02)".to_vec();
    pk.extend(std::iter::repeat_n(0x85u8, 1_000_000));
    pk.push(b'.');
    z.write_all(&pk).unwrap();
    z.finish().unwrap();
    let out = dir.path().join("w.safetensors");
    let (code, err) = mtft(&["import", s(&p), "--preset", "highd", "-o", s(&out)]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("deep.pth") && err.contains("more than 200 deep"),
        "{err}"
    );
    assert!(!out.exists());
    let (code, err) = mtft(&["info", "--weights", s(&p), "--preset", "highd"]);
    assert_eq!(code, 1, "{err}");
}

#[test]
fn devices_and_fifos_are_refused_by_name_instead_of_read_forever() {
    let dir = tempfile::tempdir().unwrap();
    let (code, err) = mtft(&["info", "--weights", "/dev/zero"]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("/dev/zero: a character device, not a regular file"),
        "{err}"
    );
    let (code, err) = mtft(&["info", "--batch", "/dev/zero"]);
    assert_eq!(code, 1, "{err}");
    std::fs::copy(
        fixtures().join("logs/argoverse1/1.csv"),
        dir.path().join("1.csv"),
    )
    .unwrap();
    let fifo = dir.path().join("2.csv");
    assert!(Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let o = out.join("p.csv");
    for input in [dir.path(), fifo.as_path()] {
        let (code, err) = mtft(&["predict", "-i", s(input), "-m", "cv", "-o", s(&o)]);
        assert_eq!(code, 1, "{err}");
        assert!(err.contains("2.csv: a FIFO, not a regular file"), "{err}");
    }
    let (code, err) = mtft(&["predict", "-i", "/dev/zero", "-m", "cv", "-o", s(&o)]);
    assert_eq!(code, 1, "{err}");
    assert!(!o.exists());
    // mtft plot reads its JSON the same way.
    let svg = out.join("p.svg");
    let (code, err) = mtft(&["plot", s(&fifo), "-o", s(&svg)]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("2.csv") && err.contains("a FIFO, not a regular file"), "{err}");
    assert!(!svg.exists());
}

/// The Argoverse fixture as MCAP in uncompressed chunks, `axes` set on its first track.
fn mcap_file(dir: &Path, axes: Option<[f64; 4]>) -> (PathBuf, Vec<u8>) {
    use mtft_core::data::{self, readers::mcap, Format, Input, ReadOptions};
    let input = Input {
        path: fixtures().join("logs/argoverse1/1.csv"),
        format: Format::Argoverse,
    };
    let mut recs = data::read_input(&input, &ReadOptions::default()).unwrap();
    if let Some(a) = axes {
        recs[0].tracks[0].axes = a;
    }
    let bytes = mcap::to_bytes_with(&recs, None, Some(4096)).unwrap();
    let p = dir.join("t.mcap");
    std::fs::write(&p, &bytes).unwrap();
    (p, bytes)
}

#[test]
fn a_changed_digit_in_an_mcap_chunk_is_a_crc_error() {
    let dir = tempfile::tempdir().unwrap();
    let (p, mut bytes) = mcap_file(dir.path(), None);
    let out = dir.path().join("p.csv");
    let (code, err) = mtft(&["predict", "-i", s(&p), "-m", "cv", "-o", s(&out)]);
    assert_eq!(code, 0, "{err}");
    let at = bytes.windows(5).position(|w| w == b"\"x\":2").unwrap() + 4;
    bytes[at] = b'9';
    std::fs::write(&p, &bytes).unwrap();
    std::fs::remove_file(&out).unwrap();
    let (code, err) = mtft(&["predict", "-i", s(&p), "-m", "cv", "-o", s(&out)]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("t.mcap: byte offset") && err.contains("chunk CRC mismatch"),
        "{err}"
    );
    assert!(!out.exists());
}

#[test]
fn collapsed_or_skewed_mcap_axes_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("p.csv");
    for axes in [[0.0; 4], [1.0, 0.002, 0.0, 1.0]] {
        let (p, _) = mcap_file(dir.path(), Some(axes));
        let (code, err) = mtft(&["predict", "-i", s(&p), "-m", "cv", "-o", s(&out)]);
        assert_eq!(code, 1, "{err}");
        assert!(
            err.contains("t.mcap") && err.contains("not orthonormal"),
            "{err}"
        );
    }
    let (p, _) = mcap_file(dir.path(), Some([0.0, -1.0, 1.0, 0.0]));
    let (code, err) = mtft(&["predict", "-i", s(&p), "-m", "cv", "-o", s(&out)]);
    assert_eq!(code, 0, "{err}");
}

#[test]
fn nanosecond_epochs_read_as_seconds_are_an_error_suggesting_the_unit() {
    let dir = tempfile::tempdir().unwrap();
    let mut text = "timestamp,id,x,y\n".to_string();
    for k in 0..60u64 {
        text += &format!(
            "{},a,{k},0\n{},b,{k},4\n",
            1_700_000_000_000_000_000 + k * 100_000_000,
            1_700_000_000_000_000_000 + k * 100_000_000
        );
    }
    let log = dir.path().join("ns.csv");
    std::fs::write(&log, text).unwrap();
    let out = dir.path().join("p.csv");
    let (code, err) = mtft(&["predict", "-i", s(&log), "-m", "cv", "-o", s(&out)]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("ns.csv") && err.contains("column `timestamp`") && err.contains("--time-unit"),
        "{err}"
    );
    let (code, err) = mtft(&[
        "predict",
        "-i",
        s(&log),
        "-m",
        "cv",
        "-o",
        s(&out),
        "--time-unit",
        "ns",
    ]);
    assert_eq!(code, 0, "{err}");
}
