//! No input may make a reader (or the scene builder after it) panic: random bytes and
//! mutations of real and hand-made files go through every reader: the log formats, MCAP,
//! batch files, weight files (safetensors and `.pth`). Fixed seeds and case counts keep
//! each reader to a few seconds.

use std::path::{Path, PathBuf};

use mtft_core::baselines::BaselineKind;
use mtft_core::data::readers::{highd, mcap};
use mtft_core::data::scene::{build_scenes, BuildOptions, TargetRule};
use mtft_core::data::{read_from_bytes, Format, ReadOptions, Recording};
use mtft_core::{Batch, LoadOptions, Mtft, Preset};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs")
}

fn seed_files() -> &'static [(Format, Vec<u8>)] {
    static SEEDS: std::sync::OnceLock<Vec<(Format, Vec<u8>)>> = std::sync::OnceLock::new();
    SEEDS.get_or_init(make_seeds)
}

fn make_seeds() -> Vec<(Format, Vec<u8>)> {
    let read = |f: &str| std::fs::read(logs().join(f)).unwrap();
    let head = |f: &str, n: usize| {
        let b = read(f);
        let mut cut = b.len().min(n);
        while cut < b.len() && b[cut - 1] != b'\n' {
            cut += 1;
        }
        b[..cut].to_vec()
    };
    let argo = head("argoverse1/148.csv", 12000);
    let recs = read_from_bytes(
        Format::Argoverse,
        Path::new("a.csv"),
        &argo,
        &ReadOptions::default(),
    )
    .unwrap();
    vec![
        (Format::Argoverse, head("argoverse1/148.csv", 2500)),
        (
            Format::Ngsim,
            head("ngsim/trajectories-0400-0415.txt", 2500),
        ),
        (Format::Ngsim, head("ngsim/combined.csv", 2500)),
        (
            Format::Interaction,
            head("interaction/vehicle_tracks_000.csv", 2500),
        ),
        (Format::Csv, head("generic/jittered.csv", 2500)),
        (Format::Mcap, mcap::to_bytes(&recs).unwrap()),
        (
            Format::Mcap,
            mcap::to_bytes_with(&recs, None, Some(2048)).unwrap(),
        ),
        (
            Format::Mcap,
            mcap::to_bytes_with(&recs, Some(::mcap::Compression::Lz4), Some(4096)).unwrap(),
        ),
    ]
}

const READERS: [Format; 5] = [
    Format::Csv,
    Format::Ngsim,
    Format::Argoverse,
    Format::Interaction,
    Format::Mcap,
];

fn exercise(recs: &[Recording]) {
    for (preset, targets) in [
        (Preset::Argoverse, TargetRule::Auto),
        (Preset::Highd, TargetRule::All),
    ] {
        {
            let opts = BuildOptions {
                targets,
                history_len: 4,
                future_len: 3,
                ..BuildOptions::new(preset)
            };
            for r in recs {
                let _ = build_scenes(r, &opts);
            }
        }
    }
}

/// Every reader, strict and skipping; the builder on whatever reads.
fn run_all(bytes: &[u8]) {
    for skip in [false, true] {
        let opts = ReadOptions {
            skip_bad_rows: skip,
            ..ReadOptions::default()
        };
        for f in READERS {
            if let Ok(recs) = read_from_bytes(f, Path::new("fuzz"), bytes, &opts) {
                exercise(&recs);
            }
        }
    }
}

#[derive(Debug, Clone)]
enum Edit {
    Flip(usize, u8),
    Delete(usize, usize),
    Insert(usize, Vec<u8>),
    Truncate(usize),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        (any::<usize>(), any::<u8>()).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<usize>(), 1usize..64).prop_map(|(i, n)| Edit::Delete(i, n)),
        (
            any::<usize>(),
            prop::collection::vec(
                prop_oneof![
                    Just(b','),
                    Just(b'\n'),
                    Just(b'"'),
                    Just(b'-'),
                    Just(b'e'),
                    Just(b'9'),
                    Just(b' '),
                    any::<u8>()
                ],
                1..16
            )
        )
            .prop_map(|(i, v)| Edit::Insert(i, v)),
        any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn apply(mut b: Vec<u8>, edits: &[Edit]) -> Vec<u8> {
    for e in edits {
        if b.is_empty() {
            break;
        }
        let n = b.len();
        match e {
            Edit::Flip(i, v) => b[i % n] ^= v | 1,
            Edit::Delete(i, k) => {
                let s = i % n;
                b.drain(s..(s + k).min(n));
            }
            Edit::Insert(i, v) => {
                let s = i % n;
                b.splice(s..s, v.iter().copied());
            }
            Edit::Truncate(i) => b.truncate(i % n),
        }
    }
    b
}

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        rng_seed: RngSeed::Fixed(18),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config(400))]

    #[test]
    fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        run_all(&bytes);
    }

    #[test]
    fn random_text_never_panics(text in "[0-9a-zA-Z,._\\- \n\"]{0,600}") {
        run_all(text.as_bytes());
        let mut with_header = b"time,id,x,y,lane,target\n".to_vec();
        with_header.extend_from_slice(text.as_bytes());
        run_all(&with_header);
    }

    #[test]
    fn mutated_files_never_panic(which in 0usize..8, edits in prop::collection::vec(edit(), 1..6)) {
        let seeds = seed_files();
        let (_, bytes) = &seeds[which % seeds.len()];
        run_all(&apply(bytes.clone(), &edits));
    }
}

