//! The scene builder: neighbour choice and frame transform on hand-made scenes, gaps of
//! real Argoverse tracks, splits, determinism, and the missing-data protocol on batches.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use mtft_core::data::masking::HidePattern;
use mtft_core::data::prepare::{prepare, PrepareOptions};
use mtft_core::data::scene::{self, build_scenes, keys, BuildOptions, NeighbourRule, TargetRule};
use mtft_core::data::split::Fractions;
use mtft_core::data::{self, discover, masking, read_from_bytes, Format, ReadOptions, Recording};
use mtft_core::{Batch, Preset};

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs")
}

fn read(path: &Path) -> Vec<Recording> {
    let input = discover(path, None).unwrap().remove(0);
    data::read_input(&input, &ReadOptions::default()).unwrap()
}

fn close(a: f32, b: f64) -> bool {
    (f64::from(a) - b).abs() < 1e-4
}

/// 10 Hz, 1 m per step along x. T: the target (dataset target). N1 at (+5, +3);
/// N4 at (+12, -16) (20 m); N2 20 m behind with a gap at steps 10-12; N3 parked 81 m
/// away at the prediction time; N5 appears only after it.
fn hand_made() -> String {
    let mut s = String::from("time,id,x,y,target\n");
    for k in 0..50 {
        let t = format!("{}", k as f64 / 10.0);
        s += &format!("{t},T,{k},0,1\n");
        s += &format!("{t},N1,{},3,0\n", k + 5);
        s += &format!("{t},N4,{},-16,0\n", k + 12);
        if !(10..=12).contains(&k) {
            s += &format!("{t},N2,{},0,0\n", k - 20);
        }
        s += &format!("{t},N3,100,0,0\n");
        if k >= 25 {
            s += &format!("{t},N5,{k},1,0\n");
        }
    }
    s
}

#[test]
fn hand_made_scene_neighbours_and_frame() {
    let recs = read_from_bytes(
        Format::Csv,
        Path::new("hand.csv"),
        hand_made().as_bytes(),
        &ReadOptions::default(),
    )
    .unwrap();
    let opts = BuildOptions::new(Preset::Argoverse);
    let (scenes, stats) = build_scenes(&recs[0], &opts).unwrap();
    // Grid anchored at t = 0; one prediction time (k = 19): 50 steps = 20 + 30.
    assert_eq!(stats.prediction_times, 1);
    assert_eq!(scenes.len(), 1, "only the dataset target T");
    let s = &scenes[0];
    assert!((s.time - 1.9).abs() < 1e-9);
    // Radius rule, nearest first, ties (N4, N2 both at 20 m) in track order.
    assert_eq!(s.rows, ["T", "N1", "N4", "N2"]);
    assert_eq!(s.origin, [19.0, 0.0]);
    let l = 20;
    let at = |row: usize, step: usize| {
        (
            s.history[(row * l + step) * 2],
            s.history[(row * l + step) * 2 + 1],
        )
    };
    for step in 0..l {
        let k = step as f64;
        assert!(close(at(0, step).0, k - 19.0) && close(at(0, step).1, 0.0));
        assert!(close(at(1, step).0, k + 5.0 - 19.0) && close(at(1, step).1, 3.0));
        assert!(close(at(2, step).0, k + 12.0 - 19.0) && close(at(2, step).1, -16.0));
        let gap = (10..=12).contains(&step);
        assert_eq!(s.observed[3 * l + step], u8::from(!gap), "N2 step {step}");
        if gap {
            assert_eq!(at(3, step), (0.0, 0.0));
        } else {
            assert!(close(at(3, step).0, k - 20.0 - 19.0));
        }
    }
    for i in 0..30 {
        assert!(close(s.future[2 * i], i as f64 + 1.0) && close(s.future[2 * i + 1], 0.0));
    }
    // K = 2 keeps the two nearest; a 10 m radius keeps N1 only.
    let (sc, _) = build_scenes(
        &recs[0],
        &BuildOptions {
            max_neighbours: 2,
            ..opts.clone()
        },
    )
    .unwrap();
    assert_eq!(sc[0].rows, ["T", "N1", "N4"]);
    let (sc, _) = build_scenes(
        &recs[0],
        &BuildOptions {
            radius: 10.0,
            ..opts.clone()
        },
    )
    .unwrap();
    assert_eq!(sc[0].rows, ["T", "N1"]);
    // Every track as target: all but N2 (future gap? no: its gap is in the history, so it
    // lacks a complete history) and N5 (not there yet); N3 is parked but complete.
    let (sc, _) = build_scenes(
        &recs[0],
        &BuildOptions {
            targets: TargetRule::All,
            ..opts.clone()
        },
    )
    .unwrap();
    let targets: Vec<&str> = sc.iter().map(|s| s.rows[0].as_str()).collect();
    assert_eq!(targets, ["T", "N1", "N4", "N3"]);
    let (sc, _) = build_scenes(
        &recs[0],
        &BuildOptions {
            targets: TargetRule::All,
            min_history: Some(17),
            ..opts.clone()
        },
    )
    .unwrap();
    assert_eq!(
        sc.iter().map(|s| s.rows[0].as_str()).collect::<Vec<_>>(),
        ["T", "N1", "N4", "N2", "N3"]
    );
    // The batch keeps the frame: scene -> log.
    let b = scene::to_batch(&scenes, &opts, "all");
    let frames: Vec<[f64; 6]> = serde_json::from_str(&b.metadata[keys::SCENE_FRAMES]).unwrap();
    assert_eq!(frames, vec![[19.0, 0.0, 1.0, 0.0, 0.0, 1.0]]);
    assert_eq!(scene::scene_to_log(&frames[0], [1.0, 0.0]), [20.0, 0.0]);
    let ids: Vec<String> = serde_json::from_str(&b.metadata[keys::TARGET_IDS]).unwrap();
    assert_eq!(ids, ["T"]);
    let rows: Vec<Vec<String>> = serde_json::from_str(&b.metadata[keys::ROW_IDS]).unwrap();
    assert_eq!(rows, vec![vec!["T", "N1", "N4", "N2"]]);
    assert_eq!(b.scene_sizes, vec![4]);
    b.validate().unwrap();
}

