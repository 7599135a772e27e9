//! Training's gradients and Adam steps against PyTorch autograd and torch.optim.Adam
//! (fixtures/training/make_gradients.py wrote the expected values; no torch needed here).
//! Dropout is off on both sides (the fixture's config has dropout 0): masks drawn by two
//! generators could not match.

mod common;

use std::collections::HashMap;

use mtft_core::train::{Loss, TrainOptions, Trainer};
use mtft_core::{Batch, Config};
use safetensors::{Dtype, SafeTensors};

struct Fixture {
    bytes: Vec<u8>,
}

impl Fixture {
    fn read() -> Self {
        let path = common::fixtures().join("training/gradients.safetensors");
        Fixture {
            bytes: std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display())),
        }
    }

    fn file(&self) -> SafeTensors<'_> {
        SafeTensors::deserialize(&self.bytes).unwrap()
    }

    fn meta(&self, key: &str) -> String {
        let (_, meta) = SafeTensors::read_metadata(&self.bytes).unwrap();
        meta.metadata().as_ref().unwrap()[key].clone()
    }

    fn f32s(&self, name: &str) -> Vec<f32> {
        let file = self.file();
        let t = file.tensor(name).unwrap_or_else(|_| panic!("{name}"));
        assert_eq!(t.dtype(), Dtype::F32, "{name}");
        t.data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect()
    }

    /// Every tensor under `prefix`, by the rest of its name.
    fn group(&self, prefix: &str) -> HashMap<String, Vec<f32>> {
        let names: Vec<String> = self
            .file()
            .names()
            .into_iter()
            .filter(|n| n.starts_with(prefix))
            .map(String::from)
            .collect();
        names
            .into_iter()
            .map(|n| (n[prefix.len()..].to_string(), self.f32s(&n)))
            .collect()
    }

    fn case(&self, case: &str) -> (Config, TrainOptions, Batch) {
        let config: Config = serde_json::from_str(&self.meta(&format!("{case}.config"))).unwrap();
        let mut options = TrainOptions::released(&config);
        options.loss = match self.meta(&format!("{case}.loss")).as_str() {
            "mse" => Loss::Mse,
            "l1-final" => Loss::L1Final,
            other => panic!("loss {other}"),
        };
        let file = self.file();
        let observed = file
            .tensor(&format!("{case}/observed"))
            .unwrap()
            .data()
            .to_vec();
        let scene_sizes = file
            .tensor(&format!("{case}/scene_sizes"))
            .unwrap()
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()) as usize)
            .collect();
        let batch = Batch {
            history_len: config.history_len,
            future_len: config.future_len,
            history: self.f32s(&format!("{case}/history")),
            observed,
            scene_sizes,
            future: Some(self.f32s(&format!("{case}/future"))),
            ..Batch::default()
        };
        (config, options, batch)
    }

    fn trainer(&self, config: &Config, options: &TrainOptions) -> Trainer {
        let seed: u64 = self.meta("weight_seed").parse().unwrap();
        Trainer::from_tensors(
            config,
            options.clone(),
            common::fixture_weights(config, seed),
        )
        .unwrap()
    }

    fn learning_rate(&self) -> f64 {
        self.meta("learning_rate").parse().unwrap()
    }

    fn cases(&self) -> Vec<String> {
        self.meta("cases").split(',').map(String::from).collect()
    }
}

fn norm(v: impl Iterator<Item = f64>) -> f64 {
    v.map(|x| x * x).sum::<f64>().sqrt()
}

/// The weights of a trainer by name.
fn weights(trainer: &Trainer) -> HashMap<String, Vec<f32>> {
    trainer
        .tensors()
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

fn assert_weights(got: &HashMap<String, Vec<f32>>, want: &HashMap<String, Vec<f32>>, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: tensors");
    for (name, w) in want {
        let g = &got[name];
        let worst = g
            .iter()
            .zip(w)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(worst <= 1e-6, "{what} {name}: weights differ by {worst:e}");
    }
}

#[test]
fn loss_and_every_gradient_match_pytorch_autograd() {
    let fx = Fixture::read();
    for case in fx.cases() {
        let (config, options, batch) = fx.case(&case);
        let mut trainer = fx.trainer(&config, &options);
        let (loss, grads) = trainer.gradients(&batch).unwrap();
        let want_loss = f64::from(fx.f32s(&format!("{case}/loss"))[0]);
        assert!(
            (loss - want_loss).abs() <= 1e-5 * want_loss.abs(),
            "{case}: loss {loss} vs {want_loss}"
        );
        let want = fx.group(&format!("{case}/grad/"));
        // Every weight but the unused enc_l5 (weight and bias) gets a gradient, on both sides.
        assert_eq!(want.len(), config.tensor_shapes().len() - 2, "{case}");
        let mut names: Vec<_> = grads.keys().collect();
        names.sort();
        let mut want_names: Vec<_> = want.keys().collect();
        want_names.sort();
        assert_eq!(names, want_names, "{case}: tensors with a gradient");
        let mut worst = 0.0f64;
        let scale = want
            .values()
            .flat_map(|g| g.iter())
            .fold(0.0f32, |m, v| m.max(v.abs()));
        for (name, w) in &want {
            let g = &grads[name];
            let diff = norm(g.iter().zip(w).map(|(a, b)| f64::from(a - b)));
            let size = norm(w.iter().map(|&v| f64::from(v)));
            // Relative to the tensor's own size; a gradient that is 0 in exact arithmetic
            // (the key biases: a softmax ignores a shift of all its scores) is rounding
            // noise on both sides, compared with the largest gradient.
            if size > 1e-9 * f64::from(scale) {
                worst = worst.max(diff / size);
                assert!(
                    diff <= 1e-4 * size,
                    "{case} {name}: relative error {:e}",
                    diff / size
                );
            } else {
                assert!(
                    diff <= 1e-9 * f64::from(scale),
                    "{case} {name}: {diff:e} where 0 is expected"
                );
            }
        }
        println!("{case}: largest relative error of a gradient {worst:.1e}");
    }
}

#[test]
fn adam_steps_match_torch_optim_adam() {
    let fx = Fixture::read();
    let lr = fx.learning_rate();
    for case in fx.cases() {
        let (config, options, _) = fx.case(&case);
        let mut trainer = fx.trainer(&config, &options);
        let before = weights(&trainer);
        for step in ["1", "2"] {
            let grads = fx.group(&format!(
                "{case}/grad{}/",
                if step == "1" { "" } else { "2" }
            ));
            trainer.apply_gradients(&grads, lr).unwrap();
            assert_weights(
                &weights(&trainer),
                &fx.group(&format!("{case}/adam{step}/")),
                &format!("{case} step {step}"),
            );
        }
        // A weight with no gradient (enc_l5) is left alone.
        assert_eq!(weights(&trainer)["enc_l5.weight"], before["enc_l5.weight"]);
    }
}

#[test]
fn one_training_step_gives_torchs_weights() {
    let fx = Fixture::read();
    for case in fx.cases() {
        let (config, options, batch) = fx.case(&case);
        let mut trainer = fx.trainer(&config, &options);
        trainer.step(&batch, fx.learning_rate()).unwrap();
        assert_weights(
            &weights(&trainer),
            &fx.group(&format!("{case}/adam1/")),
            &case,
        );
    }
}
