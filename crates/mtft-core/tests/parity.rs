//! Parity with the independent NumPy reference (fixtures/reference/mtft_reference.py,
//! run as `python3 fixtures/reference/make_fixtures.py`): fixed weights (the rule in
//! fixtures/README.md) and inputs, expected outputs computed in float64 from the model's
//! description (`docs/model.md`).
//!
//! Tolerances: 1e-5 on predictions (random-weight predictions are ~0.1 m; the smallest
//! plausible bug tried moves them by 1e-4), 1e-4 on e_temp and v_tar.

mod common;

use common::*;
use mtft_core::model::nn::Mode;

fn check_case(path: &std::path::Path) {
    let case = read_case(path);
    let model = fixture_model(&case.config, case.weight_seed);
    let inputs = model
        .inputs(&case.history, &case.observed, &case.scene_sizes)
        .unwrap();
    let out = model.forward(&inputs, &mut Mode::Eval).unwrap();
    let flat = |t: &candle_core::Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let (e, v, p) = (flat(&out.e_temp), flat(&out.v_tar), flat(&out.prediction));
    let de = max_abs_diff(&e, &case.e_temp);
    let dv = max_abs_diff(&v, &case.v_tar);
    let dp = max_abs_diff(&p, &case.prediction);
    eprintln!(
        "{}: max |diff| e_temp {de:.2e}, v_tar {dv:.2e}, prediction {dp:.2e}",
        case.name
    );
    assert!(de < 1e-4, "{}: e_temp differs by {de}", case.name);
    assert!(dv < 1e-4, "{}: v_tar differs by {dv}", case.name);
    assert!(dp < 1e-5, "{}: prediction differs by {dp}", case.name);

    // The inference path (what `Mtft::predict` runs), at the same tolerances.
    let history: Vec<f32> = case
        .history
        .chunks_exact(2)
        .zip(&case.observed)
        .flat_map(|(xy, &o)| if o == 1 { [xy[0], xy[1]] } else { [0.0; 2] })
        .collect();
    let plan = model
        .plan()
        .expect("a frozen f32 model has an inference path");
    for threads in [1, 2] {
        let out = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| plan.forward(&history, &case.observed, &case.scene_sizes, None));
        let de = max_abs_diff(&out.e_temp, &case.e_temp);
        let dv = max_abs_diff(&out.v_tar, &case.v_tar);
        let dp = max_abs_diff(&out.prediction, &case.prediction);
        eprintln!(
            "{} (inference path, {threads} threads): e_temp {de:.2e}, v_tar {dv:.2e}, \
             prediction {dp:.2e}",
            case.name
        );
        assert!(de < 1e-4, "{}: e_temp differs by {de}", case.name);
        assert!(dv < 1e-4, "{}: v_tar differs by {dv}", case.name);
        assert!(dp < 1e-5, "{}: prediction differs by {dp}", case.name);
    }
}

#[test]
fn every_parity_fixture_matches_the_reference() {
    let mut paths: Vec<_> = std::fs::read_dir(fixtures().join("parity"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "safetensors"))
        .collect();
    paths.sort();
    // Four presets, two ablations at two presets, a single-scene batch.
    assert_eq!(paths.len(), 9, "{paths:?}");
    for p in &paths {
        check_case(p);
    }
}

#[test]
fn tiny_case_matches_the_reference() {
    check_case(&fixtures().join("tiny/tiny_case.safetensors"));
}
