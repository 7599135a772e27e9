//! Mean latency of one preset at one batch size, for profiling:
//! `cargo run --release -p mtft-benches --example latency -- PRESET SCENES ITERATIONS [PATH [MODEL]]`
//! with PATH `predict` (the inference path users run, the default) or `graph` (the candle
//! forward pass training uses), and MODEL a checkpoint of that preset (say
//! `models/argoverse.safetensors`) instead of seeded f32 weights.
//! Threads: `RAYON_NUM_THREADS`.

use candle_core::Device;
use mtft_benches::{scenes, seeded_model};
use mtft_core::model::nn::Mode;
use mtft_core::{Config, LoadOptions, Mtft, Preset};

/// As the `mtft` binary and the Python module.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset: Preset = args
        .first()
        .map_or("argoverse", String::as_str)
        .parse()
        .expect("preset");
    let count: usize = args.get(1).map_or(1, |s| s.parse().expect("scenes"));
    let iterations: usize = args.get(2).map_or(100, |s| s.parse().expect("iterations"));
    let path = args.get(3).map_or("predict", String::as_str);
    let config = Config::preset(preset);
    let model = match args.get(4) {
        Some(file) => {
            let options = LoadOptions {
                preset: Some(preset),
                ..LoadOptions::default()
            };
            Mtft::load(file, &options).expect("checkpoint")
        }
        None => seeded_model(&config),
    };
    let batch = scenes(&config, count, 9, 0.3, 7);
    let inputs = model
        .inputs(&batch.history, &batch.observed, &batch.scene_sizes)
        .expect("inputs");
    let run = || match path {
        "predict" => {
            model.predict_batch(&batch).expect("predict");
        }
        "graph" => {
            Device::Cpu.with_context(|| model.forward(&inputs, &mut Mode::Eval).expect("forward"));
        }
        other => panic!("PATH is predict or graph, not {other}"),
    };
    run();
    // The best of 5 rounds: the least disturbed by whatever else the machine runs.
    let ms = (0..5)
        .map(|_| {
            let start = std::time::Instant::now();
            for _ in 0..iterations {
                run();
            }
            start.elapsed().as_secs_f64() * 1e3 / iterations as f64
        })
        .fold(f64::INFINITY, f64::min);
    println!(
        "{preset}, {count} scenes, {} threads, {path}: {ms:.3} ms per batch (best of 5 rounds)",
        rayon::current_num_threads()
    );
}