fn find<'a>(scenes: &'a [scene::Scene], target: &str, time: f64) -> &'a scene::Scene {
    scenes
        .iter()
        .find(|s| s.rows[0] == target && (s.time - time).abs() < 1e-6)
        .unwrap_or_else(|| panic!("no scene of {target} at {time}"))
}

#[test]
fn highd_lanes_rule_direction_and_flipped_axes() {
    let rec = &read(&logs().join("highd/01_tracks.csv"))[0];
    let opts = BuildOptions::new(Preset::Highd);
    assert_eq!(opts.neighbour_rule(), NeighbourRule::Lanes);
    let (scenes, stats) = build_scenes(rec, &opts).unwrap();
    // 12 s at 5 Hz: steps 0..=59; prediction steps 14, 19, ..., 34.
    assert_eq!(stats.prediction_times, 5);
    let t0 = 0.04 + 14.0 * 0.2;
    // Vehicle 1 (lane 6, towards +x), x = 134 at t0. Same/adjacent lanes within 27.4 m:
    // 3 (+10 lon... behind: x 124, lane 5), 2 (x 154, lane 6), 9 (x 114, lane 5), 7 (x 109.6).
    // 4 (lane 7, 60 m) is out of range.
    let s = find(&scenes, "1", t0);
    assert_eq!(s.rows, ["1", "3", "2", "9", "7"]);
    assert_eq!(s.axes, data::readers::highd::AXES_TOWARDS_PLUS_X);
    assert!((s.origin[0] - 134.0).abs() < 1e-9 && (s.origin[1] - 24.5).abs() < 1e-9);
    let l = 15;
    let last = |row: usize| {
        (
            s.history[(row * l + l - 1) * 2],
            s.history[(row * l + l - 1) * 2 + 1],
        )
    };
    // Scene = (lateral, longitudinal) = (y - y0, x - x0).
    assert!(close(last(1).0, -3.5) && close(last(1).1, -10.0));
    assert!(close(last(2).0, 0.0) && close(last(2).1, 20.0));
    assert!(close(last(4).0, 0.0) && close(last(4).1, -24.4));
    for i in 0..25 {
        assert!(close(s.future[2 * i], 0.0) && close(s.future[2 * i + 1], 6.0 * (i as f64 + 1.0)));
    }
    // Vehicle 9 (lane 5): vehicle 8 sits in lane 4, 12.4 m ahead, but drives the other way.
    let s = find(&scenes, "9", t0);
    assert_eq!(s.rows, ["9", "7", "3", "1"]);
    // Vehicle 8 (towards -x): axes flipped, so its own motion is +longitudinal too, and
    // vehicle 6, 10 m behind it (larger x) in lane 3 (y 7.0 vs 3.5), is at (-3.5, -10).
    let s = find(&scenes, "8", t0);
    assert_eq!(s.axes, data::readers::highd::AXES_TOWARDS_MINUS_X);
    assert_eq!(s.rows, ["8", "6"]);
    let last6 = (s.history[(l + l - 1) * 2], s.history[(l + l - 1) * 2 + 1]);
    assert!(close(last6.0, -3.5) && close(last6.1, -10.0), "{last6:?}");
    for i in 0..25 {
        assert!(close(s.future[2 * i], 0.0) && close(s.future[2 * i + 1], 6.0 * (i as f64 + 1.0)));
    }
    // Vehicle 6 starts at frame 26 (t = 1.04 s): steps before it are missing.
    let obs6: Vec<u8> = s.observed[l..2 * l].to_vec();
    assert_eq!(obs6, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1]);
    // Mapping the target's first future point back gives the log position.
    let frame = [
        s.origin[0],
        s.origin[1],
        s.axes[0],
        s.axes[1],
        s.axes[2],
        s.axes[3],
    ];
    let p = scene::scene_to_log(&frame, [f64::from(s.future[0]), f64::from(s.future[1])]);
    assert!(
        (p[0] - (126.4 - 6.0)).abs() < 1e-4 && (p[1] - 3.5).abs() < 1e-4,
        "{p:?}"
    );
    // Vehicle 3's occlusion (frames 101-110 = steps 20 and 21) in a later window.
    let t1 = 0.04 + 24.0 * 0.2;
    let s = find(&scenes, "9", t1);
    let r3 = s.rows.iter().position(|r| r == "3").unwrap();
    let obs3 = &s.observed[r3 * l..(r3 + 1) * l];
    let expect: Vec<u8> = (10..25).map(|k| u8::from(k != 20 && k != 21)).collect();
    assert_eq!(obs3, expect.as_slice());
    // Vehicle 3 is never a target where the gap is in its window or future.
    assert!(!scenes.iter().any(|s| s.rows[0] == "3"));
}

