//! Hostile data and options, at the library: sizes checked before they are allocated,
//! recursive structures with a depth limit, checksums checked, axes and time units
//! refused when they cannot be meant.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use mtft_core::config::MAX_LEN;
use mtft_core::data::readers::mcap;
use mtft_core::data::scene::{build_scenes, BuildOptions, FutureRule, TargetRule};
use mtft_core::data::{
    self, check_axes, read_from_bytes, Format, Input, ReadOptions, Recording, TimeUnit,
};
use mtft_core::{weights, LoadOptions, Preset};

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn argoverse(name: &str) -> Vec<Recording> {
    let input = Input {
        path: fixtures().join("logs/argoverse1").join(name),
        format: Format::Argoverse,
    };
    data::read_input(&input, &ReadOptions::default()).unwrap()
}

fn forecast_options() -> BuildOptions {
    BuildOptions {
        future: FutureRule::Optional,
        targets: TargetRule::All,
        ..BuildOptions::new(Preset::Argoverse)
    }
}

#[test]
fn every_size_option_is_checked_before_it_is_used() {
    let huge = [MAX_LEN + 1, 1 << 40, 1 << 63, usize::MAX];
    for v in huge.into_iter().chain([0]) {
        for name in ["history_len", "future_len"] {
            let mut o = BuildOptions::new(Preset::Argoverse);
            if name == "history_len" {
                o.history_len = v;
            } else {
                o.future_len = v;
            }
            let e = o.validate().unwrap_err();
            assert!(e.contains(name) && e.contains(&v.to_string()), "{e}");
        }
    }
    let mut o = BuildOptions::new(Preset::Argoverse);
    o.stride = Some(0);
    assert!(o.validate().unwrap_err().contains("stride 0"));
    o.stride = Some(usize::MAX);
    o.validate().unwrap();
    o.min_history = Some(21);
    assert!(o.validate().unwrap_err().contains("min_history 21"));
    o.min_history = Some(0);
    assert!(o.validate().unwrap_err().contains("min_history 0"));
    o.min_history = None;
    o.max_neighbours = usize::MAX;
    assert!(o.validate().unwrap_err().contains("max_neighbours"));
}

#[test]
fn a_stride_longer_than_the_log_gives_its_first_prediction_time_at_once() {
    let rec = &argoverse("1.csv")[0];
    let (_, t_max) = rec.time_span().unwrap();
    for stride in [usize::MAX, 1 << 63, i64::MAX as usize, 1 << 40, 1000] {
        let start = Instant::now();
        let mut o = forecast_options();
        o.stride = Some(stride);
        let (scenes, stats) = build_scenes(rec, &o).unwrap();
        assert!(start.elapsed() < Duration::from_secs(5), "stride {stride}");
        assert_eq!(stats.prediction_times, 1, "stride {stride}");
        assert!(scenes.iter().all(|s| s.time == t_max), "stride {stride}");
        assert!(!scenes.is_empty());
        // With the future required: the first time with a whole window only.
        let mut o = BuildOptions::new(Preset::Argoverse);
        o.targets = TargetRule::All;
        o.stride = Some(stride);
        let (_, stats) = build_scenes(rec, &o).unwrap();
        assert!(stats.prediction_times <= 1, "stride {stride}");
    }
    // A stride of one still slides over every step.
    let mut o = forecast_options();
    o.stride = Some(1);
    let (_, stats) = build_scenes(rec, &o).unwrap();
    assert!(stats.prediction_times > 20, "{stats:?}");
}

