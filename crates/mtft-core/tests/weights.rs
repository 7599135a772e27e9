//! Strict loading, saving and the import of PyTorch checkpoints, on the tiny fixtures
//! (fixtures/tiny: D = 16, the same weights as safetensors and as a real torch.save file).

mod common;

use std::collections::{BTreeMap, HashMap};

use candle_core::{Device, Tensor};
use common::*;
use mtft_core::weights::{self, read_pth};
use mtft_core::{Config, LoadOptions, Mtft, Preset, Storage, Variant};

fn highd() -> LoadOptions {
    LoadOptions {
        preset: Some(Preset::Highd),
        variant: None,
    }
}

fn tiny_tensors() -> HashMap<String, Tensor> {
    let (_, t) = weights::load(
        &fixtures().join("tiny/tiny.safetensors"),
        &LoadOptions::default(),
    )
    .unwrap();
    t
}

#[test]
fn pth_checkpoint_imports_to_the_same_tensors_and_predictions() {
    let pth = read_pth(&fixtures().join("tiny/tiny.pth")).unwrap();
    let st = tiny_tensors();
    assert_eq!(pth.len(), 48);
    for (name, t) in &st {
        let diff = (t - &pth[name])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(diff, 0.0, "{name}");
    }
    // Without metadata the preset must be given; D is read off enc_l1.weight.
    let e = Mtft::load(fixtures().join("tiny/tiny.pth"), &LoadOptions::default()).unwrap_err();
    assert!(e.to_string().contains("--preset"), "{e}");
    let from_pth = Mtft::load(fixtures().join("tiny/tiny.pth"), &highd()).unwrap();
    assert_eq!(from_pth.config().hidden, 16);
    let case = read_case(&fixtures().join("tiny/tiny_case.safetensors"));
    let p = from_pth
        .predict(&case.history, &case.observed, &case.scene_sizes)
        .unwrap();
    assert!(max_abs_diff(&p, &case.prediction) < 1e-5);
}

#[test]
fn a_wrong_shape_names_the_tensor_and_both_shapes() {
    let e = Mtft::load(fixtures().join("tiny/tiny_bad_shape.pth"), &highd())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("`enc_l1.weight`") && e.contains("[16, 3]") && e.contains("[16, 2]"),
        "{e}"
    );
}

#[test]
fn missing_and_unexpected_tensors_are_errors_but_enc_l5_is_optional() {
    let config = Config::preset(Preset::Highd).with_hidden(16);
    let path = std::path::Path::new("w.safetensors");
    let mut t = tiny_tensors();
    weights::check(path, &t, &config).unwrap();
    t.remove("enc_l5.weight");
    t.remove("enc_l5.bias");
    weights::check(path, &t, &config).unwrap();
    let w = t.remove("dec_LT.bias_hh").unwrap();
    let e = weights::check(path, &t, &config).unwrap_err().to_string();
    assert!(
        e.contains("`dec_LT.bias_hh` is missing") && e.contains("[64]"),
        "{e}"
    );
    t.insert("dec_LT.bias_hh".into(), w);
    t.insert(
        "decoder.extra".into(),
        Tensor::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    );
    let e = weights::check(path, &t, &config).unwrap_err().to_string();
    assert!(e.contains("unexpected tensor `decoder.extra`"), "{e}");
    // An MTFT checkpoint is not an M-TF one: the fusion tensors are unexpected there.
    t.remove("decoder.extra");
    let e = weights::check(path, &t, &config.clone().with_variant(Variant::MTf))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("enc_l3.weight") || e.contains("MultiScaleFus"),
        "{e}"
    );
}

#[test]
fn save_records_the_config_and_loads_back_exactly_f32_and_closely_f16() {
    let dir = tempfile::tempdir().unwrap();
    let config = Config::preset(Preset::Highd).with_hidden(16);
    let t = tiny_tensors();
    let extra: BTreeMap<String, String> = [("mtft.note".to_string(), "test".to_string())].into();
    let case = read_case(&fixtures().join("tiny/tiny_case.safetensors"));
    for (storage, tol) in [(Storage::F32, 0.0), (Storage::F16, 2e-3)] {
        let p = dir.path().join(format!("{storage:?}.safetensors"));
        weights::save(&p, &t, &config, &extra, storage).unwrap();
        // The preset comes from the metadata; a contradicting explicit one is refused.
        let model = Mtft::load(&p, &LoadOptions::default()).unwrap();
        assert_eq!(model.config(), &config);
        let e = Mtft::load(
            &p,
            &LoadOptions {
                preset: Some(Preset::Argoverse),
                variant: None,
            },
        )
        .unwrap_err();
        assert!(
            e.to_string()
                .contains("highd model, but argoverse was asked for"),
            "{e}"
        );
        let pred = model
            .predict(&case.history, &case.observed, &case.scene_sizes)
            .unwrap();
        let d = max_abs_diff(&pred, &case.prediction);
        assert!(d <= tol + 1e-5, "{storage:?}: {d}");
    }
    let f32_len = std::fs::metadata(dir.path().join("F32.safetensors"))
        .unwrap()
        .len();
    let f16_len = std::fs::metadata(dir.path().join("F16.safetensors"))
        .unwrap()
        .len();
    assert!(
        (f16_len as f64) < 0.55 * f32_len as f64,
        "{f16_len} vs {f32_len}"
    );
    // Heading alignment is part of the recorded config, and changes the prediction.
    let p = dir.path().join("aligned.safetensors");
    weights::save(
        &p,
        &t,
        &config.clone().with_align_heading(true),
        &extra,
        Storage::F32,
    )
    .unwrap();
    let aligned = Mtft::load(&p, &LoadOptions::default()).unwrap();
    assert!(aligned.config().align_heading);
    let pred = aligned
        .predict(&case.history, &case.observed, &case.scene_sizes)
        .unwrap();
    assert!(max_abs_diff(&pred, &case.prediction) > 1e-4);
}

#[test]
fn not_a_weight_file_is_an_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("notes.txt");
    std::fs::write(&p, "hello").unwrap();
    let e = Mtft::load(&p, &highd()).unwrap_err().to_string();
    assert!(
        e.contains("notes.txt") && e.contains("not a safetensors file"),
        "{e}"
    );
    let e = Mtft::load(dir.path().join("absent.pth"), &highd())
        .unwrap_err()
        .to_string();
    assert!(e.contains("absent.pth"), "{e}");
}