#[test]
fn real_argoverse_gap_comes_out_as_unobserved_steps() {
    let rec = &read(&logs().join("argoverse1/148.csv"))[0];
    let opts = BuildOptions {
        radius: 1000.0,
        max_neighbours: 100,
        ..BuildOptions::new(Preset::Argoverse)
    };
    let (scenes, _) = build_scenes(rec, &opts).unwrap();
    assert_eq!(scenes.len(), 1);
    let s = &scenes[0];
    assert!(rec.track(&s.rows[0]).unwrap().target, "row 0 is the AGENT");
    assert_eq!(s.time, rec.prediction_time.unwrap());
    let id = "00000000-0000-0000-0000-000000075361";
    let r = s.rows.iter().position(|x| x == id).unwrap();
    let obs = &s.observed[r * 20..(r + 1) * 20];
    // Raw timestamps 6, 7 and 8 are missing; the grid is anchored at timestamp 19.
    let expect: Vec<u8> = (0..20).map(|k| u8::from(!(6..=8).contains(&k))).collect();
    assert_eq!(obs, expect.as_slice());
    // The AGENT is complete.
    assert!(s.observed[..20].iter().all(|&o| o == 1));
    // Its first observed step is its raw position relative to the origin.
    let agent = rec.track(&s.rows[0]).unwrap();
    let i19 = agent.t.iter().position(|&t| t == s.time).unwrap();
    assert_eq!(s.origin, [agent.x[i19], agent.y[i19]]);
    assert_eq!((s.history[38], s.history[39]), (0.0, 0.0));
}

