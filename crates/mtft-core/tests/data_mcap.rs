//! The MCAP track schema: round trips CSV -> MCAP -> CSV, files the mcap crate's own
//! reader accepts, damaged files.

use std::path::{Path, PathBuf};

use mtft_core::data::readers::{generic, mcap};
use mtft_core::data::{self, discover, read_from_bytes, Format, ReadOptions, Recording};

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs")
}

fn read(path: &Path) -> Vec<Recording> {
    let input = discover(path, None).unwrap().remove(0);
    data::read_input(&input, &ReadOptions::default()).unwrap()
}

/// A recording's name, prediction time, frame period and tracks.
type Content = (String, Option<f64>, Option<f64>, Vec<data::Track>);

/// Tracks and the recording facts that survive a conversion (not the source, format or
/// read counts).
fn content(recs: &[Recording]) -> Vec<Content> {
    recs.iter()
        .map(|r| {
            (
                r.name.clone(),
                r.prediction_time,
                r.frame_period,
                r.tracks.clone(),
            )
        })
        .collect()
}

fn via_mcap(recs: &[Recording]) -> Vec<Recording> {
    let bytes = mcap::to_bytes(recs).unwrap();
    read_from_bytes(
        Format::Mcap,
        Path::new("x.mcap"),
        &bytes,
        &ReadOptions::default(),
    )
    .unwrap()
}

#[test]
fn csv_to_mcap_to_csv_round_trips_exactly() {
    for f in [
        "argoverse1/148.csv",
        "generic/jittered.csv",
        "highd/01_tracks.csv",
        "ngsim/combined.csv",
    ] {
        let recs = read(&logs().join(f));
        let back = via_mcap(&recs);
        assert_eq!(
            content(&back),
            content(&recs),
            "{f}: MCAP changed the tracks"
        );
        // And through the generic CSV: the same text twice, and the same tracks.
        let csv1 = generic::to_csv_string(&back);
        let again = read_from_bytes(
            Format::Csv,
            Path::new("y.csv"),
            csv1.as_bytes(),
            &ReadOptions::default(),
        )
        .unwrap();
        let csv2 = generic::to_csv_string(&via_mcap(&again));
        assert_eq!(csv1, csv2, "{f}: CSV -> MCAP -> CSV is not stable");
        let tracks = |r: &[Recording]| r.iter().map(|r| r.tracks.clone()).collect::<Vec<_>>();
        assert_eq!(tracks(&again), tracks(&recs), "{f}: the CSV lost something");
    }
}

#[test]
fn written_files_read_with_the_mcap_crate() {
    let recs = read(&logs().join("argoverse1/1.csv"));
    let bytes = mcap::to_bytes(&recs).unwrap();
    let mut frames = 0;
    let mut objects = 0;
    for m in ::mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        assert_eq!(m.channel.topic, mcap::TOPIC);
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(
            (schema.name.as_str(), schema.encoding.as_str()),
            (mcap::SCHEMA_NAME, "jsonschema")
        );
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        let t = v["timestamp"].as_f64().unwrap();
        assert_eq!(m.log_time, (t * 1e9) as u64);
        objects += v["objects"].as_array().unwrap().len();
        frames += 1;
    }
    assert_eq!(frames, 50);
    assert_eq!(objects, recs[0].num_samples());
    // The schema itself is valid JSON.
    let _: serde_json::Value = serde_json::from_str(mcap::SCHEMA_JSON).unwrap();
}

#[test]
fn truncated_file_keeps_what_came_before_and_says_where() {
    let recs = read(&logs().join("highd/01_tracks.csv"));
    // Small uncompressed chunks, so a cut leaves whole chunks before it.
    let bytes = mcap::to_bytes_with(&recs, None, Some(4096)).unwrap();
    let cut = bytes.len() / 2;
    let e = read_from_bytes(
        Format::Mcap,
        Path::new("cut.mcap"),
        &bytes[..cut],
        &ReadOptions::default(),
    )
    .unwrap_err();
    let msg = e.to_string();
    assert!(msg.starts_with("cut.mcap: byte offset "), "{msg}");
    assert!(msg.contains("truncated"), "{msg}");
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("cut.mcap");
    std::fs::write(&p, &bytes[..cut]).unwrap();
    let r = mcap::read_lenient(&p, &ReadOptions::default()).unwrap();
    let err = r.error.expect("an error saying where it stopped");
    let off = err.at.offset.unwrap();
    assert!(off > 0 && off <= cut as u64);
    assert!(r.messages > 0);
    let got = r.recordings[0].num_samples();
    assert!(got > 0 && got < recs[0].num_samples(), "{got}");
    // Every sample read is one of the originals.
    let orig = &recs[0];
    for t in &r.recordings[0].tracks {
        let o = orig.track(&t.id).unwrap();
        assert_eq!(&o.t[..t.len()], t.t.as_slice());
    }
    // The strict reader says how much it had read.
    let e = mcap::read(&p, &ReadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&format!("({} messages read before it)", r.messages)),
        "{e}"
    );
    // Cutting the end magic alone leaves every message readable, but the file is still
    // damaged: the strict reader says so, the lenient one keeps every message and warns.
    let e = read_from_bytes(
        Format::Mcap,
        Path::new("c.mcap"),
        &bytes[..bytes.len() - 8],
        &ReadOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("summary or footer"), "{e}");
    std::fs::write(&p, &bytes[..bytes.len() - 8]).unwrap();
    let r = mcap::read_lenient(&p, &ReadOptions::default()).unwrap();
    assert!(r.error.is_some());
    assert_eq!(r.recordings[0].num_samples(), orig.num_samples());
}

