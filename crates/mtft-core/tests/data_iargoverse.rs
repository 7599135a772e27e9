//! The IArgoverse target rule (`--preset iargoverse`, `TargetRule::Incomplete`) on real
//! Argoverse 1 sequences (fixtures/logs/argoverse1 and its hidden `.iargoverse` folder,
//! see its ATTRIBUTION.md).
//!
//! The per-track facts below were checked by hand with an independent script (Python,
//! reading the CSV, the same 10 Hz grid anchored at the 20th timestamp, interpolating
//! between consecutive frames only, the rule of the `scene` module doc). Track ids are
//! `00000000-0000-0000-0000-000000NNNNNN`, written as their last six digits.
//!
//! 120.csv (AGENT 001542 and AV: not OTHERS):
//! | track  | history observed | future complete | heading | lateral (m) | speed change (km/h) | verdict |
//! |--------|-----|-----|-----|------|-------|------------------|
//! | 001607 | 18  | yes | yes | 1.82 | 28.95 | selected (speed) |
//! | 001619 | 7   | yes | yes | 6.94 | 13.34 | selected (lateral) |
//! | 001611 | 18  | yes | yes | 0.82 | 15.14 | not challenging |
//! | 001621 | 12  | yes | yes | 0.52 | 4.39  | not challenging |
//! | 001628 | 3   | yes | yes | 0.83 | 13.70 | not challenging |
//! | 001205 | 20  | yes | yes | 0.37 | 6.70  | history complete |
//! | 000757 | 15  | no  |     |      |       | future incomplete |
//! | 001634 | 0   | no  |     |      |       | history empty (appears in the future) |
//! Totals: 2 selected, 2 not OTHERS, 18 history empty, 19 history complete, 19 future
//! incomplete, 3 not challenging.
//!
//! 129.csv: 028037 (5 observed, future complete, lateral 8.29 m, speed change 36.5 km/h)
//! is selected; 028033 (1 observed history step: heading and v0 undefined, speed range
//! within the future 4.24 km/h) is not challenging. Totals: 1, 2, 16, 12, 10, 1.
//!
//! 148.csv: 075361 (observed 17 of 20: the real gap at timestamps 6-8; speed at the
//! prediction time 2.19 km/h < 1 m/s: heading undefined, lateral test off, speed change
//! 8.58 km/h) and 075365 (11 observed, lateral 0.19 m, 3.25 km/h) are not challenging.
//! Totals: 0, 2, 10, 7, 8, 2.
//!
//! 10.csv: 079709 (19 observed, lateral 10.97 m, 16.5 km/h) is selected; 079815 (1
//! observed step, speed range in the future 16.60 km/h) is not challenging; 079794 (15
//! observed, 1.34 m, 18.61 km/h) is not challenging. Totals: 1, 2, 67, 0, 14, 17.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use mtft_core::data::prepare::{prepare, PrepareOptions};
use mtft_core::data::scene::{
    build_scenes, BuildOptions, BuildStats, Scene, SelectionStats, TargetRule,
};
use mtft_core::data::{self, discover, ReadOptions, Recording};
use mtft_core::Preset;

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs/argoverse1")
}

/// 120.csv and 129.csv are in the hidden `.iargoverse` folder (see ATTRIBUTION.md).
fn path(name: &str) -> PathBuf {
    match name {
        "120.csv" | "129.csv" => logs().join(".iargoverse").join(name),
        _ => logs().join(name),
    }
}

fn read(name: &str) -> Recording {
    let input = discover(&path(name), None).unwrap().remove(0);
    data::read_input(&input, &ReadOptions::default())
        .unwrap()
        .remove(0)
}

fn id(n: &str) -> String {
    format!("00000000-0000-0000-0000-000000{n}")
}

fn build(name: &str, opts: &BuildOptions) -> (Vec<Scene>, BuildStats) {
    build_scenes(&read(name), opts).unwrap()
}

fn targets(scenes: &[Scene]) -> BTreeSet<String> {
    scenes.iter().map(|s| s.rows[0].clone()).collect()
}

fn set(ids: &[&str]) -> BTreeSet<String> {
    ids.iter().map(|n| id(n)).collect()
}

