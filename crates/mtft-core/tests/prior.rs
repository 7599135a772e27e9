//! The physics prior (`Config::prior`): the network's output is a residual added to a
//! baseline's path of each target, on both engines and in the heading-aligned frame.

mod common;

use common::*;
use mtft_core::baselines::BaselineKind;
use mtft_core::model::nn::Mode;
use mtft_core::rng::SplitMix64;
use mtft_core::{Batch, Config, Preset};

/// Scenes of vehicles at their own speed and heading, some steps missing (the last step
/// of one target too, so the prior extrapolates across a gap).
fn scenes(config: &Config, sizes: &[usize], seed: u64) -> Batch {
    let l = config.history_len;
    let mut rng = SplitMix64::new(seed);
    let mut b = Batch {
        history_len: l,
        scene_sizes: sizes.to_vec(),
        ..Batch::default()
    };
    for row in 0..sizes.iter().sum::<usize>() {
        let (vx, vy) = (rng.next_unit() * 3.0 - 1.0, rng.next_unit() * 3.0 - 1.5);
        let (ax, ay) = (rng.next_unit() * 0.2 - 0.1, rng.next_unit() * 0.2 - 0.1);
        for j in 0..l {
            let k = j as f64 - (l - 1) as f64;
            b.history
                .extend([(vx * k + ax * k * k) as f32, (vy * k + ay * k * k) as f32]);
            b.observed.push(u8::from(
                rng.next_unit() > 0.25 && !(row == 0 && j == l - 1),
            ));
        }
    }
    b
}

fn with_prior(config: &Config, prior: BaselineKind) -> Config {
    config.clone().with_prior(Some(prior))
}

#[test]
fn the_prior_path_is_added_to_the_networks_output() {
    let plain = Config::preset(Preset::Argoverse);
    let data = scenes(&plain, &[3, 1, 5, 2], 9);
    for (kind, aligned) in [
        (BaselineKind::KfCv, false),
        (BaselineKind::KfCa, false),
        (BaselineKind::Cv, true),
        (BaselineKind::KfCv, true),
    ] {
        let base = plain.clone().with_align_heading(aligned);
        let config = with_prior(&base, kind);
        let residual = fixture_model(&base, 5)
            .predict(&data.history, &data.observed, &data.scene_sizes)
            .unwrap();
        let model = fixture_model(&config, 5);
        assert!(model.plan().is_some(), "the fast engine runs");
        let got = model
            .predict(&data.history, &data.observed, &data.scene_sizes)
            .unwrap();
        let path = kind
            .build()
            .predict_targets(&data, 10.0, config.future_len)
            .unwrap();
        let want: Vec<f32> = residual.iter().zip(&path).map(|(r, p)| r + p).collect();
        let worst = max_abs_diff(&got, &want);
        assert!(worst < 1e-3, "{kind} aligned {aligned}: off by {worst} m");
        // The candle graph (training's path) adds the same prior.
        if !aligned {
            let inputs = model
                .inputs(&data.history, &data.observed, &data.scene_sizes)
                .unwrap();
            let graph = model
                .forward(&inputs, &mut Mode::Eval)
                .unwrap()
                .prediction
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let worst = max_abs_diff(&graph, &want);
            assert!(worst < 1e-3, "{kind}, candle: off by {worst} m");
        }
    }
}

#[test]
fn the_prior_is_part_of_the_config_and_absent_from_the_releases() {
    let released = Config::preset(Preset::Argoverse);
    let json = serde_json::to_value(&released).unwrap();
    assert!(json.get("prior").is_none(), "{json}");
    let ours = with_prior(&released, BaselineKind::KfCv);
    let json = serde_json::to_string(&ours).unwrap();
    assert!(json.contains(r#""prior":"kf-cv""#), "{json}");
    let back: Config = serde_json::from_str(&json).unwrap();
    assert_eq!(back, ours);
    let old: Config = serde_json::from_value(serde_json::to_value(&released).unwrap()).unwrap();
    assert_eq!(old.prior, None);
}
