//! Training: gradients against finite differences, the loss going down, and resuming
//! giving the same run as not stopping.

mod common;

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use mtft_core::model::nn::Mode;
use mtft_core::rng::SplitMix64;
use mtft_core::train::{loss, Loss, TrainOptions, Trainer};
use mtft_core::{weights, Batch, Config, Mtft, Preset, Variant};

fn small_config(variant: Variant) -> Config {
    let mut c = Config::preset(Preset::Argoverse)
        .with_variant(variant)
        .with_hidden(8);
    c.history_len = 6;
    c.future_len = 4;
    c.heads = 3;
    c.dropout = 0.0;
    c
}

/// Scenes of vehicles driving straight at their own speed and heading, in the target's
/// frame, with some steps missing.
fn straight_scenes(config: &Config, scenes: usize, seed: u64) -> Batch {
    let (l, t) = (config.history_len, config.future_len);
    let mut rng = SplitMix64::new(seed);
    let mut b = Batch {
        history_len: l,
        future_len: t,
        future: Some(Vec::new()),
        ..Batch::default()
    };
    for _ in 0..scenes {
        let size = 1 + rng.below(3) as usize;
        for row in 0..size {
            let (vx, vy) = (rng.next_unit() * 2.0 + 0.5, rng.next_unit() - 0.5);
            let (ox, oy) = if row == 0 {
                (0.0, 0.0)
            } else {
                (rng.next_unit() * 20.0 - 10.0, rng.next_unit() * 6.0 - 3.0)
            };
            for j in 0..l {
                let k = j as f64 - (l - 1) as f64;
                b.history
                    .extend([(ox + vx * k) as f32, (oy + vy * k) as f32]);
                b.observed
                    .push(u8::from(rng.next_unit() > 0.2 || j == l - 1));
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
        b.scene_sizes.push(size);
    }
    b
}

fn options(seed: u64) -> TrainOptions {
    TrainOptions {
        epochs: 3,
        batch_size: 8,
        learning_rate: 3e-3,
        halve_every: 25,
        loss: Loss::L1Final,
        rotate: true,
        hide_lo: 0.0,
        hide_hi: 0.5,
        hide_pattern: mtft_core::data::masking::HidePattern::Uniform,
        observed_share: 0.0,
        origin: mtft_core::data::origin::Origin::Current,
        seed,
        epoch_scenes: None,
        forget_bias: 0.0,
        embed_init_scale: 1.0,
        lr_fan_in: false,
        zero_init_output: false,
        freeze_encoder: false,
        readout_lr_scale: 1.0,
        fresh_decoder: false,
        mirror: false,
    }
}

#[test]
fn a_frozen_encoder_keeps_its_weights_while_the_decoder_learns() {
    let config = small_config(Variant::Mtft).with_hidden(16);
    let data = straight_scenes(&config, 16, 1);
    let mut opts = options(5);
    opts.batch_size = 16;
    opts.learning_rate = 1e-2;
    opts.freeze_encoder = true;
    let start = Trainer::new(&config, options(5)).unwrap().tensors();
    let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Copied out: the trainer's weights share storage with the tensors it was given.
    let start_values: HashMap<String, Vec<f32>> =
        start.iter().map(|(k, t)| (k.clone(), values(t))).collect();
    let mut trainer = Trainer::from_tensors(&config, opts, start).unwrap();
    // The decoder is trained: predictions follow it on the graph, not a frozen copy.
    assert!(trainer.model().plan().is_none());
    let before = trainer.evaluate(&data, 0).unwrap();
    for _ in 0..10 {
        trainer.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    }
    let after = trainer.evaluate(&data, 0).unwrap();
    assert!(after.loss < before.loss, "{before:?} -> {after:?}");
    let end = trainer.tensors();
    let mut moved = 0;
    for (name, v) in &start_values {
        let same = *v == values(&end[name]);
        if mtft_core::train::is_decoder(name) {
            moved += usize::from(!same);
        } else {
            assert!(same, "{name} changed with the encoder frozen");
        }
    }
    // dec_LT (four tensors) and dec_l1..3 (two each).
    assert_eq!(moved, 10);
    // The gradients say the same: none for a frozen weight.
    let (_, grads) = trainer.gradients(&data).unwrap();
    assert!(!grads.is_empty() && grads.keys().all(|k| mtft_core::train::is_decoder(k)));
}

#[test]
fn a_redrawn_decoder_is_a_new_models_and_the_rest_is_kept() {
    let config = small_config(Variant::Mtft)
        .with_hidden(16)
        .with_history_skip(true);
    let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Trained weights of another seed, with made-up skip statistics.
    let mut trained = Trainer::new(&config, options(3)).unwrap().tensors();
    let stats = Tensor::full(0.5f32, trained["dec_skip.input_std"].dims(), &Device::Cpu).unwrap();
    trained.insert("dec_skip.input_std".into(), stats);
    let before: HashMap<String, Vec<f32>> = trained
        .iter()
        .map(|(k, t)| (k.clone(), values(t)))
        .collect();
    let mut opts = options(9);
    opts.zero_init_output = true;
    opts.forget_bias = 2.0;
    Trainer::redraw_decoder(&config, &opts, &mut trained).unwrap();
    let new_model = Trainer::new(&config, opts).unwrap().tensors();
    for (name, was) in &before {
        let now = values(&trained[name]);
        if mtft_core::train::is_decoder(name) && !name.starts_with("dec_skip.input_") {
            assert_eq!(
                now,
                values(&new_model[name]),
                "{name} is not the new model's"
            );
            assert_ne!(&now, was, "{name} was not redrawn");
        } else {
            assert_eq!(&now, was, "{name} changed");
        }
    }
    // The initialisation options hold for the redrawn decoder too.
    assert!(values(&trained["dec_l3.weight"]).iter().all(|&w| w == 0.0));
    let d = config.hidden;
    assert!(values(&trained["dec_LT.bias_ih"])[d..2 * d]
        .iter()
        .all(|&b| b >= 2.0 - 0.3));
}

#[test]
fn mirroring_flips_about_half_the_scenes_whole_and_leaves_the_rest() {
    let config = small_config(Variant::Mtft);
    let data = straight_scenes(&config, 64, 4);
    let mut mirrored = data.clone();
    mtft_core::train::mirror_scenes(&mut mirrored, &mut SplitMix64::new(3));
    let (l, t) = (data.history_len, data.future_len);
    let (ranges, future) = (data.scene_ranges(), data.future.as_ref().unwrap());
    let got = mirrored.future.as_ref().unwrap();
    let mut flipped = 0;
    for (s, rows) in ranges.iter().enumerate() {
        let h = rows.start * l * 2..rows.end * l * 2;
        let f = s * t * 2..(s + 1) * t * 2;
        let pairs = data.history[h.clone()]
            .chunks_exact(2)
            .zip(mirrored.history[h].chunks_exact(2))
            .chain(
                future[f.clone()]
                    .chunks_exact(2)
                    .zip(got[f].chunks_exact(2)),
            );
        let (mut same, mut flip) = (true, true);
        for (a, b) in pairs {
            same &= a == b;
            flip &= a[0] == b[0] && a[1] == -b[1];
        }
        // Each scene is one or the other, history and future together (its y is not all 0).
        assert!(same != flip, "scene {s}");
        flipped += usize::from(flip);
    }
    assert!((16..=48).contains(&flipped), "{flipped} of 64");
    assert_eq!(mirrored.observed, data.observed);
}

#[test]
fn gradients_match_finite_differences() {
    for variant in [Variant::Mtft, Variant::MTf] {
        let config = small_config(variant);
        let init = weights::init(&config, 3).unwrap();
        // f64 so that central differences are accurate to ~1e-8.
        let vars: HashMap<String, Var> = init
            .iter()
            .map(|(k, t)| {
                (
                    k.clone(),
                    Var::from_tensor(&t.to_dtype(DType::F64).unwrap()).unwrap(),
                )
            })
            .collect();
        let model = model_on(&vars, &config, DType::F64);
        let data = straight_scenes(&config, 3, 9);
        let inputs = model
            .inputs(&data.history, &data.observed, &data.scene_sizes)
            .unwrap();
        let future = Tensor::from_vec(
            data.future.clone().unwrap(),
            (3, config.future_len, 2),
            &Device::Cpu,
        )
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap();
        let mut rng = SplitMix64::new(0);
        let objective = |model: &Mtft, rng: &mut SplitMix64| {
            let out = model.forward(&inputs, &mut Mode::Train(rng)).unwrap();
            loss(Loss::Mse, &out.prediction, &future).unwrap()
        };
        let grads = objective(&model, &mut rng).backward().unwrap();
        let mut checked = 0;
        for name in [
            "enc_l1.weight",
            "TempEL.enc_self_attn.W_Q.weight",
            "TempEL.enc_self_attn.layer_norm.weight",
            "TempEL.ffn.Linear1.bias",
            "enc_l2.weight",
            "MultiScaleFus.W_K.weight",
            "enc_l3.weight",
            "GlobalSocial.W_V.weight",
            "GlobalSocial.layer_norm.bias",
            "dec_LT.weight_hh",
            "dec_l3.bias",
        ] {
            let Some(var) = vars.get(name) else {
                assert_eq!(variant, Variant::MTf, "{name}");
                continue;
            };
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{name}: no gradient"));
            let g = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let base = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f64>()
                .unwrap();
            for &i in &[0, base.len() / 2, base.len() - 1] {
                let eps = 1e-5;
                let at = |delta: f64| {
                    let mut v = base.clone();
                    v[i] += delta;
                    var.set(&Tensor::from_vec(v, var.shape(), &Device::Cpu).unwrap())
                        .unwrap();
                    objective(&model, &mut SplitMix64::new(0))
                        .to_scalar::<f64>()
                        .unwrap()
                };
                let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
                at(0.0);
                let err = (numeric - g[i]).abs();
                assert!(
                    err <= 1e-6 + 1e-4 * numeric.abs(),
                    "{variant} {name}[{i}]: autograd {} vs numeric {numeric}",
                    g[i]
                );
                checked += 1;
            }
        }
        assert!(checked >= 27);
    }
}

#[test]
fn a_few_steps_on_a_fixed_batch_lower_the_loss() {
    let config = small_config(Variant::Mtft).with_hidden(16);
    let data = straight_scenes(&config, 16, 1);
    let mut opts = options(5);
    opts.rotate = false;
    opts.hide_hi = 0.0;
    opts.batch_size = 16;
    opts.learning_rate = 1e-2;
    let mut trainer = Trainer::new(&config, opts).unwrap();
    let before = trainer.evaluate(&data, 0).unwrap();
    for _ in 0..25 {
        trainer.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    }
    let after = trainer.evaluate(&data, 0).unwrap();
    assert!(after.loss < 0.7 * before.loss, "{before:?} -> {after:?}");
    assert!(after.ade < before.ade);
}

#[test]
fn a_heading_aligned_model_learns_straight_driving_in_any_direction() {
    // Straight scenes turned by random angles: an aligned model sees them all heading
    // along +x, so a few steps suffice. Also checks the forget-gate bias at start.
    let config = small_config(Variant::Mtft)
        .with_hidden(16)
        .with_align_heading(true);
    let mut data = straight_scenes(&config, 16, 2);
    let mut rng = SplitMix64::new(9);
    let (l, t) = (config.history_len, config.future_len);
    let mut row = 0;
    for (s, &size) in data.scene_sizes.clone().iter().enumerate() {
        let a = rng.next_unit() * std::f64::consts::TAU;
        let turned = |p: &mut [f32]| {
            let (x, y) = (p[0], p[1]);
            p[0] = (a.cos() as f32) * x - (a.sin() as f32) * y;
            p[1] = (a.sin() as f32) * x + (a.cos() as f32) * y;
        };
        data.history[row * l * 2..(row + size) * l * 2]
            .chunks_exact_mut(2)
            .for_each(turned);
        data.future.as_mut().unwrap()[s * t * 2..(s + 1) * t * 2]
            .chunks_exact_mut(2)
            .for_each(turned);
        row += size;
    }
    let mut opts = options(6);
    opts.hide_hi = 0.0;
    opts.batch_size = 16;
    opts.learning_rate = 1e-2;
    opts.forget_bias = 2.0;
    let mut trainer = Trainer::new(&config, opts).unwrap();
    let plain = Trainer::new(
        &config,
        TrainOptions {
            forget_bias: 0.0,
            ..trainer.options.clone()
        },
    )
    .unwrap();
    let bias = |tr: &Trainer| tr.tensors()["dec_LT.bias_ih"].to_vec1::<f32>().unwrap();
    let (shifted, base) = (bias(&trainer), bias(&plain));
    for (i, (a, b)) in shifted.iter().zip(&base).enumerate() {
        let want = if (16..32).contains(&i) { 2.0 } else { 0.0 };
        assert!((a - b - want).abs() < 1e-6, "row {i}: {a} vs {b}");
    }
    let before = trainer.evaluate(&data, 0).unwrap();
    for _ in 0..25 {
        trainer.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    }
    let after = trainer.evaluate(&data, 0).unwrap();
    assert!(after.loss < 0.5 * before.loss, "{before:?} -> {after:?}");
}

#[test]
fn the_cpu_budget_options_change_the_start_and_the_steps_as_documented() {
    let config = small_config(Variant::Mtft).with_hidden(16);
    let data = straight_scenes(&config, 8, 4);
    let plain = Trainer::new(&config, options(8)).unwrap();
    let mut opts = options(8);
    opts.embed_init_scale = 0.05;
    opts.zero_init_output = true;
    let trainer = Trainer::new(&config, opts).unwrap();
    let get = |t: &Trainer, k: &str| {
        t.tensors()[k]
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    for (a, b) in get(&trainer, "enc_l1.weight")
        .iter()
        .zip(get(&plain, "enc_l1.weight"))
    {
        assert!((a - 0.05 * b).abs() < 1e-7);
    }
    assert!(get(&trainer, "dec_l3.weight").iter().all(|&w| w == 0.0));
    assert_eq!(get(&trainer, "enc_l2.weight"), get(&plain, "enc_l2.weight"));
    // Adam's first step moves every weight with a gradient by exactly the learning rate;
    // with lr_fan_in a matrix of more than D inputs moves by lr * D / inputs. (Not
    // combined with zero_init_output here: its first step moves dec_l3 alone.)
    // The readout's own multiple comes on top.
    let mut opts = options(8);
    opts.lr_fan_in = true;
    opts.readout_lr_scale = 20.0;
    opts.batch_size = 8;
    let mut trainer = Trainer::new(&config, opts).unwrap();
    // Copies: the trainer's tensors are its variables, which a step updates in place.
    let before: std::collections::HashMap<String, candle_core::Tensor> = trainer
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.copy().unwrap()))
        .collect();
    trainer.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    let moved = |k: &str| {
        (&trainer.tensors()[k] - &before[k])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    };
    let lr = trainer.options.learning_rate as f32;
    let inputs = before["enc_l3.weight"].dim(1).unwrap();
    assert!(inputs > 16);
    assert!(
        (moved("enc_l3.weight") - lr * 16.0 / inputs as f32).abs() < 1e-3 * lr,
        "{}",
        moved("enc_l3.weight")
    );
    assert!((moved("TempEL.enc_self_attn.W_Q.weight") - lr).abs() < 1e-3 * lr);
    for readout in ["dec_l3.weight", "dec_l3.bias"] {
        assert!(
            (moved(readout) - 20.0 * lr).abs() < 2e-2 * lr,
            "{readout}: {}",
            moved(readout)
        );
    }
    assert!((moved("dec_l2.weight") - lr).abs() < 1e-3 * lr);
}

#[test]
fn resuming_gives_the_same_weights_as_an_uninterrupted_run() {
    let config = small_config(Variant::Mtft);
    let data = straight_scenes(&config, 20, 2);
    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state.safetensors");

    // Epochs of 7 of the 20 scenes: the resumed run must continue the same pass, with
    // the hiding pattern and origin it started with.
    let opts = TrainOptions {
        epoch_scenes: Some(7),
        hide_pattern: mtft_core::data::masking::HidePattern::Mix,
        origin: mtft_core::data::origin::Origin::LastObserved,
        ..options(1)
    };
    let mut straight = Trainer::new(&config, opts.clone()).unwrap();
    for _ in 0..3 {
        straight.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    }
    let mut first = Trainer::new(&config, opts).unwrap();
    first.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    first.save_state(&state).unwrap();
    let mut resumed = Trainer::resume(&state, None).unwrap();
    assert_eq!(resumed.epoch, 1);
    assert_eq!(resumed.options, first.options);
    for _ in 0..2 {
        resumed.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    }
    let (a, b) = (straight.tensors(), resumed.tensors());
    for (name, t) in &a {
        let d = (t - &b[name])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(d, 0.0, "{name}");
    }
    // Another seed is another run.
    let mut other = Trainer::new(&config, options(2)).unwrap();
    other.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    let d = (&other.tensors()["enc_l3.weight"] - &a["enc_l3.weight"])
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    assert!(d.to_scalar::<f32>().unwrap() > 0.0);
}

#[test]
fn a_saved_model_records_its_training_and_predicts_like_the_trainer() {
    let config = small_config(Variant::Mtft);
    let data = straight_scenes(&config, 6, 3);
    let mut trainer = Trainer::new(&config, options(4)).unwrap();
    trainer.train_epoch(&data, &mut |_, _, _| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.safetensors");
    trainer.save_model(&p, mtft_core::Storage::F32).unwrap();
    let loaded = Mtft::load(&p, &Default::default()).unwrap();
    let a = loaded
        .predict(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    let b = trainer
        .model()
        .predict(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    // Not bit for bit: a loaded model multiplies by a stored W^T, the trainer by a view
    // of its W (nn::Linear), and the two sum in different orders.
    let worst = common::max_abs_diff(&a, &b);
    assert!(worst < 1e-5, "{worst}");
}

#[test]
fn the_displacement_loss_is_the_mean_distance_over_the_known_steps() {
    // The Euclidean loss: sqrt(dx^2 + dy^2 + 1e-6) a step, averaged over the steps of a
    // complete future, and over the known steps only of an incomplete one (the test
    // below does the same for the L1 loss).
    let config = small_config(Variant::Mtft);
    let t = config.future_len;
    let mut data = straight_scenes(&config, 2, 3);
    let mut opts = options(1);
    opts.loss = Loss::Displacement;
    let predicted = Trainer::new(&config, opts.clone())
        .unwrap()
        .model()
        .predict(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    let future = data.future.clone().unwrap();
    let distance = |i: usize| {
        let dx = f64::from(predicted[2 * i] - future[2 * i]);
        let dy = f64::from(predicted[2 * i + 1] - future[2 * i + 1]);
        (dx * dx + dy * dy + 1e-6).sqrt()
    };
    let complete = (0..2 * t).map(distance).sum::<f64>() / (2 * t) as f64;
    let (value, _) = Trainer::new(&config, opts.clone())
        .unwrap()
        .gradients(&data)
        .unwrap();
    assert!((value - complete).abs() < 1e-5 * complete, "{value} vs {complete}");

    let mut known = vec![1u8; 2 * t];
    known[t + 2..].fill(0);
    let f = data.future.as_mut().unwrap();
    for (i, &k) in known.iter().enumerate() {
        if k == 0 {
            f[2 * i] = f32::NAN;
            f[2 * i + 1] = f32::NAN;
        }
    }
    data.future_observed = Some(known.clone());
    let want = (0..2 * t).filter(|&i| known[i] == 1).map(distance).sum::<f64>() / (t + 2) as f64;
    let (value, grads) = Trainer::new(&config, opts).unwrap().gradients(&data).unwrap();
    assert!((value - want).abs() < 1e-5 * want, "loss {value}, want {want}");
    assert!((want - complete).abs() > 1e-3 * complete, "the masked steps count");
    assert!(grads.values().flatten().all(|g| g.is_finite()));
}

#[test]
fn the_loss_counts_only_the_known_future_steps() {
    // Scene 0 has its whole future, scene 1 only its first two steps: the loss is the
    // mean over the known steps (and the final-step term over scene 0 alone), whatever
    // the unknown steps hold.
    let config = small_config(Variant::Mtft);
    let t = config.future_len;
    let mut data = straight_scenes(&config, 2, 3);
    let mut known = vec![1u8; 2 * t];
    known[t + 2..].fill(0);
    data.future_observed = Some(known.clone());
    let mut opts = options(1);
    opts.loss = Loss::L1Final;
    let predicted = Trainer::new(&config, opts.clone())
        .unwrap()
        .model()
        .predict(&data.history, &data.observed, &data.scene_sizes)
        .unwrap();
    let future = data.future.clone().unwrap();
    let (mut sum, mut steps) = (0.0f64, 0.0f64);
    for (i, &k) in known.iter().enumerate() {
        if k == 1 {
            sum += f64::from((predicted[2 * i] - future[2 * i]).abs())
                + f64::from((predicted[2 * i + 1] - future[2 * i + 1]).abs());
            steps += 1.0;
        }
    }
    let last = 2 * (t - 1);
    let final_term = f64::from((predicted[last] - future[last]).abs())
        + f64::from((predicted[last + 1] - future[last + 1]).abs());
    let want = sum / (2.0 * steps) + final_term / 2.0;
    let mut got = Vec::new();
    for garbage in [f32::NAN, 1e6] {
        let mut d = data.clone();
        let f = d.future.as_mut().unwrap();
        for (i, &k) in known.iter().enumerate() {
            if k == 0 {
                f[2 * i] = garbage;
                f[2 * i + 1] = garbage;
            }
        }
        let (value, grads) = Trainer::new(&config, opts.clone())
            .unwrap()
            .gradients(&d)
            .unwrap();
        assert!(
            (value - want).abs() < 1e-5 * want,
            "garbage {garbage}: loss {value}, want {want}"
        );
        assert!(grads.values().flatten().all(|g| g.is_finite()));
        got.push((value, grads));
    }
    assert_eq!(got[0], got[1], "unknown steps must not reach the gradients");
}

#[test]
fn scenes_with_no_known_future_step_are_left_out_of_training() {
    let config = small_config(Variant::Mtft);
    let t = config.future_len;
    let mut data = straight_scenes(&config, 3, 4);
    let mut known = vec![1u8; 3 * t];
    known[t..2 * t].fill(0);
    known[2 * t + 1] = 0;
    data.future_observed = Some(known);
    data.metadata
        .insert(mtft_core::batch::PRESET_KEY.into(), "argoverse".into());
    let (kept, dropped) = mtft_core::train::with_known_future(&data);
    assert_eq!((kept.num_scenes(), dropped), (2, 1));
    assert_eq!(kept.scene_sizes, [data.scene_sizes[0], data.scene_sizes[2]]);
    let mask = kept.future_observed.as_ref().unwrap();
    assert_eq!(mask[t + 1], 0, "scene 2's own mask follows it");
    assert_eq!(kept.preset().unwrap().unwrap(), Preset::Argoverse);
}

/// Training's encoder runs on plain buffers (`mtft_core::backprop`), the rest on the candle
/// graph; at the presets' full size its gradients are the all-candle graph's, for every
/// variant, with rows where a head sees no observed key (a track seen only at its last step).
#[test]
fn the_encoders_buffer_path_gives_the_candle_graphs_gradients() {
    for variant in [Variant::Mtft, Variant::MTf, Variant::VTf] {
        let mut config = Config::preset(Preset::Argoverse).with_variant(variant);
        config.dropout = 0.0;
        let mut data = straight_scenes(&config, 4, 21);
        let l = config.history_len;
        // The first neighbour (or the last target) seen at its last step only.
        let row = if data.scene_sizes[0] > 1 { 1 } else { 0 };
        for j in 0..l - 1 {
            data.observed[row * l + j] = 0;
        }
        let init = weights::init(&config, 5).unwrap();
        let vars: HashMap<String, Var> = init
            .iter()
            .map(|(k, t)| (k.clone(), Var::from_tensor(t).unwrap()))
            .collect();
        let model = model_on(&vars, &config, DType::F32);
        let inputs = model
            .inputs(&data.history, &data.observed, &data.scene_sizes)
            .unwrap();
        let future = Tensor::from_vec(
            data.future.clone().unwrap(),
            (data.scene_sizes.len(), config.future_len, 2),
            &Device::Cpu,
        )
        .unwrap();
        let out = model
            .forward(&inputs, &mut Mode::Train(&mut SplitMix64::new(0)))
            .unwrap();
        let want_loss = loss(Loss::L1Final, &out.prediction, &future).unwrap();
        let store = want_loss.backward().unwrap();

        let mut opts = options(0);
        opts.loss = Loss::L1Final;
        let mut trainer = Trainer::from_tensors(&config, opts, init).unwrap();
        let (got_loss, grads) = trainer.gradients(&data).unwrap();
        let want_loss = f64::from(want_loss.to_scalar::<f32>().unwrap());
        assert!(
            (got_loss - want_loss).abs() <= 1e-5 * want_loss,
            "{variant}: loss {got_loss} vs {want_loss}"
        );
        let largest = vars
            .values()
            .filter_map(|v| store.get(v.as_tensor()))
            .map(|g| {
                g.abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            })
            .fold(0.0f32, f32::max);
        let largest = f64::from(largest);
        let mut compared = 0;
        for (name, var) in &vars {
            let Some(want) = store.get(var.as_tensor()) else {
                assert!(
                    !grads.contains_key(name),
                    "{variant} {name}: unexpected gradient"
                );
                continue;
            };
            let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let got = grads
                .get(name)
                .unwrap_or_else(|| panic!("{variant} {name}: no gradient"));
            let norm = |v: &mut dyn Iterator<Item = f32>| {
                v.map(|x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt()
            };
            let diff = norm(&mut got.iter().zip(&want).map(|(a, b)| a - b));
            let size = norm(&mut want.iter().copied());
            // The key biases' gradients are 0 in exact arithmetic (a softmax ignores a
            // common shift): rounding noise on both sides.
            let shift_free =
                name == "TempEL.enc_self_attn.W_K.bias" || name == "GlobalSocial.W_K.bias";
            let allowed = if shift_free {
                1e-6 * largest
            } else {
                1e-4 * size
            };
            assert!(
                diff <= allowed,
                "{variant} {name}: difference {diff:e}, gradient size {size:e}"
            );
            compared += 1;
        }
        assert!(compared >= 30, "{variant}: {compared} tensors compared");
        // A step at learning rate 0 keeps the weights; the next gradients, written into
        // the buffers that step handed back, are the same.
        trainer.step(&data, 0.0).unwrap();
        let (_, again) = trainer.gradients(&data).unwrap();
        assert_eq!(again.len(), grads.len());
        for (name, g) in &grads {
            assert!(
                again[name] == *g,
                "{variant} {name}: changed after a step at rate 0"
            );
        }
    }
}

/// The candle model on the weights `vars` (so that their gradients can be read).
fn model_on(vars: &HashMap<String, Var>, config: &Config, dtype: DType) -> Mtft {
    let tensors = vars
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    Mtft::new(
        VarBuilder::from_tensors(tensors, dtype, &Device::Cpu),
        config,
    )
    .unwrap()
}
