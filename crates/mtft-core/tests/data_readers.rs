//! The track-log readers on real Argoverse files and on hand-made files in the highD,
//! NGSIM, INTERACTION and generic layouts (fixtures/logs/, made by make_synthetic.py).

use std::path::{Path, PathBuf};

use mtft_core::data::readers::{argoverse, highd};
use mtft_core::data::{self, detect_format, discover, read_from_bytes, Format, ReadOptions, FEET};

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs")
}

fn opts() -> ReadOptions {
    ReadOptions::default()
}

fn skipping() -> ReadOptions {
    ReadOptions {
        skip_bad_rows: true,
        ..ReadOptions::default()
    }
}

fn read_one(path: &Path) -> data::Recording {
    let input = discover(path, None).unwrap().remove(0);
    let mut r = data::read_input(&input, &opts()).unwrap();
    assert_eq!(r.len(), 1);
    r.remove(0)
}

#[test]
fn argoverse_real_sequence() {
    let path = logs().join("argoverse1/1.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    let rec = read_one(&path);
    assert_eq!(rec.format, Format::Argoverse);
    assert_eq!(rec.stats.rows as usize, text.lines().count() - 1);
    assert_eq!(rec.num_samples(), text.lines().count() - 1);
    let agents: Vec<_> = rec.tracks.iter().filter(|t| t.target).collect();
    assert_eq!(agents.len(), 1);
    assert_eq!(agents[0].kind, "AGENT");
    assert_eq!(agents[0].len(), 50);
    // The 20th distinct timestamp of the file.
    let mut ts: Vec<f64> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    ts.sort_by(f64::total_cmp);
    ts.dedup();
    assert_eq!(rec.prediction_time, Some(ts[19]));
    let av = rec.track("00000000-0000-0000-0000-000000000000").unwrap();
    assert_eq!(av.kind, "AV");
    assert_eq!(av.x[0], 2661.0156381377387);
}

#[test]
fn argoverse_gap_is_a_gap_in_the_raw_track() {
    let rec = read_one(&logs().join("argoverse1/148.csv"));
    let t = rec.track("00000000-0000-0000-0000-000000075361").unwrap();
    let mut ts: Vec<f64> = rec.tracks.iter().flat_map(|t| t.t.clone()).collect();
    ts.sort_by(f64::total_cmp);
    ts.dedup();
    // Present at timestamps 0-5, absent at 6-8, back from 9.
    for (i, &time) in ts.iter().enumerate().take(20) {
        assert_eq!(t.t.contains(&time), !(6..=8).contains(&i), "timestamp {i}");
    }
}

#[test]
fn a_bad_argoverse_cell_names_file_line_and_column() {
    let path = logs().join("argoverse1/1.csv");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    lines[7] = lines[7].replacen(",PIT", "", 1);
    let mut cells: Vec<String> = lines[4].split(',').map(str::to_string).collect();
    cells[3] = "12.5.3".into();
    lines[4] = cells.join(",");
    let bad = lines.join("\n");
    let e = read_from_bytes(
        Format::Argoverse,
        Path::new("seq.csv"),
        bad.as_bytes(),
        &opts(),
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "seq.csv:5:4 (column `X`): not a number: `12.5.3`"
    );
    // Skipping: the malformed row is counted, the short row 8 is fine (CITY_NAME unused).
    let r = read_from_bytes(
        Format::Argoverse,
        Path::new("seq.csv"),
        bad.as_bytes(),
        &skipping(),
    )
    .unwrap();
    assert_eq!(r[0].stats.bad_rows, 1);
    assert_eq!(r[0].num_samples(), text.lines().count() - 2);
    assert!(r[0].stats.bad_row_examples[0].starts_with("seq.csv:5:4"));
}

#[test]
fn highd_centres_lanes_and_directions() {
    let rec = read_one(&logs().join("highd/01_tracks.csv"));
    assert_eq!(rec.format, Format::Highd);
    assert_eq!(rec.name, "01");
    assert_eq!(rec.frame_period, Some(1.0 / 25.0));
    let v1 = rec.track("1").unwrap();
    // Corner (47.75, 23.5) + (4.5/2, 2/2).
    assert_eq!((v1.x[0], v1.y[0]), (50.0, 24.5));
    assert_eq!(v1.t[0], 1.0 / 25.0);
    assert_eq!(v1.direction, 2);
    assert_eq!(v1.axes, highd::AXES_TOWARDS_PLUS_X);
    assert_eq!(v1.lane[0], 6);
    assert_eq!(v1.size, Some([4.5, 2.0]));
    assert_eq!(v1.kind, "Car");
    let v5 = rec.track("5").unwrap();
    assert_eq!(v5.direction, 1);
    assert_eq!(v5.axes, highd::AXES_TOWARDS_MINUS_X);
    // Vehicle 3 misses frames 101..=110.
    let v3 = rec.track("3").unwrap();
    assert_eq!(v3.len(), 290);
    assert!(!v3.t.iter().any(|&t| (t * 25.0 - 105.0).abs() < 1e-9));
    assert_eq!(rec.track("6").unwrap().t[0], 26.0 / 25.0);
}

#[test]
fn a_skipped_highd_meta_row_is_counted_with_the_tracks_rows() {
    let dir = tempfile::tempdir().unwrap();
    for f in ["01_tracks.csv", "01_recordingMeta.csv"] {
        std::fs::copy(logs().join("highd").join(f), dir.path().join(f)).unwrap();
    }
    // Vehicle 2's driving direction is damaged.
    let meta = std::fs::read_to_string(logs().join("highd/01_tracksMeta.csv")).unwrap();
    let damaged = meta.replacen(
        "\n2,4.5,2.0,1,300,300,Car,2,",
        "\n2,4.5,2.0,1,300,300,Car,9,",
        1,
    );
    assert_ne!(damaged, meta);
    std::fs::write(dir.path().join("01_tracksMeta.csv"), damaged).unwrap();
    let tracks = dir.path().join("01_tracks.csv");
    let e = highd::read(&tracks, &opts()).unwrap_err().to_string();
    assert!(e.contains("01_tracksMeta.csv:3"), "{e}");
    let rec = highd::read(&tracks, &skipping()).unwrap();
    assert!(rec.track("2").is_none());
    let vehicle_2_rows = std::fs::read_to_string(&tracks)
        .unwrap()
        .lines()
        .filter(|l| l.split(',').nth(1) == Some("2"))
        .count() as u64;
    // The meta row, then each of vehicle 2's rows in the tracks file.
    assert_eq!(rec.stats.bad_rows, 1 + vehicle_2_rows, "{:?}", rec.stats);
    assert!(rec.stats.bad_row_examples[0].contains("01_tracksMeta.csv:3"));
}

#[test]
fn highd_without_its_meta_file_says_which() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(
        logs().join("highd/01_tracks.csv"),
        dir.path().join("01_tracks.csv"),
    )
    .unwrap();
    std::fs::copy(
        logs().join("highd/01_recordingMeta.csv"),
        dir.path().join("01_recordingMeta.csv"),
    )
    .unwrap();
    let e = highd::read(&dir.path().join("01_tracks.csv"), &opts())
        .unwrap_err()
        .to_string();
    assert!(e.contains("01_tracksMeta.csv does not exist"), "{e}");
    // A meta file given alone is refused with advice.
    let e = discover(&dir.path().join("01_recordingMeta.csv"), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("give the recording's XX_tracks.csv"), "{e}");
}