#[test]
fn irregular_argoverse_sequences() {
    // 240.csv is sampled at ~6 Hz: interpolation keeps the AGENT whole at 10 Hz.
    let rec = &read(&logs().join("argoverse1/240.csv"))[0];
    let (scenes, stats) = build_scenes(rec, &BuildOptions::new(Preset::Argoverse)).unwrap();
    assert_eq!(scenes.len(), 1);
    assert!(scenes[0].observed[..20].iter().all(|&o| o == 1));
    assert_eq!(stats.future_filled, 0);
    // 10.csv has holes of up to 0.5 s in the whole log (its median interval is 0.28 s):
    // grid steps inside the longest are missing for every track.
    let rec = &read(&logs().join("argoverse1/10.csv"))[0];
    let (scenes, stats) = build_scenes(rec, &BuildOptions::new(Preset::Argoverse)).unwrap();
    assert_eq!(scenes.len(), 1);
    let missing = scenes[0].observed[..20].iter().filter(|&&o| o == 0).count();
    assert!(missing > 0, "the AGENT misses steps in the holes");
    assert_eq!(u64::from(scenes[0].future_filled), stats.future_filled);
    assert_eq!(scenes[0].future.len(), 60);
}

fn batch_meta<T: serde::de::DeserializeOwned>(b: &Batch, key: &str) -> T {
    serde_json::from_str(&b.metadata[key]).unwrap()
}

#[test]
fn splits_never_share_a_target_and_output_is_byte_identical() {
    let out1 = tempfile::tempdir().unwrap();
    let out2 = tempfile::tempdir().unwrap();
    let mut o = PrepareOptions::new(
        vec![
            logs().join("ngsim/trajectories-0400-0415.txt"),
            logs().join("highd"),
        ],
        out1.path().to_path_buf(),
        BuildOptions {
            stride: Some(1),
            ..BuildOptions::new(Preset::Ngsim)
        },
    );
    o.split = Some("50/20/30".parse::<Fractions>().unwrap());
    let r1 = prepare(&o, &|_, _| {}).unwrap();
    assert_eq!(r1.split_by, "vehicle");
    o.out_dir = out2.path().to_path_buf();
    let r2 = prepare(&o, &|_, _| {}).unwrap();
    assert_eq!(r1.files.len(), r2.files.len());
    let mut seen: Vec<BTreeSet<(String, String)>> = Vec::new();
    for (a, b) in r1.files.iter().zip(&r2.files) {
        assert_eq!(
            std::fs::read(&a.path).unwrap(),
            std::fs::read(&b.path).unwrap(),
            "{}",
            a.path.display()
        );
        let batch = Batch::read(&a.path).unwrap();
        let recs: Vec<String> = batch_meta(&batch, keys::RECORDINGS);
        let ids: Vec<String> = batch_meta(&batch, keys::TARGET_IDS);
        assert_eq!(ids.len(), batch.num_scenes());
        seen.push(recs.into_iter().zip(ids).collect());
    }
    assert_eq!(seen.len(), 3, "train, val and test");
    for i in 0..3 {
        for j in i + 1..3 {
            assert!(
                seen[i].is_disjoint(&seen[j]),
                "splits {i} and {j} share a vehicle"
            );
        }
    }
    // A different seed gives a different split.
    o.seed = 1;
    let out3 = tempfile::tempdir().unwrap();
    o.out_dir = out3.path().to_path_buf();
    let r3 = prepare(&o, &|_, _| {}).unwrap();
    assert_ne!(
        r1.scenes, r3.scenes,
        "seeds 0 and 1 gave the same split sizes: {:?}",
        r1.scenes
    );
    assert!(out1.path().join("manifest.json").exists());
}

