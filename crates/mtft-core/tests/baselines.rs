//! The physics baselines against the independent NumPy implementation of
//! `fixtures/reference/make_baseline_case.py`: real Argoverse targets, as built and with
//! steps hidden (among them the last ones, which the filters extrapolate across).

mod common;

use common::*;
use mtft_core::baselines::BaselineKind;
use mtft_core::Batch;

#[test]
fn the_baselines_predict_as_the_numpy_reference() {
    let path = fixtures().join("baselines/argoverse_case.safetensors");
    let case = Batch::read(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &candle_core::Device::Cpu).unwrap();
    let hidden_last = (0..case.num_scenes())
        .filter(|&s| case.observed[s * case.history_len + case.history_len - 1] == 0)
        .count();
    assert!(hidden_last > 50, "the case hides last steps: {hidden_last}");
    for (kind, name) in [
        (BaselineKind::Cv, "expected_cv"),
        (BaselineKind::KfCv, "expected_kf_cv"),
        (BaselineKind::KfCa, "expected_kf_ca"),
    ] {
        let expected = tensors[name]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let got = kind.build().predict_targets(&case, 10.0, 30).unwrap();
        let d = max_abs_diff(&got, &expected);
        println!(
            "{name}: max |diff| {d:.2e} m over {} targets",
            case.num_scenes()
        );
        assert!(d < 1e-4, "{name}: {d}");
        // The filters differ from each other by metres somewhere: the case tells them apart.
        let cv = tensors["expected_cv"]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        if kind != BaselineKind::Cv {
            assert!(max_abs_diff(&got, &cv) > 1.0);
        }
    }
}
