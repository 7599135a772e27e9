//! Speed of the track-log pipeline (`mtft prepare` as a library call), printed as a table.
//!
//! ```text
//! (the 2,927 dev Argoverse sequences unpacked to /tmp/mtft-data)
//! cargo bench -p mtft-benches --bench prepare    # or: cargo bench --workspace --bench prepare
//! ```
//!
//! Cases:
//! * every Argoverse sequence in `$MTFT_ARGOVERSE_DIR` (default `/tmp/mtft-data/argoverse1`;
//!   skipped with a note when absent), preset argoverse;
//! * a synthetic 1,000,000-row NGSIM file in the 18-column text layout (written once to
//!   the temp folder by [`write_ngsim`], deterministic), preset ngsim, with the default
//!   stride of 1 s and with every 5 Hz step as a prediction time.
//!
//! Each case runs once after a warm-up read of its files (the page cache is warm, as in
//! a second run). Peak memory is the process's VmHWM, reset before each case through
//! `/proc/self/clear_refs` (Linux).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// As the `mtft` binary and the Python module.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use mtft_core::data::prepare::{prepare, PrepareOptions};
use mtft_core::data::scene::BuildOptions;
use mtft_core::rng::SplitMix64;
use mtft_core::Preset;

/// Writes `rows` NGSIM rows (18 columns, whitespace, feet, 10 Hz): vehicles enter six
/// lanes at random headways, drive 1,600 ft at 40-60 ft/s with small speed noise; 2% of
/// them are occluded for one second.
fn write_ngsim(path: &Path, rows: usize) -> std::io::Result<usize> {
    let mut rng = SplitMix64::new(80);
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut written = 0usize;
    let mut vid = 0u64;
    let mut lane_clock = [0.0f64; 6];
    let t0 = 1_113_433_136_100u64;
    'outer: loop {
        for (lane, clock) in lane_clock.iter_mut().enumerate() {
            vid += 1;
            *clock += 1.2 + 2.0 * rng.next_unit();
            let start = (*clock * 10.0).round() as u64;
            let v = 40.0 + 20.0 * rng.next_unit();
            let frames = (1600.0 / v * 10.0) as u64;
            let occluded = rng.below(50) == 0;
            let gap_at = rng.below(frames.max(1));
            let x = 6.0 + 12.0 * lane as f64;
            let mut y = 0.0;
            for f in 0..frames {
                y += v / 10.0 + 0.2 * (rng.next_unit() - 0.5);
                if occluded && (gap_at..gap_at + 10).contains(&f) {
                    continue;
                }
                let frame = start + f;
                writeln!(
                    out,
                    "{vid} {frame} {frames} {} {x:.3} {y:.3} {:.3} {:.3} 15.0 6.0 2 {v:.2} 0.00 {} 0 0 0.00 0.00",
                    t0 + frame * 100,
                    6_042_000.0 + x,
                    2_133_000.0 + y,
                    lane + 1
                )?;
                written += 1;
                if written >= rows {
                    break 'outer;
                }
            }
        }
    }
    out.flush()?;
    Ok(written)
}

fn reset_peak() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

fn peak_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn warm(path: &Path) {
    if path.is_dir() {
        if let Ok(entries) = std::fs::read_dir(path) {
            for e in entries.flatten() {
                let _ = std::fs::read(e.path());
            }
        }
    } else {
        let _ = std::fs::read(path);
    }
}

struct Row {
    case: String,
    inputs: usize,
    rows: u64,
    scenes: u64,
    seconds: f64,
    peak: Option<f64>,
    target: &'static str,
}

fn run(case: &str, input: PathBuf, build: BuildOptions, target: &'static str, out: &Path) -> Row {
    warm(&input);
    reset_peak();
    let opts = PrepareOptions::new(vec![input], out.to_path_buf(), build);
    let start = Instant::now();
    let r = prepare(&opts, &|_, _| {}).expect("prepare");
    let seconds = start.elapsed().as_secs_f64();
    Row {
        case: case.to_string(),
        inputs: r.inputs,
        rows: r.rows,
        scenes: r.build.scenes,
        seconds,
        peak: peak_mib(),
        target,
    }
}

fn main() {
    // `cargo bench` passes --bench; `cargo test --benches` passes nothing useful: run
    // only under `cargo bench`.
    if !std::env::args().any(|a| a == "--bench") {
        println!("prepare bench: run with `cargo bench --bench prepare`");
        return;
    }
    let tmp = std::env::temp_dir().join("mtft-bench-prepare");
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let mut rows = Vec::new();
    let argo = std::env::var_os("MTFT_ARGOVERSE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/tmp/mtft-data/argoverse1"));
    if argo.is_dir() {
        rows.push(run(
            "Argoverse 1 dev sequences",
            argo,
            BuildOptions::new(Preset::Argoverse),
            "< 20 s",
            &tmp.join("out-argoverse"),
        ));
    } else {
        println!(
            "note: {} not found: unpack the Argoverse dev sequences there (or set MTFT_ARGOVERSE_DIR)",
            argo.display()
        );
    }
    let ngsim = tmp.join("ngsim-1m.txt");
    let n = 1_000_000;
    let lines = std::fs::read(&ngsim)
        .map(|b| b.iter().filter(|&&c| c == b'\n').count())
        .unwrap_or(0);
    if lines != n {
        let t = Instant::now();
        let w = write_ngsim(&ngsim, n).expect("write the NGSIM file");
        println!(
            "wrote {w} NGSIM rows to {} in {:.1} s",
            ngsim.display(),
            t.elapsed().as_secs_f64()
        );
    }
    rows.push(run(
        "NGSIM 1M rows, stride 1 s",
        ngsim.clone(),
        BuildOptions::new(Preset::Ngsim),
        "< 5 s",
        &tmp.join("out-ngsim"),
    ));
    rows.push(run(
        "NGSIM 1M rows, every 5 Hz step",
        ngsim,
        BuildOptions {
            stride: Some(1),
            ..BuildOptions::new(Preset::Ngsim)
        },
        "-",
        &tmp.join("out-ngsim-all"),
    ));
    println!();
    println!("threads: {} (RAYON_NUM_THREADS to change)", rayon_threads());
    println!("| case | inputs | rows | scenes | seconds | rows/s | peak RSS MiB | target |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for r in rows {
        println!(
            "| {} | {} | {} | {} | {:.2} | {:.0} | {} | {} |",
            r.case,
            r.inputs,
            r.rows,
            r.scenes,
            r.seconds,
            r.rows as f64 / r.seconds,
            r.peak.map_or("-".to_string(), |p| format!("{p:.0}")),
            r.target
        );
    }
}

fn rayon_threads() -> String {
    std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| {
        std::thread::available_parallelism().map_or("?".into(), |n| n.get().to_string())
    })
}
