//! `mtft train` end to end on real Argoverse fixture logs, with a small D.

use std::path::PathBuf;
use std::process::{Command, Output};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

fn mtft(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(args)
        .output()
        .expect("run mtft")
}

/// The `mtft.training.options` a model file records.
fn training_options(path: &str) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let text = &meta.metadata().as_ref().unwrap()["mtft.training.options"];
    serde_json::from_str(text).unwrap()
}

fn ok(o: Output) -> Output {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    o
}

#[test]
fn trains_keeps_the_best_model_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    let logs = fixtures()
        .join("logs/argoverse1")
        .to_string_lossy()
        .into_owned();
    // Every track with a complete window is a target; no split, so train = val here.
    ok(mtft(&[
        "prepare",
        &logs,
        "--preset",
        "argoverse",
        "--targets",
        "all",
        "--split",
        "none",
        "-o",
        &d("prep"),
        "-q",
    ]));
    let all = d("prep/all.safetensors");
    let common = [
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("m.safetensors"),
        "--hidden",
        "8",
        "--batch-size",
        "4",
        "--lr",
        "1e-2",
    ];
    let o = ok(mtft(&[&common[..], &["--epochs", "2"]].concat()));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("epoch 2/2") && err.contains("best model"),
        "{err}"
    );
    // Hiding like real gaps by default: the three patterns mixed, the origin re-centred.
    assert!(err.contains("hiding mix, origin last-observed"), "{err}");
    let opts = training_options(&d("m.safetensors"));
    assert_eq!(
        (&opts["hide_pattern"], &opts["origin"]),
        (&"mix".into(), &"last-observed".into())
    );
    let csv = std::fs::read_to_string(d("m.csv")).unwrap();
    assert_eq!(csv.lines().count(), 3, "{csv}");
    assert!(csv.starts_with("epoch,learning_rate,train_loss,val_loss,val_ade,val_fde,seconds"));
    // The model records its config and training; predict loads it without flags.
    let info = ok(mtft(&["info", "--weights", &d("m.safetensors")]));
    assert!(String::from_utf8_lossy(&info.stdout).contains("preset argoverse"));
    ok(mtft(&[
        "predict",
        "-w",
        &d("m.safetensors"),
        "-i",
        &all,
        "-o",
        &d("p.safetensors"),
    ]));

    // Resume to four epochs: two more lines, epoch numbering continues.
    let o = ok(mtft(
        &[
            &common[..],
            &["--resume", &d("m.state.safetensors"), "--epochs", "4"],
        ]
        .concat(),
    ));
    assert!(String::from_utf8_lossy(&o.stderr).contains("epochs 3..4"));
    let csv = std::fs::read_to_string(d("m.csv")).unwrap();
    assert_eq!(csv.lines().count(), 5, "{csv}");
    assert!(csv.lines().last().unwrap().starts_with("4,"));

    // Fine-tuning from the model file: its config (D = 8) is taken over.
    let o = ok(mtft(&[
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("f.safetensors"),
        "--init",
        &d("m.safetensors"),
        "--epochs",
        "1",
        "--batch-size",
        "4",
        "--hide-pattern",
        "uniform",
        "--origin",
        "current",
    ]));
    assert!(String::from_utf8_lossy(&o.stderr).contains("D = 8"));
    let opts = training_options(&d("f.safetensors"));
    assert_eq!(
        (&opts["hide_pattern"], &opts["origin"]),
        (&"uniform".into(), &"current".into()),
        "the release's hiding"
    );
    // The argoverse model fine-tunes as iargoverse (same L and T); a highd one cannot.
    ok(mtft(&[
        "prepare",
        &logs,
        "--preset",
        "iargoverse",
        "--split",
        "none",
        "-o",
        &d("iarg"),
        "-q",
    ]));
    let iarg = d("iarg/all.safetensors");
    let fine_tune = |init: &str| {
        mtft(&[
            "train",
            "--train",
            &iarg,
            "--val",
            &iarg,
            "-o",
            &d("i.safetensors"),
            "--init",
            init,
            "--epochs",
            "1",
        ])
    };
    ok(fine_tune(&d("m.safetensors")));
    let o = ok(mtft(&["info", "--weights", &d("i.safetensors")]));
    assert!(String::from_utf8_lossy(&o.stdout).contains("preset iargoverse"));
    let highd = fixtures()
        .join("tiny/tiny.safetensors")
        .to_string_lossy()
        .into_owned();
    let o = fine_tune(&highd);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("is a highd model (L = 15, T = 25)"), "{err}");
}