#[test]
fn bad_messages_name_their_offset_and_can_be_skipped() {
    // A hand-made file: one good frame, one with a string x, one good frame.
    let mut w = ::mcap::WriteOptions::new()
        .use_chunks(false)
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    let schema = w
        .add_schema(
            mcap::SCHEMA_NAME,
            "jsonschema",
            mcap::SCHEMA_JSON.as_bytes(),
        )
        .unwrap();
    let ch = w
        .add_channel(schema, mcap::TOPIC, "json", &Default::default())
        .unwrap();
    let other = w
        .add_channel(0, "/camera", "raw", &Default::default())
        .unwrap();
    let msgs = [
        r#"{"timestamp": 1.0, "objects": [{"id": 7, "x": 1.0, "y": 2.0, "type": "car"}]}"#,
        r#"{"timestamp": 1.1, "objects": [{"id": 7, "x": "far", "y": 2.0}]}"#,
        r#"{"timestamp": 1.2, "objects": [{"id": "7", "x": 1.5, "y": null}, {"id": 8, "x": 0, "y": 0, "lane": 2}]}"#,
    ];
    for (i, m) in msgs.iter().enumerate() {
        let header = ::mcap::records::MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: i as u64,
            publish_time: 0,
        };
        w.write_to_known_channel(&header, m.as_bytes()).unwrap();
        let header = ::mcap::records::MessageHeader {
            channel_id: other,
            ..header
        };
        w.write_to_known_channel(&header, b"\x00\x01").unwrap();
    }
    w.finish().unwrap();
    let bytes = w.into_inner().into_inner();
    let e = read_from_bytes(
        Format::Mcap,
        Path::new("m.mcap"),
        &bytes,
        &ReadOptions::default(),
    )
    .unwrap_err();
    let msg = e.to_string();
    assert!(msg.starts_with("m.mcap: byte offset "), "{msg}");
    assert!(
        msg.contains("message 1 is not a valid mtft.TrackFrame"),
        "{msg}"
    );
    let opts = ReadOptions {
        skip_bad_rows: true,
        ..ReadOptions::default()
    };
    let r = read_from_bytes(Format::Mcap, Path::new("m.mcap"), &bytes, &opts).unwrap();
    let rec = &r[0];
    assert_eq!(rec.stats.bad_rows, 1);
    assert_eq!(rec.stats.ignored_messages, 3);
    assert_eq!(rec.stats.non_finite, 1, "y: null is a missing observation");
    let t7 = rec.track("7").unwrap();
    assert_eq!((t7.t.clone(), t7.kind.as_str()), (vec![1.0], "car"));
    assert_eq!(rec.track("8").unwrap().lane, vec![2]);
}

#[test]
fn not_mcap_and_no_track_messages() {
    let e = read_from_bytes(
        Format::Mcap,
        Path::new("n.mcap"),
        b"hello",
        &ReadOptions::default(),
    )
    .unwrap_err();
    assert_eq!(
        e.to_string(),
        "n.mcap: byte offset 0: not an MCAP file (no MCAP magic at the start)"
    );
    let w = ::mcap::WriteOptions::new()
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    let mut w = w;
    w.finish().unwrap();
    let bytes = w.into_inner().into_inner();
    let e = read_from_bytes(
        Format::Mcap,
        Path::new("e.mcap"),
        &bytes,
        &ReadOptions::default(),
    )
    .unwrap_err();
    assert!(
        e.to_string().contains("no `mtft.TrackFrame` messages"),
        "{e}"
    );
}

/// An MCAP file of the given `mtft.TrackFrame` JSON messages.
fn frames_file(msgs: &[&str]) -> Vec<u8> {
    let mut w = ::mcap::WriteOptions::new()
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    let schema = w
        .add_schema(
            mcap::SCHEMA_NAME,
            "jsonschema",
            mcap::SCHEMA_JSON.as_bytes(),
        )
        .unwrap();
    let ch = w
        .add_channel(schema, mcap::TOPIC, "json", &Default::default())
        .unwrap();
    for (i, m) in msgs.iter().enumerate() {
        let header = ::mcap::records::MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: i as u64,
            publish_time: 0,
        };
        w.write_to_known_channel(&header, m.as_bytes()).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

#[test]
fn frames_without_objects_are_not_called_malformed() {
    let bytes = frames_file(&[
        r#"{"timestamp": 1.0, "objects": []}"#,
        r#"{"timestamp": 1.1, "objects": []}"#,
    ]);
    let e = read_from_bytes(
        Format::Mcap,
        Path::new("f.mcap"),
        &bytes,
        &ReadOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(e.starts_with("f.mcap: no position to use"), "{e}");
    assert!(e.contains("0 malformed"), "{e}");
    assert!(!e.contains("all malformed"), "{e}");
}
