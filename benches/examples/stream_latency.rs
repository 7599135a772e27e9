//! Per-frame latency of live forecasting: 50 vehicles at 10 Hz, every vehicle forecast
//! after every frame (`stream::Forecaster`, as `mtft stream` runs it).
//!
//! `cargo run --release -p mtft-benches --example stream_latency -- [FRAMES [ROUNDS [MODEL...]]]`
//! MODEL: a weights file (default `models/argoverse.safetensors`, the shipped default) or
//! a baseline (cv, kf-cv, kf-ca). The models take turns, one round of FRAMES frames each
//! (after a warm-up of one history window), so that the machine's slow spells fall on
//! all of them. Per model and round: the median (p50) and 99th percentile (p99) of the
//! time from a frame's arrival to its forecast, and the share of frames forecast within
//! the 100 ms between two frames (whether it keeps up). Threads: `RAYON_NUM_THREADS`.

use std::time::Instant;

use mtft_core::baselines::BaselineKind;
use mtft_core::data::scene::BuildOptions;
use mtft_core::eval::Predictor;
use mtft_core::stream::{Forecaster, StreamOptions};
use mtft_core::{LoadOptions, Mtft, Preset};

/// As the `mtft` binary and the Python module.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

const VEHICLES: usize = 50;
const RATE_HZ: f64 = 10.0;

/// Frame `f` of a five-lane road: 50 vehicles 12 m apart per lane at 20-30 m/s, each
/// speeding up and slowing down over a minute, 5 % of samples dropped (deterministic).
fn frame(f: usize) -> (Vec<String>, Vec<[f64; 2]>) {
    let t = f as f64 / RATE_HZ;
    let mut ids = Vec::with_capacity(VEHICLES);
    let mut xy = Vec::with_capacity(VEHICLES);
    for v in 0..VEHICLES {
        if (v * 7919 + f * 104_729) % 20 == 0 {
            continue;
        }
        let lane = v % 5;
        let base = (v / 5) as f64 * 12.0;
        let speed = 25.0;
        let wobble = 3.0 * (t / 60.0 * std::f64::consts::TAU + v as f64).sin();
        ids.push(format!("{v}"));
        xy.push([base + speed * t + wobble, lane as f64 * 3.7]);
    }
    (ids, xy)
}

fn predictor(spec: &str) -> Predictor {
    match spec.parse::<BaselineKind>() {
        Ok(kind) => Predictor::Baseline {
            kind,
            rate_hz: Preset::Argoverse.rate_hz(),
        },
        Err(_) => {
            let options = LoadOptions {
                preset: Some(Preset::Argoverse),
                ..LoadOptions::default()
            };
            Predictor::Model {
                name: spec.to_string(),
                model: Box::new(Mtft::load(spec, &options).expect("weights")),
            }
        }
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let frames: usize = args.first().map_or(300, |s| s.parse().expect("FRAMES"));
    let rounds: usize = args.get(1).map_or(3, |s| s.parse().expect("ROUNDS"));
    let specs: Vec<String> = if args.len() > 2 {
        args[2..].to_vec()
    } else {
        vec!["models/argoverse.safetensors".into()]
    };
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|c| {
            c.lines()
                .find(|l| l.starts_with("model name"))
                .map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string())
        })
        .unwrap_or_default();
    println!(
        "{VEHICLES} vehicles at {RATE_HZ} Hz, every vehicle forecast each frame; {frames} frames x {rounds} rounds; CPU {cpu}, {} threads",
        rayon::current_num_threads()
    );
    let mut results: Vec<Vec<(f64, f64, f64, f64)>> = vec![Vec::new(); specs.len()];
    let mut forecasters: Vec<Forecaster> = specs
        .iter()
        .map(|s| {
            let build = BuildOptions::new(Preset::Argoverse);
            Forecaster::new(vec![predictor(s)], StreamOptions::new(build)).expect("forecaster")
        })
        .collect();
    let warm = BuildOptions::new(Preset::Argoverse).history_len;
    // Each model streams its own copy of the road, continuing where its last round ended.
    let mut next = vec![0usize; specs.len()];
    for round in 0..rounds {
        for (m, fc) in forecasters.iter_mut().enumerate() {
            let skip = if round == 0 { warm } else { 0 };
            for _ in 0..skip {
                let (ids, xy) = frame(next[m]);
                fc.update(next[m] as f64 / RATE_HZ, &ids, &xy)
                    .expect("frame");
                next[m] += 1;
            }
            let mut ms = Vec::with_capacity(frames);
            let mut targets = 0usize;
            for _ in 0..frames {
                let (ids, xy) = frame(next[m]);
                let start = Instant::now();
                fc.update(next[m] as f64 / RATE_HZ, &ids, &xy)
                    .expect("frame");
                let f = fc.forecast(None).expect("forecast").expect("a frame");
                ms.push(start.elapsed().as_secs_f64() * 1e3);
                targets += f.predictions.scenes.len();
                next[m] += 1;
            }
            ms.sort_by(f64::total_cmp);
            let within = ms.iter().filter(|&&v| v < 1e3 / RATE_HZ).count() as f64 / frames as f64;
            let (p50, p99) = (percentile(&ms, 0.5), percentile(&ms, 0.99));
            println!(
                "round {} {}: p50 {p50:.1} ms, p99 {p99:.1} ms, max {:.1} ms, {:.0} % within 100 ms, {:.1} targets per frame",
                round + 1,
                specs[m],
                ms[ms.len() - 1],
                within * 100.0,
                targets as f64 / frames as f64
            );
            results[m].push((p50, p99, ms[ms.len() - 1], within));
        }
    }
    for (m, r) in results.iter().enumerate() {
        let range = |f: fn(&(f64, f64, f64, f64)) -> f64| {
            let lo = r.iter().map(f).fold(f64::INFINITY, f64::min);
            let hi = r.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
            (lo, hi)
        };
        let (a, b) = range(|x| x.0);
        let (c, d) = range(|x| x.1);
        let (e, g) = range(|x| x.3);
        println!(
            "{}: p50 {a:.1}-{b:.1} ms, p99 {c:.1}-{d:.1} ms over {} rounds; within 100 ms: {:.0}-{:.0} % of frames; keeps up: {}",
            specs[m],
            r.len(),
            e * 100.0,
            g * 100.0,
            if r.iter().all(|x| x.1 < 100.0) { "yes" } else { "no" }
        );
    }
}