/// (selected, not OTHERS, history empty, history complete, future incomplete, not challenging)
fn counts(s: &SelectionStats) -> [u64; 6] {
    [
        s.selected,
        s.not_others,
        s.history_empty,
        s.history_complete,
        s.future_incomplete,
        s.not_challenging,
    ]
}

#[test]
fn preset_selects_the_hand_checked_tracks() {
    let opts = BuildOptions::new(Preset::Iargoverse);
    assert_eq!(opts.target_rule(true), TargetRule::Incomplete);
    for (file, selected, expect) in [
        ("120.csv", vec!["001607", "001619"], [2, 2, 18, 19, 19, 3]),
        ("129.csv", vec!["028037"], [1, 2, 16, 12, 10, 1]),
        ("148.csv", vec![], [0, 2, 10, 7, 8, 2]),
        ("10.csv", vec!["079709"], [1, 2, 67, 0, 14, 17]),
    ] {
        let (scenes, stats) = build(file, &opts);
        assert_eq!(targets(&scenes), set(&selected), "{file}");
        assert_eq!(counts(&stats.selection), expect, "{file}");
        assert_eq!(
            stats.selection.examined(),
            stats.tracks,
            "{file}: every track counted once"
        );
        assert_eq!(stats.scenes, selected.len() as u64);
        // Real gaps, complete labels: nothing filled, history partly observed.
        for s in &scenes {
            assert_eq!(s.future_filled, 0);
            let obs: usize = s.observed[..opts.history_len]
                .iter()
                .map(|&o| usize::from(o))
                .sum();
            assert!(
                obs > 0 && obs < opts.history_len,
                "{file} {}: {obs}",
                s.rows[0]
            );
        }
    }
    // The missing-step counts of 120.csv's targets: 001607 misses 2 steps, 001619 13.
    let (scenes, stats) = build("120.csv", &opts);
    let mut expect = vec![0u64; 21];
    expect[2] = 1;
    expect[13] = 1;
    assert_eq!(stats.selection.missing_steps, expect);
    assert_eq!(
        stats.selection.share_histogram(20),
        [0, 1, 0, 0, 0, 0, 1, 0, 0, 0]
    );
    let s = scenes.iter().find(|s| s.rows[0] == id("001619")).unwrap();
    assert_eq!(s.observed[..20].iter().filter(|&&o| o == 1).count(), 7);
    // The AGENT is not a target under this preset (it is under argoverse).
    assert!(!targets(&scenes).contains(&id("001542")));
    let (sc, _) = build("120.csv", &BuildOptions::new(Preset::Argoverse));
    assert_eq!(targets(&sc), set(&["001542"]));
}

#[test]
fn thresholds_change_the_selection_as_documented() {
    let base = BuildOptions::new(Preset::Iargoverse);
    let with = |lat: f64, kmh: f64| BuildOptions {
        min_lateral_m: lat,
        min_speed_change_kmh: kmh,
        ..base.clone()
    };
    let sel = |file: &str, o: &BuildOptions| {
        let (sc, st) = build(file, o);
        (targets(&sc), st.selection)
    };
    // 001619's lateral 6.94 m: above 6.9, not above 7 (its speed change 13.3 < 20).
    assert_eq!(
        sel("120.csv", &with(6.9, 20.0)).0,
        set(&["001607", "001619"])
    );
    let (t, s) = sel("120.csv", &with(7.0, 20.0));
    assert_eq!(t, set(&["001607"]));
    assert_eq!(s.not_challenging, 4);
    // 001607's speed change 28.95 km/h: above 28.9, not above 29.
    assert_eq!(
        sel("120.csv", &with(5.0, 28.9)).0,
        set(&["001607", "001619"])
    );
    assert_eq!(sel("120.csv", &with(5.0, 29.0)).0, set(&["001619"]));
    // Speed only (lateral off), 13 km/h: 001607 28.95, 001611 15.14, 001628 13.70,
    // 001619 13.34 pass; 001621 4.39 does not.
    assert_eq!(
        sel("120.csv", &with(1e9, 13.0)).0,
        set(&["001607", "001611", "001619", "001628"])
    );
    // Lateral only, 1 m: 001607 1.82 and 001619 6.94 pass; 0.82, 0.52, 0.83 do not.
    assert_eq!(
        sel("120.csv", &with(1.0, 1e9)).0,
        set(&["001607", "001619"])
    );
    // Zero thresholds: every OTHERS track with real gaps and a complete future.
    let (t, s) = sel("120.csv", &with(0.0, 0.0));
    assert_eq!(t, set(&["001607", "001611", "001619", "001621", "001628"]));
    assert_eq!(s.not_challenging, 0);
    // The other rejections do not depend on the thresholds.
    assert_eq!(counts(&s)[1..5], [2, 18, 19, 19]);
    // A single observed history step (10.csv 079815): the speed change is the range
    // within the future (16.60 km/h), not the speed from a standstill.
    let (t, s) = sel("10.csv", &with(5.0, 16.5));
    assert!(
        t.contains(&id("079815")) && t.contains(&id("079794")),
        "{t:?}"
    );
    assert_eq!(s.heading_undefined, 1);
    let (t, _) = sel("10.csv", &with(5.0, 16.7));
    assert!(!t.contains(&id("079815")));
}

