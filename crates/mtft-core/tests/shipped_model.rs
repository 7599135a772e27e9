//! The default model that ships in models/ against the independent NumPy reference:
//! `fixtures/models/argoverse_case.safetensors` holds real Argoverse scenes (with and
//! without hidden target steps) and the predictions that `fixtures/reference/
//! make_model_case.py` computed from the same weight file, heading alignment, the kf-ca
//! prior, the history skip, re-centring, mirror averaging and the kf-cv forecast of still
//! targets included.

mod common;

use common::*;
use mtft_core::{Batch, LoadOptions, Mtft, Preset};

fn repo() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn the_shipped_argoverse_model_predicts_as_the_reference() {
    let model = Mtft::load(
        repo().join("models/argoverse.safetensors"),
        &LoadOptions::default(),
    )
    .expect("models/argoverse.safetensors ships with the repository");
    assert_eq!(model.config().preset, Preset::Argoverse);
    assert!(model.config().align_heading);
    // The reference covers the prior and the skip only because the shipped model has them.
    assert_eq!(
        model.config().prior,
        Some(mtft_core::baselines::BaselineKind::KfCa)
    );
    assert!(model.config().history_skip);
    assert!(model.config().recentre && model.config().mirror_average);
    assert_eq!(
        model.config().still_baseline,
        Some(mtft_core::baselines::BaselineKind::KfCv)
    );
    let case = Batch::read(fixtures().join("models/argoverse_case.safetensors")).unwrap();
    let bytes = std::fs::read(fixtures().join("models/argoverse_case.safetensors")).unwrap();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu).unwrap();
    let expected = tensors["expected_prediction"]
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let got = model.predict_batch(&case).unwrap();
    let d = max_abs_diff(&got, &expected);
    println!(
        "shipped argoverse model vs reference: max |diff| {d:.2e} m over {} scenes",
        case.num_scenes()
    );
    assert!(d < 1e-4, "{d}");
    // The mirror mean is part of what the reference computes: one pass is metres off.
    let one = model.single_pass().predict_batch(&case).unwrap();
    assert!(max_abs_diff(&one, &expected) > 0.05);
    // The case moves scenes by re-centring: a quarter of its scenes have the target's
    // last steps hidden, so its last observed position is not the origin.
    let moved = (0..case.num_scenes())
        .filter(|&b| {
            let row = case.scene_ranges()[b].start;
            case.observed[(row + 1) * case.history_len - 1] == 0
        })
        .count();
    assert!(moved >= case.num_scenes() / 5, "{moved}");
    // A fifth of its scenes have a parked target, forecast by kf-cv.
    let still = mtft_core::model::frame::still_scenes(
        &case.history,
        &case.observed,
        &case.scene_sizes,
        case.history_len,
        model.config().preset.rate_hz(),
    );
    assert!(still.iter().filter(|&&s| s).count() >= case.num_scenes() / 5);
    assert!(still.iter().any(|&s| !s));
    // The case exercises the model: predictions differ between scenes by metres.
    let finals: Vec<f32> = expected
        .chunks_exact(2)
        .skip(29)
        .step_by(30)
        .map(|p| p[0].hypot(p[1]))
        .collect();
    let spread = finals.iter().cloned().fold(f32::MIN, f32::max)
        - finals.iter().cloned().fold(f32::MAX, f32::min);
    assert!(spread > 1.0, "{finals:?}");
}
