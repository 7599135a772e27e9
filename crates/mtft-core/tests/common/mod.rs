//! Test helpers: the fixture weight rule (fixtures/README.md) and fixture readers.
#![allow(dead_code)]

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use mtft_core::rng::{fnv1a64, mix64};
use mtft_core::{Config, Mtft};

pub fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures")
}

/// The deterministic weights of fixtures/README.md ("The weight rule"):
/// `r_i = 2 u_i - 1` from SplitMix64 seeded with `seed ^ fnv1a64(name)`; layer norm
/// weights `1 + 0.2 r`, biases `0.1 r`; `dec_LT.*` `r / sqrt(D)`; other tensors
/// `r / sqrt(fan_in)`.
pub fn fixture_weights(config: &Config, seed: u64) -> HashMap<String, Tensor> {
    let shapes = config.tensor_shapes();
    let fan_in = |name: &str| -> usize {
        let weight = name.replace(".bias", ".weight");
        let shape = &shapes
            .iter()
            .find(|(n, _)| *n == weight)
            .expect("weight of bias")
            .1;
        shape[1]
    };
    shapes
        .iter()
        .map(|(name, shape)| {
            let s = seed ^ fnv1a64(name);
            let count: usize = shape.iter().product();
            let (offset, scale) = if name.contains("layer_norm") {
                if name.ends_with(".weight") {
                    (1.0, 0.2)
                } else {
                    (0.0, 0.1)
                }
            } else if name.starts_with("dec_LT.") {
                (0.0, 1.0 / (config.hidden as f64).sqrt())
            } else {
                (0.0, 1.0 / (fan_in(name) as f64).sqrt())
            };
            let values: Vec<f32> = (1..=count as u64)
                .map(|i| {
                    let z = mix64(s.wrapping_add(i.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
                    let r = 2.0 * ((z >> 40) as f64 / 16_777_216.0) - 1.0;
                    (offset + r * scale) as f32
                })
                .collect();
            (
                name.clone(),
                Tensor::from_vec(values, shape.as_slice(), &Device::Cpu).unwrap(),
            )
        })
        .collect()
}

pub fn fixture_model(config: &Config, seed: u64) -> Mtft {
    let vb = VarBuilder::from_tensors(fixture_weights(config, seed), DType::F32, &Device::Cpu);
    Mtft::new(vb, config).unwrap()
}

/// One parity case written by fixtures/reference/make_fixtures.py.
pub struct Case {
    pub name: String,
    pub config: Config,
    pub weight_seed: u64,
    pub history: Vec<f32>,
    pub observed: Vec<u8>,
    pub scene_sizes: Vec<usize>,
    pub prediction: Vec<f32>,
    pub e_temp: Vec<f32>,
    pub v_tar: Vec<f32>,
}

pub fn read_case(path: &std::path::Path) -> Case {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap();
    let f32s = |k: &str| tensors[k].flatten_all().unwrap().to_vec1::<f32>().unwrap();
    Case {
        name: path.file_stem().unwrap().to_string_lossy().into_owned(),
        config: serde_json::from_str(&meta["mtft.config"]).unwrap(),
        weight_seed: meta["weight_seed"].parse().unwrap(),
        history: f32s("history"),
        observed: tensors["observed"]
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap(),
        scene_sizes: tensors["scene_sizes"]
            .to_vec1::<i64>()
            .unwrap()
            .into_iter()
            .map(|s| s as usize)
            .collect(),
        prediction: f32s("expected_prediction"),
        e_temp: f32s("expected_e_temp"),
        v_tar: f32s("expected_v_tar"),
    }
}

pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}