#[test]
fn prepare_records_the_selection_in_the_manifest() {
    let out = std::env::temp_dir().join(format!("mtft-iarg-{}", std::process::id()));
    let mut opts = PrepareOptions::new(
        vec![path("120.csv"), path("129.csv")],
        out.clone(),
        BuildOptions::new(Preset::Iargoverse),
    );
    opts.split = None;
    let report = prepare(&opts, &|_, _| {}).unwrap();
    assert_eq!(counts(&report.build.selection), [3, 4, 34, 31, 29, 4]);
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    let sel = &m["report"]["build"]["selection"];
    assert_eq!(sel["selected"], 3);
    assert_eq!(sel["not_challenging"], 4);
    assert_eq!(sel["history_empty"], 34);
    assert_eq!(m["builder"]["targets"], "incomplete");
    assert_eq!(m["builder"]["min_lateral_m"], 5.0);
    assert_eq!(m["builder"]["min_speed_change_kmh"], 20.0);
    let _ = std::fs::remove_dir_all(&out);
}

/// Any log with an object type works the same way. A hand-made 10 Hz CSV, 50 frames
/// (0-4.9 s: one prediction time, step 19 = 1.9 s, as Argoverse's 20th frame):
/// E (type AV): not OTHERS; G (car, frames 5-9 missing: 15 of 20 observed) moves at
/// 5 m/s along x and speeds up to 15 m/s after 1.9 s (a change of 36 km/h): selected;
/// C (car, same gap) keeps 5 m/s: not challenging; W (car, same gap) keeps 5 m/s but
/// drifts 0.3 m/step sideways in the future (9.0 m lateral by frame 49, the last future one, yet its future
/// longitudinal speed stays 5 m/s): selected; F (car, complete history): history
/// complete; P (car, from frame 25): not counted at all (without a dataset prediction
/// time, only tracks whose span reaches into the history window are examined).
#[test]
fn generic_logs_with_an_object_type() {
    let mut s = String::from("time,id,type,x,y\n");
    let x_g = |k: i32| {
        if k <= 19 {
            0.5 * k as f64
        } else {
            9.5 + 1.5 * (k - 19) as f64
        }
    };
    for k in 0..50 {
        let t = k as f64 / 10.0;
        s += &format!("{t},E,AV,{},50\n", 0.5 * k as f64);
        if !(5..=9).contains(&k) {
            s += &format!("{t},G,car,{},0\n", x_g(k));
            s += &format!("{t},C,car,{},10\n", 0.5 * k as f64);
            let y = if k > 19 { 0.3 * (k - 19) as f64 } else { 0.0 };
            s += &format!("{t},W,car,{},{}\n", 0.5 * k as f64, 20.0 + y);
        }
        s += &format!("{t},F,car,{},30\n", 0.5 * k as f64);
        if k >= 25 {
            s += &format!("{t},P,car,{},40\n", 0.5 * k as f64);
        }
    }
    let rec = recording_from_csv("iarg-generic", &s);
    let opts = BuildOptions::new(Preset::Iargoverse);
    let (scenes, stats) = build_scenes(&rec, &opts).unwrap();
    let t: BTreeSet<String> = targets(&scenes);
    assert_eq!(
        t,
        ["G", "W"]
            .iter()
            .map(|s| s.to_string())
            .collect::<BTreeSet<_>>()
    );
    assert_eq!(counts(&stats.selection), [2, 1, 0, 1, 0, 1]);
    assert_eq!(stats.selection.missing_steps[5], 2);
    // W's lateral displacement is 9.0 m: above 8.9, not above 9.1.
    let o = BuildOptions {
        min_lateral_m: 9.1,
        ..opts.clone()
    };
    let (sc, _) = build_scenes(&rec, &o).unwrap();
    assert_eq!(
        targets(&sc),
        ["G".to_string()].into_iter().collect::<BTreeSet<_>>()
    );
    let o = BuildOptions {
        min_lateral_m: 8.9,
        ..opts.clone()
    };
    assert_eq!(build_scenes(&rec, &o).unwrap().0.len(), 2);
    // G's speed change is 36 km/h.
    let o = BuildOptions {
        min_speed_change_kmh: 36.5,
        ..opts
    };
    let (sc, _) = build_scenes(&rec, &o).unwrap();
    assert_eq!(
        targets(&sc),
        ["W".to_string()].into_iter().collect::<BTreeSet<_>>()
    );
}