#[test]
fn ngsim_text_in_feet_becomes_metres() {
    let rec = read_one(&logs().join("ngsim/trajectories-0400-0415.txt"));
    assert_eq!(rec.format, Format::Ngsim);
    assert_eq!(rec.tracks.len(), 6);
    let v11 = rec.track("11").unwrap();
    assert_eq!(v11.len(), 200);
    assert_eq!(v11.t[0], 1113433136.1);
    assert!((v11.x[0] - 18.0 * FEET).abs() < 1e-12);
    assert!((v11.y[1] - 105.0 * FEET).abs() < 1e-12);
    assert_eq!(v11.lane[0], 2);
    assert!((v11.size.unwrap()[0] - 15.0 * FEET).abs() < 1e-12);
    assert_eq!(rec.track("13").unwrap().len(), 190);
    assert_eq!(rec.track("14").unwrap().kind, "1");
}

#[test]
fn ngsim_combined_csv_splits_locations_and_drops_duplicates() {
    let input = discover(&logs().join("ngsim/combined.csv"), None)
        .unwrap()
        .remove(0);
    let recs = data::read_input(&input, &opts()).unwrap();
    let names: Vec<&str> = recs.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["combined#i-80", "combined#us-101"]);
    for r in &recs {
        assert_eq!(r.stats.duplicates, 20);
        assert_eq!(r.tracks.len(), 2);
        assert!(r.tracks.iter().all(|t| t.len() == 100));
    }
}

