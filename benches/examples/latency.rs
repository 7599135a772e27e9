//! Mean forward latency of one preset at one batch size, for profiling
//! (`perf record cargo run --release --example latency -- argoverse 1 200`).

use candle_core::Device;
use mtft_benches::{scenes, seeded_model};
use mtft_core::nn::Mode;
use mtft_core::{Config, Preset};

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
    let config = Config::preset(preset);
    let model = seeded_model(&config);
    let batch = scenes(&config, count, 9, 0.3, 7);
    let inputs = model
        .inputs(&batch.history, &batch.observed, &batch.scene_sizes)
        .expect("inputs");
    let run =
        || Device::Cpu.with_context(|| model.forward(&inputs, &mut Mode::Eval).expect("forward"));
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
        "{preset}, {count} scenes, {} threads: {ms:.3} ms per forward (best of 5 rounds)",
        candle_core::utils::get_num_threads()
    );
}