#[test]
fn data_of_another_preset_or_without_future_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir
        .path()
        .join("m.safetensors")
        .to_string_lossy()
        .into_owned();
    let tiny = fixtures()
        .join("tiny/tiny_case.safetensors")
        .to_string_lossy()
        .into_owned();
    // The tiny case is a highd batch without `future`.
    let o = mtft(&[
        "train", "--train", &tiny, "--val", &tiny, "-o", &out, "--hidden", "8",
    ]);
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no future"), "{err}");
    let o = mtft(&[
        "train",
        "--train",
        &tiny,
        "--val",
        &tiny,
        "-o",
        &out,
        "--preset",
        "argoverse",
    ]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("prepared for highd"));
}

#[test]
fn trains_on_incomplete_futures_with_a_physics_prior() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).to_string_lossy().into_owned();
    let logs = fixtures()
        .join("logs/argoverse1")
        .to_string_lossy()
        .into_owned();
    // Up to each log's end: the later scenes know only part of their future, the last
    // ones none of it.
    ok(mtft(&[
        "prepare",
        &logs,
        "--preset",
        "argoverse",
        "--targets",
        "all",
        "--min-history",
        "5",
        "--future",
        "optional",
        "--split",
        "none",
        "-o",
        &d("prep"),
        "-q",
    ]));
    let all = d("prep/all.safetensors");
    let batch = mtft_core::Batch::read(&all).unwrap();
    let mask = batch
        .future_observed
        .as_ref()
        .expect("a mask of known steps");
    assert!(mask.contains(&0) && mask.contains(&1));
    let o = ok(mtft(&[
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("m.safetensors"),
        "--hidden",
        "8",
        "--batch-size",
        "4",
        "--epochs",
        "1",
        "--prior",
        "kf-cv",
        "--zero-init-output",
    ]));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("scenes with no known future step left out"),
        "{err}"
    );
    assert!(err.contains("epoch 1/1"), "{err}");
    let info = ok(mtft(&["info", "--weights", &d("m.safetensors")]));
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(text.contains("residual to the kf-cv baseline"), "{text}");
    let o = ok(mtft(&[
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("q.safetensors"),
        "--hidden",
        "8",
        "--batch-size",
        "4",
        "--epochs",
        "1",
        "-q",
    ]));
    assert!(
        o.stderr.is_empty() && o.stdout.is_empty(),
        "-q prints nothing"
    );
    // The prior is the model's own: it cannot be put on other weights.
    let o = mtft(&[
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("f.safetensors"),
        "--init",
        &d("m.safetensors"),
        "--prior",
        "kf-ca",
    ]);
    assert_eq!(
        o.status.code(),
        Some(2),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let o = mtft(&[
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("f.safetensors"),
        "--init",
        &d("m.safetensors"),
        "--prior",
        "kf-ca",
        "--zero-init-output",
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stderr).contains("already predicts the residual to kf-cv"));
    // A model without one learns the residual from its own features: it starts as the prior.
    ok(mtft(&[
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-o",
        &d("r.safetensors"),
        "--init",
        &d("q.safetensors"),
        "--prior",
        "kf-cv",
        "--zero-init-output",
        "--epochs",
        "1",
        "--batch-size",
        "4",
        "--lr",
        "1e-9",
    ]));
    let info = ok(mtft(&["info", "--weights", &d("r.safetensors")]));
    assert!(String::from_utf8_lossy(&info.stdout).contains("residual to the kf-cv baseline"));
    let started = mtft_core::Mtft::load(d("r.safetensors"), &Default::default()).unwrap();
    let kf = mtft_core::baselines::BaselineKind::KfCv.build();
    let scenes = mtft_core::train::with_known_future(&batch).0;
    let want = kf.predict_targets(&scenes, 10.0, 30).unwrap();
    let got = started.predict_batch(&scenes).unwrap();
    let worst = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(worst < 1e-3, "off the prior by {worst} m");
    // With the encoder frozen only the decoder's weights move; it needs weights to keep.
    let frozen = [
        "--prior",
        "kf-cv",
        "--zero-init-output",
        "--freeze-encoder",
        "--epochs",
        "2",
        "--batch-size",
        "4",
        "--lr",
        "1e-2",
    ];
    let mut args = vec!["train", "--train", &all, "--val", &all, "-q"];
    args.extend(frozen);
    let o = mtft(&args);
    assert_eq!(o.status.code(), Some(2), "--freeze-encoder without --init");
    let (init, out) = (d("q.safetensors"), d("z.safetensors"));
    args.extend(["--init", init.as_str(), "-o", out.as_str()]);
    ok(mtft(&args));
    assert_eq!(training_options(&out)["freeze_encoder"], true);
    let (a, b) = (std::fs::read(&init).unwrap(), std::fs::read(&out).unwrap());
    let (a, b) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    let mut moved = Vec::new();
    for (name, t) in a.tensors() {
        if t.data() != b.tensor(&name).unwrap().data() {
            moved.push(name);
        }
    }
    moved.sort();
    assert!(!moved.is_empty(), "the decoder learnt nothing");
    assert!(moved.iter().all(|n| n.starts_with("dec_")), "{moved:?}");
    // A decoder drawn afresh over the file's features, mirrored scenes: recorded, and
    // shown by info.
    let fresh = d("f.safetensors");
    let mut args = vec![
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-q",
        "--fresh-decoder",
        "--mirror",
    ];
    args.extend(["--init", init.as_str(), "-o", fresh.as_str()]);
    args.extend(frozen);
    ok(mtft(&args));
    assert_eq!(training_options(&fresh)["fresh_decoder"], true);
    assert_eq!(training_options(&fresh)["mirror"], true);
    let info = ok(mtft(&["info", "--weights", &fresh]));
    assert!(String::from_utf8_lossy(&info.stdout)
        .contains("encoder frozen, decoder drawn afresh, scenes mirrored at random"));
    // The history skip: added to a file's network, recorded, and predicting.
    let skip = d("s.safetensors");
    let mut args = vec![
        "train",
        "--train",
        &all,
        "--val",
        &all,
        "-q",
        "--history-skip",
    ];
    args.extend(["--init", init.as_str(), "-o", skip.as_str()]);
    args.extend(frozen);
    ok(mtft(&args));
    let info = ok(mtft(&["info", "--weights", &skip]));
    let text = String::from_utf8_lossy(&info.stdout);
    assert!(
        text.contains("(history_skip)") && text.contains("dec_skip.input_std"),
        "{text}"
    );
    // The recipe of the run that wrote it.
    assert!(
        text.contains("recipe: 4 scenes a step, lr 0.01 halved every 25 epochs")
            && text.contains("origin last-observed, seed 0, encoder frozen, readout from zero"),
        "{text}"
    );
    let csv = d("s.csv");
    ok(mtft(&[
        "predict", "-i", &all, "-w", &skip, "-o", &csv, "-q",
    ]));
    assert!(std::fs::read_to_string(&csv).unwrap().lines().count() > 30);
    // eval scores the known steps and says how many targets each horizon scored.
    let o = ok(mtft(&["eval", "-i", &all, "-w", &d("m.safetensors")]));
    assert!(String::from_utf8_lossy(&o.stdout).contains("\nScored: targets whose truth is known"));
}
