//! `mtft convert` as a user runs it: CSV -> MCAP -> CSV, prepare from MCAP, damaged MCAP.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn run(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_mtft"))
        .args(args)
        .output()
        .expect("run mtft")
}

fn logs() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/logs")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn convert_csv_to_mcap_and_back() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("t.mcap");
    let csv = dir.path().join("t.csv");
    let o = run(&[
        "convert",
        logs().join("argoverse1/148.csv").to_str().unwrap(),
        mcap.to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert!(o.status.success(), "{stderr}");
    assert!(
        stderr.contains("(argoverse) ->") && stderr.contains("(mcap)"),
        "{stderr}"
    );
    let o = run(&["convert", mcap.to_str().unwrap(), csv.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o).1);
    let csv2 = dir.path().join("t2.csv");
    let mcap2 = dir.path().join("t2.mcap");
    let mcap3 = dir.path().join("t3.mcap");
    assert!(
        run(&["convert", csv.to_str().unwrap(), mcap2.to_str().unwrap()])
            .status
            .success()
    );
    assert!(
        run(&["convert", mcap2.to_str().unwrap(), csv2.to_str().unwrap()])
            .status
            .success()
    );
    assert!(
        std::fs::read(&csv).unwrap() == std::fs::read(&csv2).unwrap(),
        "CSV -> MCAP -> CSV changed the CSV"
    );
    // The same input always gives the same MCAP bytes.
    assert!(
        run(&["convert", csv.to_str().unwrap(), mcap3.to_str().unwrap()])
            .status
            .success()
    );
    assert!(
        std::fs::read(&mcap2).unwrap() == std::fs::read(&mcap3).unwrap(),
        "CSV -> MCAP is not deterministic"
    );
    // Prepare from the MCAP gives the same scene as from the original CSV.
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    for (input, out) in [(logs().join("argoverse1/148.csv"), &a), (mcap.clone(), &b)] {
        let o = run(&[
            "prepare",
            input.to_str().unwrap(),
            "--preset",
            "argoverse",
            "-o",
            out.to_str().unwrap(),
            "--split",
            "none",
            "-q",
        ]);
        assert!(o.status.success(), "{}", text(&o).1);
    }
    let ba = mtft_core::Batch::read(a.join("all.safetensors")).unwrap();
    let bb = mtft_core::Batch::read(b.join("all.safetensors")).unwrap();
    assert_eq!(
        (&ba.history, &ba.observed, &ba.future),
        (&bb.history, &bb.observed, &bb.future)
    );
    assert_eq!(ba.metadata["mtft.row_ids"], bb.metadata["mtft.row_ids"]);
    // A truncated MCAP: an error with the offset, or the messages before it with --skip-bad-rows.
    let bytes = std::fs::read(&mcap).unwrap();
    let cut = dir.path().join("cut.mcap");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let o = run(&[
        "convert",
        cut.to_str().unwrap(),
        dir.path().join("c.csv").to_str().unwrap(),
    ]);
    let (_, stderr) = text(&o);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr.contains("cut.mcap: byte offset"), "{stderr}");
    assert!(!dir.path().join("c.csv").exists());
    let o = run(&[
        "convert",
        cut.to_str().unwrap(),
        dir.path().join("c.csv").to_str().unwrap(),
        "--skip-bad-rows",
    ]);
    let (_, stderr) = text(&o);
    // One zstd chunk holds everything: nothing comes before the damage, so it still fails.
    if o.status.success() {
        assert!(stderr.contains("warning:"), "{stderr}");
    } else {
        assert!(stderr.contains("byte offset"), "{stderr}");
    }
    // Unknown output extension: a usage error.
    let o = run(&[
        "convert",
        csv.to_str().unwrap(),
        dir.path().join("x.bin").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(text(&o).1.contains("--to mcap or --to csv"));
}