/// The tiny model's tensors and metadata, with `edit` applied to its config JSON.
fn tiny_with_config(dir: &Path, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let bytes = std::fs::read(fixtures().join("tiny/tiny.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut metadata: std::collections::HashMap<String, String> = meta.metadata().clone().unwrap();
    let mut config: serde_json::Value =
        serde_json::from_str(&metadata[weights::CONFIG_KEY]).unwrap();
    edit(&mut config);
    metadata.insert(weights::CONFIG_KEY.into(), config.to_string());
    let tensors: Vec<(String, safetensors::tensor::TensorView)> = st.tensors();
    let out = safetensors::serialize(tensors, Some(metadata)).unwrap();
    let p = dir.join("edited.safetensors");
    std::fs::write(&p, out).unwrap();
    p
}

#[test]
fn config_sizes_from_a_weight_file_are_bounded_at_load() {
    let dir = tempfile::tempdir().unwrap();
    for (key, value) in [
        ("future_len", serde_json::json!(1_000_000_000_000u64)),
        ("history_len", serde_json::json!(1u64 << 40)),
        ("heads", serde_json::json!(1_000_000)),
        ("hidden", serde_json::json!(1u64 << 32)),
        ("future_len", serde_json::json!(0)),
    ] {
        let p = tiny_with_config(dir.path(), |c| c[key] = value.clone());
        let e = weights::load(&p, &LoadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("edited.safetensors") && e.contains(key),
            "{key}={value}: {e}"
        );
    }
    // A bound within the limits but against the tensors is a shape error.
    let p = tiny_with_config(dir.path(), |c| c["history_len"] = serde_json::json!(16));
    let e = weights::load(&p, &LoadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("shape"), "{e}");
}

/// A `.pth` archive holding `pickle` as its `data.pkl` and `entries` besides.
fn pth(dir: &Path, pickle: &[u8], entries: &[(&str, Vec<u8>)]) -> PathBuf {
    let p = dir.join("forged.pth");
    let mut z = zip::ZipWriter::new(std::fs::File::create(&p).unwrap());
    let stored =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("archive/data.pkl", stored).unwrap();
    z.write_all(pickle).unwrap();
    for (name, bytes) in entries {
        z.start_file(format!("archive/{name}"), stored).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap();
    p
}

fn load_error(p: &Path) -> String {
    let opts = LoadOptions {
        preset: Some(Preset::Highd),
        variant: None,
    };
    weights::load(p, &opts).unwrap_err().to_string()
}

fn unicode(s: &str) -> Vec<u8> {
    let mut v = vec![b'X'];
    v.extend((s.len() as u32).to_le_bytes());
    v.extend(s.as_bytes());
    v
}

#[test]
fn a_pickle_nested_a_million_deep_is_refused_not_a_stack_overflow() {
    let dir = tempfile::tempdir().unwrap();
    // EMPTY_TUPLE, then a million TUPLE1 around it.
    let mut pk = b"\x80\x02)".to_vec();
    pk.extend(std::iter::repeat_n(0x85u8, 1_000_000));
    pk.push(b'.');
    let e = load_error(&pth(dir.path(), &pk, &[]));
    assert!(e.contains("forged.pth") && e.contains("deep"), "{e}");
    // Lists appended into lists, and dicts set into dicts, nest the same way.
    let mut pk = b"\x80\x02]".to_vec();
    for _ in 0..1000 {
        pk.extend(b"]");
    }
    pk.extend(std::iter::repeat_n(b'a', 1000));
    pk.push(b'.');
    assert!(load_error(&pth(dir.path(), &pk, &[])).contains("deep"));
    // Memo references copy: doubling a tuple 40 times is refused before it is built.
    let mut pk = b"\x80\x02)".to_vec();
    for _ in 0..40 {
        pk.extend(b"q\x00h\x00\x86");
    }
    pk.push(b'.');
    let e = load_error(&pth(dir.path(), &pk, &[]));
    assert!(e.contains("objects"), "{e}");
    // A string that claims 4 GB of a small file.
    let mut pk = b"\x80\x02X\xff\xff\xff\xffabc".to_vec();
    pk.push(b'.');
    let e = load_error(&pth(dir.path(), &pk, &[]));
    assert!(e.contains("claims 4294967295 bytes"), "{e}");
}

/// A state dict of one float tensor `w` of `shape`, stored in entry `data/0`; `short`:
/// its rebuild arguments end after the shape.
fn state_dict(shape: &[i32], short: bool) -> Vec<u8> {
    let mut pk = b"\x80\x02}(".to_vec();
    pk.extend(unicode("enc_l1.weight"));
    pk.extend(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    pk.extend(b"(");
    pk.extend(unicode("storage"));
    pk.extend(b"ctorch\nFloatStorage\n");
    pk.extend(unicode("0"));
    pk.extend(unicode("cpu"));
    pk.extend(b"K\x04tQ"); // storage size, TUPLE, BINPERSID
    pk.extend(b"K\x00"); // offset
    let ints = |v: &[i32]| {
        let mut t = b"(".to_vec();
        for x in v {
            t.push(b'J');
            t.extend(x.to_le_bytes());
        }
        t.push(b't');
        t
    };
    pk.extend(ints(shape));
    if short {
        pk.extend(b"tRu.");
        return pk;
    }
    let strides: Vec<i32> = (0..shape.len())
        .map(|i| shape[i + 1..].iter().product())
        .collect();
    pk.extend(ints(&strides));
    pk.extend(b"\x89ccollections\nOrderedDict\n)Rt"); // requires_grad, hooks, args tuple
    pk.extend(b"Ru.");
    pk
}

#[test]
fn a_pth_tensor_claiming_more_bytes_than_its_entry_is_refused_before_allocation() {
    let dir = tempfile::tempdir().unwrap();
    let data = vec![("data/0", vec![0u8; 16])];
    let e = load_error(&pth(
        dir.path(),
        &state_dict(&[1 << 30, 1 << 30], false),
        &data,
    ));
    assert!(e.contains("enc_l1.weight") && e.contains("16 bytes"), "{e}");
    // The same under a `state_dict` key, where the loader also looks.
    let inner = state_dict(&[1 << 30, 1 << 30], false);
    let mut nested = b"\x80\x02}(".to_vec();
    nested.extend(unicode("state_dict"));
    nested.extend(&inner[2..inner.len() - 1]);
    nested.extend(b"u.");
    let e = load_error(&pth(dir.path(), &nested, &data));
    assert!(e.contains("enc_l1.weight") && e.contains("16 bytes"), "{e}");
    // The same tensor at a size the entry holds reads (and fails later, as a wrong model).
    let e = load_error(&pth(dir.path(), &state_dict(&[2, 2], false), &data));
    assert!(e.contains("MultiScaleFus"), "{e}");
    // Rebuild arguments too short for candle's reader, which indexes them unchecked.
    let e = load_error(&pth(dir.path(), &state_dict(&[2, 2], true), &data));
    assert!(e.contains("forged.pth") && e.contains("malformed"), "{e}");
}

/// Argoverse 1.csv as MCAP: small chunks, uncompressed or zstd.
fn mcap_bytes(compression: Option<::mcap::Compression>) -> Vec<u8> {
    mcap::to_bytes_with(&argoverse("1.csv"), compression, Some(4096)).unwrap()
}

fn read_mcap(bytes: &[u8]) -> Result<Vec<Recording>, String> {
    read_from_bytes(
        Format::Mcap,
        Path::new("t.mcap"),
        bytes,
        &ReadOptions::default(),
    )
    .map_err(|e| e.to_string())
}

#[test]
fn a_changed_digit_in_a_chunk_fails_its_crc() {
    let bytes = mcap_bytes(None);
    read_mcap(&bytes).unwrap();
    // The first x coordinate's first digit, inside the first chunk.
    let at = bytes.windows(5).position(|w| w == b"\"x\":2").unwrap() + 4;
    let mut bad = bytes.clone();
    bad[at] = b'9';
    let e = read_mcap(&bad).unwrap_err();
    assert!(
        e.starts_with("t.mcap: byte offset") && e.contains("chunk CRC mismatch"),
        "{e}"
    );
    // Compressed chunks are checked after decompression.
    let z = mcap_bytes(Some(::mcap::Compression::Zstd));
    read_mcap(&z).unwrap();
    let chunk = z
        .iter()
        .position(|&b| b == ::mcap::records::op::CHUNK)
        .unwrap();
    let mut bad = z.clone();
    bad[chunk + 200] ^= 0x10;
    assert!(read_mcap(&bad).is_err());
}

#[test]
fn the_data_section_and_summary_crcs_are_checked() {
    let bytes = mcap_bytes(None);
    // The header record's library string lies in the data section, outside any chunk.
    let at = bytes.windows(5).position(|w| w == b"mtft ").unwrap();
    let mut bad = bytes.clone();
    bad[at] = b'M';
    let e = read_mcap(&bad).unwrap_err();
    assert!(e.contains("data section CRC mismatch"), "{e}");
    // The summary repeats the schema: change its name there.
    let last = bytes
        .windows(mcap::SCHEMA_NAME.len())
        .rposition(|w| w == mcap::SCHEMA_NAME.as_bytes())
        .unwrap();
    let mut bad = bytes.clone();
    bad[last] = b'M';
    let e = read_mcap(&bad).unwrap_err();
    assert!(e.contains("summary CRC mismatch"), "{e}");
}

#[test]
fn scene_axes_must_be_orthonormal() {
    let (c, s) = (0.6f64, 0.8f64);
    for ok in [
        [1.0, 0.0, 0.0, 1.0],
        [c, -s, s, c],
        [0.0, 1.0, 1.0, 0.0],
        [0.0, -1.0, -1.0, 0.0],
    ] {
        check_axes(&ok).unwrap();
    }
    for bad in [
        [0.0, 0.0, 0.0, 0.0],
        [1.0, 0.01, 0.0, 1.0],
        [2.0, 0.0, 0.0, 2.0],
        [1.0, 0.0, 1.0, 0.0],
        [f64::NAN, 0.0, 0.0, 1.0],
    ] {
        assert!(check_axes(&bad).is_err(), "{bad:?}");
    }
    // Through the MCAP reader: the message is a malformed row, named by its offset.
    for (axes, good) in [
        ([c, -s, s, c], true),
        ([0.0; 4], false),
        ([1.0, 0.001, 0.0, 1.0], false),
    ] {
        let mut recs = argoverse("1.csv");
        recs[0].tracks[0].axes = axes;
        let bytes = mcap::to_bytes(&recs).unwrap();
        match read_mcap(&bytes) {
            Ok(back) => {
                assert!(good, "{axes:?} was read");
                assert_eq!(back[0].tracks[0].axes, axes);
            }
            Err(e) => {
                assert!(!good, "{e}");
                assert!(
                    e.contains("t.mcap: byte offset") && e.contains("axes"),
                    "{e}"
                );
            }
        }
    }
}

fn generic(text: &str, unit: Option<TimeUnit>) -> Vec<Recording> {
    let mut opts = ReadOptions::default();
    opts.layout.time_unit = unit;
    read_from_bytes(Format::Csv, Path::new("g.csv"), text.as_bytes(), &opts).unwrap()
}

/// Two tracks at 10 Hz for 6 s; times `offset + k * step`.
fn csv_log(offset: f64, step: f64) -> String {
    let mut s = "timestamp,id,x,y\n".to_string();
    for k in 0..60 {
        for id in 0..2 {
            s += &format!(
                "{},{id},{},{}\n",
                offset + k as f64 * step,
                k as f64,
                id * 4
            );
        }
    }
    s
}

#[test]
fn implausible_time_units_are_refused_naming_the_column() {
    let opts = forecast_options();
    // Nanosecond epochs read as seconds: steps of 1e8 "seconds".
    let text = csv_log(1.7e18, 1e8);
    let e = build_scenes(&generic(&text, None)[0], &opts)
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("g.csv: recording g:")
            && e.contains("column `timestamp`, read as seconds")
            && e.contains("--time-unit"),
        "{e}"
    );
    // With the unit given the same log builds.
    let (scenes, _) = build_scenes(&generic(&text, Some(TimeUnit::Nanos))[0], &opts).unwrap();
    assert!(!scenes.is_empty());
    // Seconds read as milliseconds: steps of 0.1 ms.
    let e = build_scenes(
        &generic(&csv_log(0.0, 0.1), Some(TimeUnit::Millis))[0],
        &opts,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("read as milliseconds"), "{e}");
    // A clock offset by 1e15 s: f64 cannot tell 0.1 s steps apart there.
    let e = build_scenes(&generic(&csv_log(1e15, 0.1), None)[0], &opts)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("resolves only") && e.contains("timestamp"),
        "{e}"
    );
    // Epoch seconds and a plain 10 Hz log are fine.
    for offset in [0.0, 1.7e9] {
        build_scenes(&generic(&csv_log(offset, 0.1), None)[0], &opts).unwrap();
    }
}

#[test]
fn no_reader_opens_what_is_not_a_regular_file() {
    let dir = tempfile::tempdir().unwrap();
    let fifo = dir.path().join("2.csv");
    assert!(std::process::Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .unwrap()
        .success());
    std::fs::copy(
        fixtures().join("logs/argoverse1/1.csv"),
        dir.path().join("1.csv"),
    )
    .unwrap();
    // Each of these would block on open, or read /dev/zero without end.
    let e = data::discover(dir.path(), None).unwrap_err().to_string();
    assert!(e.contains("2.csv: a FIFO, not a regular file"), "{e}");
    let input = Input {
        path: fifo.clone(),
        format: Format::Csv,
    };
    let e = data::read_input(&input, &ReadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("a FIFO"), "{e}");
    for p in [Path::new("/dev/zero"), fifo.as_path()] {
        let e = weights::load(p, &LoadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a regular file"), "{e}");
        assert!(mtft_core::Batch::read(p).is_err());
        assert!(!mtft_core::sniff::is_safetensors(p) && !mtft_core::sniff::is_pth(p));
    }
}