#[test]
fn argoverse_splits_by_sequence_and_shards() {
    let out = tempfile::tempdir().unwrap();
    let mut o = PrepareOptions::new(
        vec![logs().join("argoverse1")],
        out.path().to_path_buf(),
        BuildOptions::new(Preset::Argoverse),
    );
    o.split = Some("50/0/50".parse().unwrap());
    o.shard_scenes = 1;
    let r = prepare(&o, &|_, _| {}).unwrap();
    assert_eq!(r.split_by, "sequence");
    assert_eq!(r.build.scenes, 4);
    let mut names: Vec<String> = r
        .files
        .iter()
        .map(|f| f.path.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        [
            "test-00000.safetensors",
            "test-00001.safetensors",
            "train-00000.safetensors",
            "train-00001.safetensors"
        ]
    );
    assert_eq!(
        r.scenes,
        vec![("train".into(), 2), ("val".into(), 0), ("test".into(), 2)]
    );
    let mut recs = BTreeSet::new();
    for f in &r.files {
        let b = Batch::read(&f.path).unwrap();
        assert_eq!(b.num_scenes(), 1);
        let rs: Vec<String> = batch_meta(&b, keys::RECORDINGS);
        assert!(recs.insert(rs[0].clone()), "a sequence in two files");
        assert_eq!(b.metadata[keys::SPLIT], f.split);
        assert_eq!(b.metadata["mtft.preset"], "argoverse");
    }
    // A second run without shards removes the stale shard files.
    o.shard_scenes = 100;
    let r = prepare(&o, &|_, _| {}).unwrap();
    let mut left: Vec<String> = std::fs::read_dir(out.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(
        left,
        ["manifest.json", "test.safetensors", "train.safetensors"]
    );
    assert_eq!(r.files.len(), 2);
}

#[test]
fn masking_touches_targets_only() {
    let recs = read(&logs().join("ngsim/trajectories-0400-0415.txt"));
    let (scenes, _) = build_scenes(&recs[0], &BuildOptions::new(Preset::Ngsim)).unwrap();
    let opts = BuildOptions::new(Preset::Ngsim);
    let batch = scene::to_batch(&scenes, &opts, "all");
    assert!(
        batch.num_rows() > batch.num_scenes(),
        "scenes have neighbours"
    );
    let l = batch.history_len;
    let mut b = batch.clone();
    let ks = masking::mask_targets_released(&mut b, 0.0, 0.9, HidePattern::Uniform, 42);
    let mut c = batch.clone();
    assert_eq!(
        masking::mask_targets_released(&mut c, 0.0, 0.9, HidePattern::Uniform, 42),
        ks,
        "seeded"
    );
    assert_eq!(b, c);
    for (scene, range) in batch.scene_ranges().into_iter().enumerate() {
        let target = range.start;
        let hidden = (0..l)
            .filter(|&s| batch.observed[target * l + s] == 1 && b.observed[target * l + s] == 0)
            .count();
        assert_eq!(
            hidden, ks[scene],
            "targets are complete, so k steps are hidden"
        );
        assert!(ks[scene] <= 12);
        for row in range.skip(1) {
            assert_eq!(
                batch.observed[row * l..(row + 1) * l],
                b.observed[row * l..(row + 1) * l]
            );
        }
    }
    let mut e = batch.clone();
    let ms = masking::mask_targets_exact(&mut e, 0.6, 0.9, HidePattern::Uniform, 1);
    for (scene, range) in batch.scene_ranges().into_iter().enumerate() {
        let m = ms[scene].unwrap();
        let missing = e.observed[range.start * l..(range.start + 1) * l]
            .iter()
            .filter(|&&o| o == 0)
            .count();
        assert_eq!(missing, m);
        assert!((10..=13).contains(&m));
    }
}

#[test]
fn a_stray_far_timestamp_costs_nothing_and_changes_nothing() {
    let base = read_from_bytes(
        Format::Csv,
        Path::new("h.csv"),
        hand_made().as_bytes(),
        &ReadOptions::default(),
    )
    .unwrap();
    let text = hand_made() + "1000000000,Z,0,0,0\n1000000000.1,T,5,5,1\n";
    let recs = read_from_bytes(
        Format::Csv,
        Path::new("h.csv"),
        text.as_bytes(),
        &ReadOptions::default(),
    )
    .unwrap();
    let opts = BuildOptions::new(Preset::Argoverse);
    let start = std::time::Instant::now();
    let (a, _) = build_scenes(&base[0], &opts).unwrap();
    let (b, _) = build_scenes(&recs[0], &opts).unwrap();
    assert!(
        start.elapsed().as_secs_f64() < 5.0,
        "the empty 31-year stretch was walked"
    );
    assert_eq!(a.len(), 1);
    assert_eq!(a[0].rows, b[0].rows);
    assert_eq!(
        (&a[0].history, &a[0].observed, &a[0].future),
        (&b[0].history, &b[0].observed, &b[0].future)
    );
    // A time beyond 2^50 steps from the rest is refused with the track's name.
    let text = hand_made() + "1e300,Z,0,0,0\n";
    let recs = read_from_bytes(
        Format::Csv,
        Path::new("h.csv"),
        text.as_bytes(),
        &ReadOptions::default(),
    )
    .unwrap();
    let e = build_scenes(&recs[0], &opts).unwrap_err().to_string();
    assert!(e.contains("track `Z`") && e.contains("too far"), "{e}");
}

#[test]
fn forecasts_run_to_the_log_end_and_keep_occluded_tracks() {
    use mtft_core::data::scene::{check_times, FutureRule, PredictionTime};
    let recs = read_from_bytes(
        Format::Csv,
        Path::new("hand.csv"),
        hand_made().as_bytes(),
        &ReadOptions::default(),
    )
    .unwrap();
    let mut opts = BuildOptions::new(Preset::Argoverse);
    opts.future = FutureRule::Optional;
    opts.targets = TargetRule::All;
    let (scenes, stats) = build_scenes(&recs[0], &opts).unwrap();
    // Times every second back from the last timestamp, 4.9 s: 0.9, 1.9, 2.9, 3.9, 4.9.
    let times: BTreeSet<u64> = scenes
        .iter()
        .map(|s| (s.time * 10.0).round() as u64)
        .collect();
    assert_eq!(times.into_iter().collect::<Vec<_>>(), [9, 19, 29, 39, 49]);
    // At 4.9 s every one of the six tracks is a target, none has a future; N5 (from
    // 2.5 s) has 25 steps of history, N2 is observed in each window since its gap.
    let last: Vec<_> = scenes
        .iter()
        .filter(|s| (s.time - 4.9).abs() < 1e-9)
        .collect();
    assert_eq!(last.len(), 6);
    assert!(last.iter().all(|s| s.future_known.iter().all(|&k| k == 0)));
    assert_eq!(stats.target_tracks, 6);
    assert_eq!(stats.outside_windows + stats.few_observed, 0);
    // At 1.9 s, T's future is known for the 30 steps up to 4.9 s: all of it.
    let t19 = scenes
        .iter()
        .find(|s| s.rows[0] == "T" && (s.time - 1.9).abs() < 1e-9)
        .unwrap();
    assert!(t19.future_known.iter().all(|&k| k == 1));
    assert!(close(t19.future[0], 1.0) && close(t19.future[58], 30.0));
    // At 2.9 s only the first 20 of its 30 future steps are in the log.
    let t29 = scenes
        .iter()
        .find(|s| s.rows[0] == "T" && (s.time - 2.9).abs() < 1e-9)
        .unwrap();
    assert_eq!(t29.future_known.iter().filter(|&&k| k == 1).count(), 20);
    let batch = scene::to_batch(&scenes, &opts, "predict");
    let mask = batch.future_observed.as_ref().unwrap();
    assert_eq!(mask.len(), scenes.len() * 30);
    assert_eq!(batch.future.as_ref().unwrap().len(), scenes.len() * 60);

    // N2 occluded at the time (its gap is steps 10-12: at 1.2 s it was last seen at
    // 0.9 s): a target whose frame is its last observed position.
    opts.at = vec![PredictionTime::Seconds(1.2)];
    let (scenes, _) = build_scenes(&recs[0], &opts).unwrap();
    let n2 = scenes.iter().find(|s| s.rows[0] == "N2").unwrap();
    assert!((n2.time - 1.2).abs() < 1e-9);
    assert_eq!(n2.origin, [9.0 - 20.0, 0.0]);
    assert_eq!(&n2.observed[17..20], &[0, 0, 0]);
    assert_eq!(n2.observed[16], 1);
    // A time outside the log is named with its span.
    opts.at = vec![PredictionTime::Seconds(7.0), PredictionTime::End];
    let e = check_times(&recs[0], &opts).unwrap_err();
    assert!(e.contains("7 s") && e.contains("0 to 4.9 s"), "{e}");
    opts.at = vec![PredictionTime::End];
    check_times(&recs[0], &opts).unwrap();
    // --min-history: a track needs that many observed steps in its window.
    opts.at = vec![PredictionTime::Seconds(2.6)];
    opts.min_history = Some(3);
    let (scenes, stats) = build_scenes(&recs[0], &opts).unwrap();
    assert!(
        !scenes.iter().any(|s| s.rows[0] == "N5"),
        "N5 has 2 steps at 2.6 s"
    );
    assert_eq!(stats.few_observed, 1);
}
