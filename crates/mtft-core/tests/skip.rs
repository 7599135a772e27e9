//! The history skip (`Config::history_skip`): a standardised linear layer on the
//! target's own history and the prior's path, added to `v_tar`; its statistics come from
//! the training data; a model with it saves, loads and predicts on the graph.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use common::*;
use mtft_core::baselines::{self, BaselineKind};
use mtft_core::model::nn::Mode;
use mtft_core::rng::SplitMix64;
use mtft_core::train::{TrainOptions, Trainer};
use mtft_core::{Batch, Config, Mtft, Preset, Storage};

fn scenes(l: usize, t: usize, sizes: &[usize], seed: u64) -> Batch {
    let mut rng = SplitMix64::new(seed);
    let mut b = Batch {
        history_len: l,
        future_len: t,
        scene_sizes: sizes.to_vec(),
        future: Some(Vec::new()),
        ..Batch::default()
    };
    for (s, &size) in sizes.iter().enumerate() {
        for row in 0..size {
            let (vx, vy) = (rng.next_unit() * 3.0 - 1.0, rng.next_unit() - 0.5);
            for j in 0..l {
                let k = j as f64 - (l - 1) as f64;
                b.history.extend([(vx * k) as f32, (vy * k) as f32]);
                // The target's last step is observed (it is the origin); one target misses
                // others.
                b.observed
                    .push(u8::from(j == l - 1 || !(s == 1 && row == 0 && j % 3 == 0)));
            }
            if row == 0 {
                for j in 1..=t {
                    b.future
                        .as_mut()
                        .unwrap()
                        .extend([(vx * j as f64) as f32, (vy * j as f64) as f32]);
                }
            }
        }
    }
    b
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn the_skip_is_absent_from_the_releases_config_and_tensors() {
    let released = Config::preset(Preset::Argoverse);
    let json = serde_json::to_value(&released).unwrap();
    assert!(json.get("history_skip").is_none(), "{json}");
    assert!(released
        .tensor_shapes()
        .iter()
        .all(|(n, _)| !n.starts_with("dec_skip")));
    let ours = released.clone().with_history_skip(true);
    let back: Config = serde_json::from_str(&serde_json::to_string(&ours).unwrap()).unwrap();
    assert!(back.history_skip);
    let skip_tensors = ours.tensor_shapes().len() - released.tensor_shapes().len();
    assert_eq!(skip_tensors, 4);
}

#[test]
fn the_skip_adds_a_standardised_linear_layer_to_v_tar() {
    let base = Config::preset(Preset::Argoverse).with_prior(Some(BaselineKind::KfCa));
    let config = base.clone().with_history_skip(true);
    let (l, t, d, f) = (
        base.history_len,
        base.future_len,
        base.hidden,
        config.skip_inputs(),
    );
    assert_eq!(f, 3 * l + 2 * t);
    // The fixture's weights of the network, the skip's own from the trainer's init.
    let mut weights = fixture_weights(&base, 3);
    for (name, tensor) in mtft_core::weights::init(&config, 3).unwrap() {
        if name.starts_with("dec_skip") {
            weights.insert(name, tensor);
        }
    }
    let mean: Vec<f32> = (0..f).map(|j| (j as f32 * 0.7).sin()).collect();
    let std: Vec<f32> = (0..f).map(|j| 1.0 + (j % 3) as f32).collect();
    weights.insert(
        "dec_skip.input_mean".into(),
        Tensor::new(mean.as_slice(), &Device::Cpu).unwrap(),
    );
    weights.insert(
        "dec_skip.input_std".into(),
        Tensor::new(std.as_slice(), &Device::Cpu).unwrap(),
    );
    let (w, bias) = (
        values(&weights["dec_skip.weight"]),
        values(&weights["dec_skip.bias"]),
    );
    let build = |c: &Config| {
        Mtft::new(
            VarBuilder::from_tensors(weights.clone(), DType::F32, &Device::Cpu),
            c,
        )
        .unwrap()
    };
    let (plain, skipped) = (build(&base), build(&config));
    assert!(plain.plan().is_some() && skipped.plan().is_some());
    let data = scenes(l, t, &[3, 2, 4], 5);
    let v_tar = |m: &Mtft| {
        let inputs = m
            .inputs(&data.history, &data.observed, &data.scene_sizes)
            .unwrap();
        values(&m.forward(&inputs, &mut Mode::Eval).unwrap().v_tar)
    };
    let (v0, v1) = (v_tar(&plain), v_tar(&skipped));
    // By hand: the target's positions (0 where missing), its mask, kf-ca's path.
    let filled: Vec<f32> = data
        .history
        .chunks_exact(2)
        .zip(&data.observed)
        .flat_map(|(p, &o)| if o != 0 { [p[0], p[1]] } else { [0.0, 0.0] })
        .collect();
    let kf = baselines::target_paths(
        BaselineKind::KfCa.build().as_ref(),
        &filled,
        &data.observed,
        &data.scene_sizes,
        l,
        10.0,
        t,
    );
    let mut worst = 0f32;
    let mut row = 0;
    for (s, &size) in data.scene_sizes.iter().enumerate() {
        let mut x: Vec<f32> = filled[row * l * 2..(row + 1) * l * 2].to_vec();
        x.extend(
            data.observed[row * l..(row + 1) * l]
                .iter()
                .map(|&o| f32::from(o)),
        );
        x.extend_from_slice(&kf[s * t * 2..(s + 1) * t * 2]);
        for k in 0..d {
            let added: f32 = bias[k]
                + (0..f)
                    .map(|j| w[k * f + j] * (x[j] - mean[j]) / std[j])
                    .sum::<f32>();
            worst = worst.max((v1[s * d + k] - v0[s * d + k] - added).abs());
        }
        row += size;
    }
    assert!(worst < 1e-3, "{worst}");
    let moved = v0
        .iter()
        .zip(&v1)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(moved > 0.1, "the skip changes v_tar: {moved}");
    // The fast engine (standardisation folded into its weights) predicts as the graph.
    let inputs = skipped
        .inputs(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    let graph = values(
        &skipped
            .forward(&inputs, &mut Mode::Eval)
            .unwrap()
            .prediction,
    );
    let fast = skipped
        .predict(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    let d = max_abs_diff(&fast, &graph);
    assert!(d < 1e-3, "fast engine against the graph: {d} m");
    let without = plain
        .predict(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    assert!(
        max_abs_diff(&fast, &without) > 1e-3,
        "the fast engine applies the skip"
    );
}

#[test]
fn the_statistics_are_the_training_datas_and_the_model_saves_and_loads() {
    let mut config = Config::preset(Preset::Argoverse)
        .with_hidden(16)
        .with_prior(Some(BaselineKind::KfCv))
        .with_history_skip(true);
    config.heads = 2;
    let (l, t) = (config.history_len, config.future_len);
    let data = scenes(l, t, &[2, 3, 1, 2, 2, 1], 8);
    let mut options = TrainOptions::released(&config);
    // No hiding, no re-centring, no rotation: the inputs are the data's own.
    options.hide_hi = 0.0;
    options.origin = mtft_core::data::origin::Origin::Current;
    options.rotate = false;
    options.batch_size = 3;
    options.epochs = 1;
    options.learning_rate = 1e-3;
    let mut trainer = Trainer::new(&config, options).unwrap();
    let start = values(&trainer.tensors()["dec_skip.input_std"]);
    assert!(start.iter().all(|&s| s == 1.0));
    trainer.set_skip_statistics(&data).unwrap();
    let (mean, std) = (
        values(&trainer.tensors()["dec_skip.input_mean"]),
        values(&trainer.tensors()["dec_skip.input_std"]),
    );
    // Target x at history step 0, over the six targets.
    let starts: Vec<usize> = data
        .scene_sizes
        .iter()
        .scan(0, |row, &s| {
            let r = *row;
            *row += s;
            Some(r)
        })
        .collect();
    let x0: Vec<f64> = starts
        .iter()
        .map(|&r| {
            if data.observed[r * l] != 0 {
                f64::from(data.history[r * l * 2])
            } else {
                0.0
            }
        })
        .collect();
    let m = x0.iter().sum::<f64>() / 6.0;
    let s = (x0.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 6.0).sqrt();
    assert!((f64::from(mean[0]) - m).abs() < 1e-4 && (f64::from(std[0]) - s).abs() < 1e-4);
    // The last step's mask is 1 everywhere: its deviation is the floor, not 0.
    assert_eq!(std[2 * l + l - 1], 0.01);
    // The statistics are not trained: a training epoch leaves them as they are.
    trainer.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    assert_eq!(values(&trainer.tensors()["dec_skip.input_mean"]), mean);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("skip.safetensors");
    trainer.save_model(&path, Storage::F32).unwrap();
    let loaded = Mtft::load(&path, &Default::default()).unwrap();
    assert!(loaded.config().history_skip);
    let want = trainer.model().predict_batch(&data).unwrap();
    let got = loaded.predict_batch(&data).unwrap();
    assert!(max_abs_diff(&got, &want) < 1e-5);
    // Stored as f16, the weights are f16 and the statistics stay f32, unrounded.
    let half = dir.path().join("half.safetensors");
    trainer.save_model(&half, Storage::F16).unwrap();
    let bytes = std::fs::read(&half).unwrap();
    let stored = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for (name, dtype) in [
        ("dec_skip.weight", safetensors::Dtype::F16),
        ("dec_l3.weight", safetensors::Dtype::F16),
        ("dec_skip.input_mean", safetensors::Dtype::F32),
        ("dec_skip.input_std", safetensors::Dtype::F32),
    ] {
        assert_eq!(stored.tensor(name).unwrap().dtype(), dtype, "{name}");
    }
    let (_, halved) = mtft_core::weights::load(&half, &Default::default()).unwrap();
    assert_eq!(
        values(&halved["dec_skip.input_mean"]),
        mean,
        "the mean is not rounded to f16"
    );
    assert!(mean.iter().any(|&m| f32::from(half::f16::from_f32(m)) != m));
    // A file without the skip's tensors does not load as a skip model.
    let mut tensors: HashMap<String, Tensor> = trainer.tensors();
    tensors.remove("dec_skip.input_std");
    assert!(mtft_core::weights::check(&path, &tensors, &config).is_err());
}