proptest! {
    #![proptest_config(config(40))]

    /// highD reads three files from disk: mutate each of them.
    #[test]
    fn mutated_highd_never_panics(which in 0usize..3, edits in prop::collection::vec(edit(), 1..5)) {
        let dir = tempfile::tempdir().unwrap();
        let names = ["01_tracks.csv", "01_tracksMeta.csv", "01_recordingMeta.csv"];
        for (i, n) in names.iter().enumerate() {
            let mut b = std::fs::read(logs().join("highd").join(n)).unwrap();
            if i == 0 {
                b.truncate(8000);
            }
            if i == which {
                b = apply(b, &edits);
            }
            std::fs::write(dir.path().join(n), b).unwrap();
        }
        for skip in [false, true] {
            let opts = ReadOptions { skip_bad_rows: skip, ..ReadOptions::default() };
            if let Ok(r) = highd::read(&dir.path().join(names[0]), &opts) {
                exercise(&[r]);
            }
        }
    }
}

#[test]
fn every_truncation_of_an_mcap_is_handled() {
    let seeds = seed_files();
    let bytes = &seeds[6].1;
    for cut in (0..bytes.len()).step_by(13) {
        let _ = read_from_bytes(
            Format::Mcap,
            Path::new("t.mcap"),
            &bytes[..cut],
            &ReadOptions::default(),
        );
    }
}

fn tiny(name: &str) -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../fixtures/tiny")
            .join(name),
    )
    .unwrap()
}

/// A batch file read back, then used as `predict` and `eval` use it.
fn exercise_batch(bytes: &[u8]) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b.safetensors");
    std::fs::write(&p, bytes).unwrap();
    if let Ok(b) = Batch::read(&p) {
        let _ = mtft_core::output::SceneMeta::of(&b, "b");
        for kind in [BaselineKind::Cv, BaselineKind::KfCa] {
            let _ = kind.build().predict_targets(&b, 10.0, 3);
        }
        if b.num_rows() < 10_000 {
            let _ = tiny_model().predict_batch(&b);
        }
    }
    let _ = mtft_core::batch::read_prediction(&p);
}

fn tiny_model() -> &'static Mtft {
    static MODEL: std::sync::OnceLock<Mtft> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/tiny");
        Mtft::load(dir.join("tiny.safetensors"), &LoadOptions::default()).unwrap()
    })
}

/// A weight file (safetensors or .pth, told apart by its bytes) loaded as a model.
fn exercise_weights(bytes: &[u8], ext: &str) {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join(format!("w.{ext}"));
    std::fs::write(&p, bytes).unwrap();
    let opts = LoadOptions {
        preset: Some(Preset::Highd),
        variant: None,
    };
    let _ = Mtft::load(&p, &LoadOptions::default());
    let _ = Mtft::load(&p, &opts);
}

proptest! {
    #![proptest_config(config(150))]

    #[test]
    fn mutated_batch_files_never_panic(which in 0usize..2, edits in prop::collection::vec(edit(), 1..6)) {
        let seed = tiny(["tiny_case.safetensors", "tiny.safetensors"][which]);
        exercise_batch(&apply(seed, &edits));
    }

    #[test]
    fn random_batch_files_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..512)) {
        exercise_batch(&bytes);
    }

    #[test]
    fn mutated_weight_files_never_panic(edits in prop::collection::vec(edit(), 1..6)) {
        exercise_weights(&apply(tiny("tiny.safetensors"), &edits), "safetensors");
    }
}

proptest! {
    #![proptest_config(config(60))]

    #[test]
    fn mutated_pth_checkpoints_never_panic(which in 0usize..2, edits in prop::collection::vec(edit(), 1..4)) {
        let seed = tiny(["tiny.pth", "tiny_bad_shape.pth"][which]);
        exercise_weights(&apply(seed, &edits), "pth");
    }
}