fn recording_from_csv(name: &str, text: &str) -> Recording {
    let dir = std::env::temp_dir().join(format!("mtft-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("log.csv");
    std::fs::write(&file, text).unwrap();
    let input = discover(&file, None).unwrap().remove(0);
    let rec = data::read_input(&input, &ReadOptions::default())
        .unwrap()
        .remove(0);
    let _ = std::fs::remove_dir_all(&dir);
    rec
}

/// The `challenging` rule drops the OTHERS and the gap tests. A hand-made 10 Hz CSV, 50
/// frames, one prediction time at frame 19; every track at 5 m/s along x until then:
/// E (type AV, complete history) speeds up to 15 m/s after frame 19 (36 km/h more);
/// H (car, complete history) does the same; G (car, frames 5-9 missing) too; F (car,
/// complete history) keeps 5 m/s. `incomplete` takes G alone (E is not OTHERS, H and F
/// have no gap); `challenging` takes E, G and H, and F is not challenging.
#[test]
fn the_challenging_rule_keeps_hard_tracks_with_or_without_gaps() {
    let x = |k: i32, faster: bool| {
        if k <= 19 || !faster {
            0.5 * k as f64
        } else {
            9.5 + 1.5 * (k - 19) as f64
        }
    };
    let mut s = String::from("time,id,type,x,y\n");
    for k in 0..50 {
        let t = k as f64 / 10.0;
        s += &format!("{t},E,AV,{},50\n", x(k, true));
        s += &format!("{t},H,car,{},20\n", x(k, true));
        if !(5..=9).contains(&k) {
            s += &format!("{t},G,car,{},0\n", x(k, true));
        }
        s += &format!("{t},F,car,{},30\n", x(k, false));
    }
    let rec = recording_from_csv("challenging", &s);
    let names = |ids: &[&str]| ids.iter().map(|s| s.to_string()).collect::<BTreeSet<_>>();
    let incomplete = BuildOptions::new(Preset::Iargoverse);
    let (sc, st) = build_scenes(&rec, &incomplete).unwrap();
    assert_eq!(targets(&sc), names(&["G"]));
    assert_eq!(counts(&st.selection), [1, 1, 0, 2, 0, 0]);
    let challenging = BuildOptions {
        targets: TargetRule::Challenging,
        ..incomplete
    };
    let (sc, st) = build_scenes(&rec, &challenging).unwrap();
    assert_eq!(targets(&sc), names(&["E", "G", "H"]));
    assert_eq!(counts(&st.selection), [3, 0, 0, 0, 0, 1]);
    assert_eq!(st.selection.missing_steps[0], 2);
    assert_eq!(st.selection.missing_steps[5], 1);
    assert_eq!("challenging".parse::<TargetRule>(), Ok(TargetRule::Challenging));
    assert_eq!(TargetRule::Challenging.to_string(), "challenging");
}
