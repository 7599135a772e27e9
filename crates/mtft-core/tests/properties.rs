//! Properties of the forward pass that hold for any weights (here the fixture rule at
//! full size, argoverse and highd shapes).

mod common;

use common::*;
use mtft_core::rng::SplitMix64;
use mtft_core::{Config, Mtft, Preset, Variant};

struct Scenes {
    history: Vec<f32>,
    observed: Vec<u8>,
    sizes: Vec<usize>,
}

/// Random scenes: positions within +-40 m, each step missing with probability `p_miss`.
fn random_scenes(rng: &mut SplitMix64, l: usize, sizes: &[usize], p_miss: f64) -> Scenes {
    let n: usize = sizes.iter().sum();
    let history = (0..n * l * 2)
        .map(|_| (rng.next_unit() * 80.0 - 40.0) as f32)
        .collect();
    let observed = (0..n * l)
        .map(|_| u8::from(rng.next_unit() >= p_miss))
        .collect();
    Scenes {
        history,
        observed,
        sizes: sizes.to_vec(),
    }
}

fn predict(model: &Mtft, s: &Scenes) -> Vec<f32> {
    model.predict(&s.history, &s.observed, &s.sizes).unwrap()
}

/// Candle's forward pass over the whole batch at once (no chunks, no plan).
fn whole_forward(model: &Mtft, s: &Scenes) -> Vec<f32> {
    let inputs = model.inputs(&s.history, &s.observed, &s.sizes).unwrap();
    model
        .forward(&inputs, &mut mtft_core::model::nn::Mode::Eval)
        .unwrap()
        .prediction
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

fn models() -> Vec<Mtft> {
    vec![
        fixture_model(&Config::preset(Preset::Argoverse), 11),
        fixture_model(
            &Config::preset(Preset::Highd).with_variant(Variant::MTf),
            12,
        ),
        fixture_model(
            &Config::preset(Preset::Highd).with_variant(Variant::VTf),
            13,
        ),
    ]
}

#[test]
fn values_at_missing_positions_do_not_change_the_prediction() {
    let mut rng = SplitMix64::new(1);
    for model in models() {
        let l = model.config().history_len;
        let s = random_scenes(&mut rng, l, &[4, 1, 7], 0.4);
        let base = predict(&model, &s);
        let mut garbage = Scenes {
            history: s.history.clone(),
            ..s
        };
        for (i, &o) in garbage.observed.iter().enumerate() {
            if o == 0 {
                let v = [f32::NAN, f32::INFINITY, 1e30, -5.0][i % 4];
                garbage.history[2 * i] = v;
                garbage.history[2 * i + 1] = -v;
            }
        }
        assert_eq!(predict(&model, &garbage), base);
    }
}

#[test]
fn reordering_neighbours_does_not_change_the_prediction() {
    let mut rng = SplitMix64::new(2);
    for model in models() {
        let l = model.config().history_len;
        let s = random_scenes(&mut rng, l, &[6, 3], 0.3);
        let base = predict(&model, &s);
        // Reverse the neighbours (rows 1..6) of scene 0, keep the target first.
        let order: Vec<usize> = [0, 5, 4, 3, 2, 1, 6, 7, 8].into();
        let permuted = Scenes {
            history: order
                .iter()
                .flat_map(|&r| s.history[r * l * 2..(r + 1) * l * 2].to_vec())
                .collect(),
            observed: order
                .iter()
                .flat_map(|&r| s.observed[r * l..(r + 1) * l].to_vec())
                .collect(),
            sizes: s.sizes.clone(),
        };
        let got = predict(&model, &permuted);
        assert!(
            max_abs_diff(&got, &base) < 1e-6,
            "{}",
            max_abs_diff(&got, &base)
        );
        // The target's row does matter: moving a neighbour first changes the prediction.
        let swapped: Vec<usize> = [1, 0, 2, 3, 4, 5, 6, 7, 8].into();
        let other = Scenes {
            history: swapped
                .iter()
                .flat_map(|&r| s.history[r * l * 2..(r + 1) * l * 2].to_vec())
                .collect(),
            observed: swapped
                .iter()
                .flat_map(|&r| s.observed[r * l..(r + 1) * l].to_vec())
                .collect(),
            sizes: s.sizes.clone(),
        };
        assert!(max_abs_diff(&predict(&model, &other), &base) > 1e-4);
    }
}

#[test]
fn a_scene_predicts_the_same_alone_and_inside_a_batch() {
    let mut rng = SplitMix64::new(3);
    for model in models() {
        let (l, t) = (model.config().history_len, model.config().future_len);
        let s = random_scenes(&mut rng, l, &[3, 9, 1, 5], 0.5);
        let batch = predict(&model, &s);
        let mut row = 0;
        for (b, &size) in s.sizes.iter().enumerate() {
            let alone = Scenes {
                history: s.history[row * l * 2..(row + size) * l * 2].to_vec(),
                observed: s.observed[row * l..(row + size) * l].to_vec(),
                sizes: vec![size],
            };
            let got = predict(&model, &alone);
            let want = &batch[b * t * 2..(b + 1) * t * 2];
            assert!(
                max_abs_diff(&got, want) < 1e-6,
                "scene {b}: {}",
                max_abs_diff(&got, want)
            );
            row += size;
        }
    }
}

#[test]
fn no_nan_or_infinity_for_any_missing_pattern() {
    let mut rng = SplitMix64::new(4);
    for model in models() {
        let l = model.config().history_len;
        for p_miss in [0.0, 0.3, 0.6, 0.9, 1.0] {
            let mut s = random_scenes(&mut rng, l, &[1, 2, 8], p_miss);
            // Structured patterns in scene 2: one step only, every other step, last step missing.
            for (k, row) in s.observed[3 * l..].chunks_exact_mut(l).enumerate() {
                for (j, o) in row.iter_mut().enumerate() {
                    *o = match k % 4 {
                        0 => u8::from(j == 0),
                        1 => u8::from(j % 2 == 0),
                        2 => u8::from(j + 1 != l),
                        _ => *o,
                    };
                }
            }
            let p = predict(&model, &s);
            assert!(p.iter().all(|v| v.is_finite()), "p_miss {p_miss}: {p:?}");
        }
    }
}

#[test]
fn observed_non_finite_values_are_an_error_naming_the_place() {
    let model = fixture_model(&Config::preset(Preset::Argoverse).with_hidden(16), 5);
    let mut s = random_scenes(&mut SplitMix64::new(5), 20, &[2], 0.0);
    s.history[2 * (20 + 7)] = f32::NAN;
    let e = model
        .predict(&s.history, &s.observed, &s.sizes)
        .unwrap_err()
        .to_string();
    assert!(e.contains("history[1, 7]"), "{e}");
    let e = model
        .predict(&s.history[..10], &s.observed, &s.sizes)
        .unwrap_err()
        .to_string();
    assert!(e.contains("expects history [N, 20, 2]"), "{e}");
}

#[test]
fn predict_in_chunks_equals_one_forward_pass_over_the_batch() {
    let model = fixture_model(&Config::preset(Preset::Argoverse).with_hidden(16), 6);
    let sizes: Vec<usize> = (0..90).map(|i| 1 + i % 12).collect(); // 585 rows, several chunks
    assert!(sizes.iter().sum::<usize>() > mtft_core::PREDICT_CHUNK_ROWS);
    let s = random_scenes(&mut SplitMix64::new(6), 20, &sizes, 0.3);
    let chunked = predict(&model, &s);
    let whole = whole_forward(&model, &s);
    assert!(
        max_abs_diff(&chunked, &whole) < 1e-6,
        "{}",
        max_abs_diff(&chunked, &whole)
    );
}

/// One scene of more vehicles than the inference plan encodes at once (it runs the
/// encoder piece by piece, so that memory grows with a piece, not with the scene): the
/// same prediction as candle's forward pass over the whole scene.
#[test]
fn a_scene_of_a_thousand_vehicles_equals_one_forward_pass() {
    let model = fixture_model(&Config::preset(Preset::Argoverse).with_hidden(16), 7);
    assert!(model.plan().is_some());
    let s = random_scenes(&mut SplitMix64::new(7), 20, &[1000, 3], 0.3);
    let pieces = predict(&model, &s);
    let whole = whole_forward(&model, &s);
    assert!(
        max_abs_diff(&pieces, &whole) < 1e-5,
        "{}",
        max_abs_diff(&pieces, &whole)
    );
}

fn rotated(points: &[f32], angle: f64) -> Vec<f32> {
    let (sin, cos) = (angle.sin() as f32, angle.cos() as f32);
    points
        .chunks_exact(2)
        .flat_map(|p| [cos * p[0] - sin * p[1], sin * p[0] + cos * p[1]])
        .collect()
}

#[test]
fn a_heading_aligned_model_turns_its_predictions_with_the_scene() {
    // `align_heading` makes the prediction equivariant: turn a scene, and the prediction
    // turns with it. Without it the model sees absolute directions, so it does not.
    let mut rng = SplitMix64::new(7);
    let aligned = fixture_model(
        &Config::preset(Preset::Argoverse).with_align_heading(true),
        11,
    );
    let plain = fixture_model(&Config::preset(Preset::Argoverse), 11);
    let l = aligned.config().history_len;
    let s = random_scenes(&mut rng, l, &[3, 5, 1], 0.3);
    let base = predict(&aligned, &s);
    for angle in [0.7, 2.0, -2.9] {
        let turned = Scenes {
            history: rotated(&s.history, angle),
            observed: s.observed.clone(),
            sizes: s.sizes.clone(),
        };
        let want = rotated(&base, angle);
        let got = predict(&aligned, &turned);
        let worst = max_abs_diff(&got, &want);
        assert!(worst < 1e-3, "angle {angle}: off by {worst} m");
        let plain_got = predict(&plain, &turned);
        let plain_want = rotated(&predict(&plain, &s), angle);
        let plain_worst = max_abs_diff(&plain_got, &plain_want);
        assert!(
            plain_worst > 1e-2,
            "the plain model should see the turn (off by {plain_worst})"
        );
    }
}

fn shifted(points: &[f32], by: [f32; 2]) -> Vec<f32> {
    points
        .chunks_exact(2)
        .flat_map(|p| [p[0] + by[0], p[1] + by[1]])
        .collect()
}

fn mirrored(points: &[f32]) -> Vec<f32> {
    points.chunks_exact(2).flat_map(|p| [p[0], -p[1]]).collect()
}

#[test]
fn a_recentring_model_moves_its_predictions_with_the_scene() {
    // `recentre` makes the prediction move with the scene: shift a scene, and the
    // prediction shifts by as much. Without it the network sees absolute positions.
    let mut rng = SplitMix64::new(8);
    let base_config = Config::preset(Preset::Argoverse)
        .with_align_heading(true)
        .with_prior(Some(mtft_core::baselines::BaselineKind::KfCa));
    let recentring = fixture_model(&base_config.clone().with_recentre(true), 11);
    let plain = fixture_model(&base_config, 11);
    let l = recentring.config().history_len;
    let s = random_scenes(&mut rng, l, &[3, 5, 1], 0.3);
    let base = predict(&recentring, &s);
    for by in [[12.5, -3.0], [-40.0, 75.0]] {
        let moved = Scenes {
            history: shifted(&s.history, by),
            observed: s.observed.clone(),
            sizes: s.sizes.clone(),
        };
        let worst = max_abs_diff(&predict(&recentring, &moved), &shifted(&base, by));
        assert!(worst < 1e-3, "shift {by:?}: off by {worst} m");
        let plain_worst =
            max_abs_diff(&predict(&plain, &moved), &shifted(&predict(&plain, &s), by));
        assert!(
            plain_worst > 1e-2,
            "the plain model should see the shift (off by {plain_worst})"
        );
    }
}

#[test]
fn a_mirror_averaging_model_mirrors_its_predictions_with_the_scene() {
    // The mean over a scene and its mirror image is mirror-symmetric: mirror the scene
    // (about its target's heading, here along +x), and the prediction mirrors. One pass
    // (`single_pass`) is not, and the average is the mean of the two single passes.
    let mut rng = SplitMix64::new(9);
    let config = Config::preset(Preset::Argoverse).with_align_heading(true);
    let model = fixture_model(&config.clone().with_mirror_average(true), 11);
    let one = model.single_pass();
    assert!(!one.config().mirror_average);
    let l = config.history_len;
    let mut s = random_scenes(&mut rng, l, &[3, 5, 1], 0.3);
    // Targets that drive along +x, so that mirroring keeps their heading.
    let mut row = 0;
    for &size in &s.sizes {
        for i in 0..l {
            s.history[(row * l + i) * 2] = i as f32 * 1.5 - 30.0;
            s.history[(row * l + i) * 2 + 1] = 0.0;
        }
        row += size;
    }
    let flip = Scenes {
        history: mirrored(&s.history),
        observed: s.observed.clone(),
        sizes: s.sizes.clone(),
    };
    let (direct, of_mirror) = (predict(&one, &s), predict(&one, &flip));
    let mean: Vec<f32> = direct
        .iter()
        .zip(mirrored(&of_mirror))
        .map(|(a, b)| 0.5 * (a + b))
        .collect();
    let base = predict(&model, &s);
    assert!(max_abs_diff(&base, &mean) < 1e-4);
    let worst = max_abs_diff(&predict(&model, &flip), &mirrored(&base));
    assert!(worst < 1e-3, "off by {worst} m");
    let one_worst = max_abs_diff(&of_mirror, &mirrored(&direct));
    assert!(
        one_worst > 1e-2,
        "one pass should see the mirror (off by {one_worst})"
    );
}

#[test]
fn a_still_target_is_forecast_by_the_still_baseline_and_the_others_by_the_network() {
    use mtft_core::baselines::{self, BaselineKind};
    let mut rng = SplitMix64::new(10);
    let config = Config::preset(Preset::Argoverse).with_align_heading(true);
    let with = fixture_model(
        &config.clone().with_still_baseline(Some(BaselineKind::KfCv)),
        11,
    );
    let without = fixture_model(&config, 11);
    let l = config.history_len;
    let mut s = random_scenes(&mut rng, l, &[3, 5, 1], 0.3);
    // Scene 1's target is parked at (4, -7) give or take 1 cm; the others drive 1 m a step.
    let rows = [0, 3, 8];
    for (scene, &row) in rows.iter().enumerate() {
        for i in 0..l {
            let k = (row * l + i) * 2;
            let wobble = 0.01 * (i as f32).sin();
            (s.history[k], s.history[k + 1]) = match scene {
                1 => (4.0 + wobble, -7.0 - wobble),
                _ => (i as f32 - 20.0, wobble),
            };
            s.observed[row * l + i] = 1;
        }
    }
    let (got, network) = (predict(&with, &s), predict(&without, &s));
    let t2 = config.future_len * 2;
    let kf = baselines::target_paths(
        BaselineKind::KfCv.build().as_ref(),
        &s.history,
        &s.observed,
        &s.sizes,
        l,
        10.0,
        config.future_len,
    );
    assert!(max_abs_diff(&got[t2..2 * t2], &kf[t2..2 * t2]) < 1e-6);
    assert!(max_abs_diff(&network[t2..2 * t2], &kf[t2..2 * t2]) > 0.1);
    for b in [0, 2] {
        let part = b * t2..(b + 1) * t2;
        assert_eq!(got[part.clone()], network[part]);
    }
    // A batch of still targets alone (nothing left for the network) gets the baseline too.
    let parked = Scenes {
        history: s.history[3 * l * 2..8 * l * 2].to_vec(),
        observed: s.observed[3 * l..8 * l].to_vec(),
        sizes: vec![5],
    };
    assert_eq!(predict(&with, &parked), got[t2..2 * t2]);
}