#[test]
fn ngsim_errors_name_the_column() {
    let text = std::fs::read_to_string(logs().join("ngsim/trajectories-0400-0415.txt")).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    lines[2] = "11 3 200 1113433136300 18";
    let bad = lines.join("\n");
    let e =
        read_from_bytes(Format::Ngsim, Path::new("t.txt"), bad.as_bytes(), &opts()).unwrap_err();
    assert_eq!(
        e.to_string(),
        "t.txt:3:6 (column `Local_Y`): the row has 5 fields, expected 18"
    );
}

#[test]
fn interaction_and_generic() {
    let rec = read_one(&logs().join("interaction/vehicle_tracks_000.csv"));
    assert_eq!(rec.format, Format::Interaction);
    let t = rec.track("2").unwrap();
    assert_eq!((t.t[1], t.y[1]), (0.1, 955.6));
    assert_eq!(t.size, Some([4.6, 1.9]));

    let rec = read_one(&logs().join("generic/jittered.csv"));
    assert_eq!(rec.format, Format::Csv);
    assert_eq!(rec.stats.duplicates, 1);
    assert_eq!(rec.stats.non_finite, 1);
    let a = rec.track("car-a").unwrap();
    assert_eq!(a.len(), 60);
    assert_eq!(
        a.x[40], 40.0,
        "the first of two rows at the same time is kept"
    );
    assert_eq!(rec.track("car-b").unwrap().len(), 59);
}

#[test]
fn detection_of_every_fixture() {
    let cases = [
        ("argoverse1/10.csv", Format::Argoverse),
        ("highd/01_tracks.csv", Format::Highd),
        ("ngsim/trajectories-0400-0415.txt", Format::Ngsim),
        ("ngsim/combined.csv", Format::Ngsim),
        ("interaction/vehicle_tracks_000.csv", Format::Interaction),
        ("generic/jittered.csv", Format::Csv),
    ];
    for (f, fmt) in cases {
        assert_eq!(detect_format(&logs().join(f)).unwrap(), fmt, "{f}");
    }
    // A folder: natural order, meta files folded into their tracks file.
    let inputs = discover(&logs(), None).unwrap();
    let names: Vec<String> = inputs
        .iter()
        .map(|i| i.path.strip_prefix(logs()).unwrap().display().to_string())
        .collect();
    assert_eq!(
        names,
        [
            "argoverse1/1.csv",
            "argoverse1/10.csv",
            "argoverse1/148.csv",
            "argoverse1/240.csv",
            "generic/jittered.csv",
            "highd/01_tracks.csv",
            "interaction/vehicle_tracks_000.csv",
            "ngsim/combined.csv",
            "ngsim/trajectories-0400-0415.txt",
        ]
    );
    // Forcing a wrong reader gives that reader's error, naming what it missed.
    let e = data::read_input(
        &data::Input {
            path: logs().join("generic/jittered.csv"),
            format: Format::Argoverse,
        },
        &opts(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("jittered.csv:1") && e.contains("no TIMESTAMP column"),
        "{e}"
    );
}

#[test]
fn empty_header_only_and_unusable_files_say_so() {
    let p = Path::new("x.csv");
    for fmt in [
        Format::Csv,
        Format::Argoverse,
        Format::Ngsim,
        Format::Interaction,
        Format::Mcap,
    ] {
        let e = read_from_bytes(fmt, p, b"", &opts())
            .unwrap_err()
            .to_string();
        assert_eq!(e, "x.csv: the file is empty", "{fmt}");
    }
    let e = read_from_bytes(
        Format::Argoverse,
        p,
        b"TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n",
        &opts(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no data rows"), "{e}");
    let e = read_from_bytes(
        Format::Argoverse,
        p,
        b"TIMESTAMP,TRACK_ID,OBJECT_TYPE,X,Y,CITY_NAME\n1,a,AGENT,NaN,1,PIT\n2,a,AGENT,inf,1,PIT\n",
        &opts(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("no usable track"), "{e}");
    let e = read_from_bytes(Format::Csv, p, b"time,id,x,y\nq,a,1,1\n", &skipping())
        .unwrap_err()
        .to_string();
    assert!(e.contains("all malformed and skipped"), "{e}");
    let _ = argoverse::OBSERVED_FRAMES;
}