/// Forged batch headers: sizes that wrap, shapes that overflow, offsets past the end.
#[test]
fn forged_batch_headers_are_errors() {
    let body = |header: &str, data: usize| {
        let mut h = header.as_bytes().to_vec();
        h.resize(h.len().next_multiple_of(8), b' ');
        let mut out = (h.len() as u64).to_le_bytes().to_vec();
        out.extend(h);
        out.extend(std::iter::repeat_n(0u8, data));
        out
    };
    let cases = [
        (
            r#"{"history":{"dtype":"F32","shape":[9,15,2],"data_offsets":[0,1080]},"observed":{"dtype":"U8","shape":[9,15],"data_offsets":[1080,1215]},"scene_sizes":{"dtype":"I64","shape":[3],"data_offsets":[1215,1239]}}"#,
            1239,
        ),
        (
            r#"{"history":{"dtype":"F32","shape":[4294967296,4294967296,2],"data_offsets":[0,0]}}"#,
            0,
        ),
        (
            r#"{"history":{"dtype":"F32","shape":[1,1,2],"data_offsets":[0,18446744073709551615]}}"#,
            8,
        ),
    ];
    for (h, n) in cases {
        let mut bytes = body(h, n);
        // scene_sizes = [2^63-1, 2^63-1, 11] in the first case.
        if n == 1239 {
            let start = bytes.len() - 24;
            for (i, v) in [i64::MAX, i64::MAX, 11].iter().enumerate() {
                bytes[start + 8 * i..start + 8 * i + 8].copy_from_slice(&v.to_le_bytes());
            }
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("f.safetensors");
        std::fs::write(&p, &bytes).unwrap();
        assert!(Batch::read(&p).is_err());
        exercise_batch(&bytes);
    }
}

/// Sizes as options get them: small ones, the bounds, and the absurd.
fn size() -> impl Strategy<Value = usize> {
    use mtft_core::config::MAX_LEN;
    prop_oneof![
        4 => 0usize..40,
        1 => Just(MAX_LEN),
        1 => Just(MAX_LEN + 1),
        1 => Just(1usize << 63),
        1 => Just(usize::MAX),
        1 => any::<usize>(),
    ]
}

fn argoverse_recording() -> &'static Recording {
    static REC: std::sync::OnceLock<Recording> = std::sync::OnceLock::new();
    REC.get_or_init(|| {
        let bytes = std::fs::read(logs().join("argoverse1/1.csv")).unwrap();
        read_from_bytes(
            Format::Argoverse,
            Path::new("1.csv"),
            &bytes,
            &ReadOptions::default(),
        )
        .unwrap()
        .remove(0)
    })
}

proptest! {
    #![proptest_config(config(120))]

    /// Any lengths, strides, prediction times and clock (unit and offset): the options
    /// are refused, or the scenes come out quickly with the shapes the options say and
    /// finite numbers; never a panic, a hang or an allocation of the size asked.
    #[test]
    fn any_options_are_refused_or_built_quickly(
        history_len in size(),
        future_len in size(),
        stride in prop::option::of(size()),
        min_history in prop::option::of(size()),
        forecast in any::<bool>(),
        at in prop::collection::vec(-1.0..2.0f64, 0..3),
        scale in prop_oneof![Just(1.0), Just(1e-3), Just(1e3), Just(1e9)],
        offset in prop_oneof![Just(0.0), -1e16..1e16f64],
    ) {
        use mtft_core::data::scene::{FutureRule, PredictionTime};
        let mut rec = argoverse_recording().clone();
        for tr in &mut rec.tracks {
            for t in &mut tr.t {
                *t = *t * scale + offset;
            }
        }
        rec.prediction_time = rec.prediction_time.map(|t| t * scale + offset);
        let (t0, t1) = rec.time_span().unwrap();
        let opts = BuildOptions {
            history_len,
            future_len,
            stride,
            min_history,
            future: if forecast { FutureRule::Optional } else { FutureRule::Required },
            targets: TargetRule::All,
            at: at.iter().map(|u| PredictionTime::Seconds(t0 + u * (t1 - t0))).collect(),
            ..BuildOptions::new(Preset::Argoverse)
        };
        // Valid lengths up to MAX_LEN are built only up to 500 steps here: a forecast of
        // every step holds some 600 rows of them.
        if opts.validate().is_err() || history_len.max(future_len) > 500 {
            return Ok(());
        }
        let start = std::time::Instant::now();
        if let Ok((scenes, _)) = build_scenes(&rec, &opts) {
            prop_assert!(start.elapsed() < std::time::Duration::from_secs(20));
            for s in &scenes {
                prop_assert_eq!(s.history.len(), s.rows.len() * history_len * 2);
                prop_assert_eq!(s.future.len(), future_len * 2);
                prop_assert!(s.time.is_finite());
                prop_assert!(s.history.iter().chain(&s.future).all(|v| v.is_finite()));
            }
        }
    }
}
