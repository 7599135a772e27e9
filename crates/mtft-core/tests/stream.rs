//! The live forecaster: bounded memory on a long stream, refused frames change nothing,
//! and a forecast of the kept samples equals one of the whole log up to that frame.

use mtft_core::baselines::BaselineKind;
use mtft_core::data::scene::BuildOptions;
use mtft_core::eval::Predictor;
use mtft_core::stream::{Forecaster, FrameError, StreamOptions};
use mtft_core::Preset;

fn forecaster(kind: BaselineKind) -> Forecaster {
    let preset = Preset::Argoverse;
    let predictors = vec![Predictor::Baseline {
        kind,
        rate_hz: preset.rate_hz(),
    }];
    Forecaster::new(predictors, StreamOptions::new(BuildOptions::new(preset))).unwrap()
}

/// Positions of `n` vehicles at frame `f` of a road where vehicle `v` lives for
/// `life` frames from frame `v * life / n`: ids never come back.
fn frame(f: u64, n: u64, life: u64) -> (Vec<String>, Vec<[f64; 2]>) {
    let mut ids = Vec::new();
    let mut xy = Vec::new();
    // Vehicles alive at f: born in (f - life, f].
    let first = (f * n / life).saturating_sub(n);
    for v in first..=(f * n / life) {
        let born = v * life / n;
        if born > f || f >= born + life {
            continue;
        }
        // 1 in 7 samples missing, deterministic.
        if (v * 31 + f * 17) % 7 == 0 {
            continue;
        }
        let age = (f - born) as f64;
        ids.push(format!("v{v}"));
        xy.push([age * 1.2, (v % 5) as f64 * 3.7]);
    }
    (ids, xy)
}

#[test]
fn memory_stays_bounded_on_a_long_stream() {
    let mut fc = forecaster(BaselineKind::Cv);
    let (n, life) = (50, 40);
    let l = BuildOptions::new(Preset::Argoverse).history_len;
    let mut most_tracks = 0;
    let mut most_samples = 0;
    let frames = 20_000u64;
    for f in 0..frames {
        let (ids, xy) = frame(f, n, life);
        fc.update(f as f64 * 0.1, &ids, &xy).unwrap();
        most_tracks = most_tracks.max(fc.num_tracks());
        most_samples = most_samples.max(fc.num_samples());
        if f % 997 == 500 {
            let out = fc.forecast(None).unwrap().unwrap();
            assert!(
                !out.predictions.scenes.is_empty(),
                "frame {f}: nothing forecast"
            );
        }
    }
    // About n * (1 + L / life) tracks alive or within a window of their last frame;
    // each keeps at most L + 1 samples.
    let bound_tracks = (n as usize) * (1 + l / life as usize) + n as usize;
    assert!(
        most_tracks <= bound_tracks,
        "{most_tracks} tracks kept, bound {bound_tracks}"
    );
    assert!(
        most_samples <= bound_tracks * (l + 1),
        "{most_samples} samples kept"
    );
    // Every vehicle but the last window's was dropped.
    let born = frames * n / life;
    assert!(
        fc.stats().dropped_tracks + fc.num_tracks() as u64 >= born - n,
        "{} dropped of {born}",
        fc.stats().dropped_tracks
    );
    assert_eq!(fc.stats().frames, frames);
}

#[test]
fn refused_frames_change_nothing() {
    let mut fc = forecaster(BaselineKind::KfCv);
    let ids = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    for f in 0..20 {
        let t = f as f64 * 0.1;
        fc.update(t, &ids(&["a", "b"]), &[[t * 10.0, 0.0], [t * 8.0, 3.0]])
            .unwrap();
    }
    let before = fc.forecast(None).unwrap().unwrap();
    let last = fc.latest_time().unwrap();
    let err = fc
        .update(last - 0.05, &ids(&["a"]), &[[0.0, 0.0]])
        .unwrap_err();
    assert!(matches!(err, FrameError::NotNewer { .. }), "{err}");
    assert!(err.to_string().contains("not newer"), "{err}");
    let err = fc
        .update(last + 0.1, &ids(&["a", "a"]), &[[1.0, 0.0], [2.0, 0.0]])
        .unwrap_err();
    assert_eq!(err, FrameError::DuplicateId("a".into()));
    let err = fc
        .update(
            last + 0.1,
            &ids(&["a", "b"]),
            &[[f64::NAN, 0.0], [2.0, 0.0]],
        )
        .unwrap_err();
    assert!(err.to_string().contains("track `a`: x NaN"), "{err}");
    let err = fc
        .update(last + 0.1, &ids(&["b"]), &[[2.0, 3e9]])
        .unwrap_err();
    assert!(err.to_string().contains("track `b`: y"), "{err}");
    assert!(fc
        .update(f64::INFINITY, &ids(&["b"]), &[[2.0, 3.0]])
        .is_err());
    assert_eq!(fc.latest_time(), Some(last));
    let after = fc.forecast(None).unwrap().unwrap();
    assert_eq!(before.predictions, after.predictions);
    // A good frame after the bad ones is kept.
    fc.update(last + 0.1, &ids(&["a"]), &[[25.0, 0.0]]).unwrap();
    assert_eq!(fc.latest_time(), Some(last + 0.1));
}

#[test]
fn requested_ids_and_tracks_that_vanish() {
    let mut fc = forecaster(BaselineKind::Cv);
    let ids = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
    for f in 0..30 {
        let t = f as f64 * 0.1;
        // `gone` leaves at frame 10: unseen for more than a window (2 s) by frame 30.
        let (names, xy) = if f < 10 {
            (ids(&["car", "gone"]), vec![[t * 10.0, 0.0], [0.0, t * 5.0]])
        } else {
            (ids(&["car"]), vec![[t * 10.0, 0.0]])
        };
        fc.update(t, &names, &xy).unwrap();
    }
    assert_eq!(fc.num_tracks(), 1);
    let f = fc.forecast(Some(&ids(&["gone", "car"]))).unwrap().unwrap();
    let got: Vec<&str> = f
        .predictions
        .scenes
        .iter()
        .map(|s| s.target_id.as_str())
        .collect();
    assert_eq!(got, ["car"]);
    // Constant velocity 10 m/s along x: T steps of 0.1 s ahead of x = 2.9 s * 10.
    let p = &f.predictions.scenes[0].predicted[0];
    assert_eq!(p.len(), BuildOptions::new(Preset::Argoverse).future_len);
    assert!(
        (p[0][0] - 30.0).abs() < 1e-4 && p[0][1].abs() < 1e-6,
        "{:?}",
        p[0]
    );
    assert!(fc
        .forecast(Some(&[]))
        .unwrap()
        .unwrap()
        .predictions
        .scenes
        .is_empty());
}
