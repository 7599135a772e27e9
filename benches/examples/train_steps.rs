//! Training steps as `mtft train` takes them (gather, hiding, rotation, forward, backward,
//! Adam), timed one by one, for profiling and for `benches/compare_pytorch.py --train`:
//! `cargo run --release -p mtft-benches --example train_steps -- PRESET BATCH STEPS [SCENES]`
//! with SCENES a batch file with futures (say the train split of `mtft prepare`), else
//! seeded scenes of 9 vehicles. Prints one JSON line: the milliseconds of each step (the
//! first, which allocates the optimiser's moments, included). Threads: `RAYON_NUM_THREADS`.

use std::time::Instant;

use mtft_benches::scenes;
use mtft_core::train::{TrainOptions, Trainer};
use mtft_core::{Batch, Config, Preset};

/// As the `mtft` binary.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    // As `mtft train`.
    mtft_core::train::candle_ops_on_calling_thread();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let preset: Preset = args
        .first()
        .map_or("argoverse", String::as_str)
        .parse()
        .expect("preset");
    let batch_size: usize = args.get(1).map_or(8, |s| s.parse().expect("batch size"));
    let steps: usize = args.get(2).map_or(10, |s| s.parse().expect("steps"));
    let config = Config::preset(preset);
    let data = match args.get(3) {
        Some(path) => Batch::read(path).expect("scenes"),
        None => scenes(&config, batch_size * steps.min(16), 9, 0.3, 7),
    };
    let mut options = TrainOptions::released(&config);
    options.batch_size = batch_size;
    options.learning_rate = 1e-4;
    options.epoch_scenes = Some(batch_size);
    let mut trainer = Trainer::new(&config, options).expect("trainer");
    let mut times = Vec::with_capacity(steps);
    for _ in 0..steps {
        let start = Instant::now();
        trainer
            .train_epoch(&data, &mut |_, _, _| {})
            .expect("training step");
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    let list: Vec<String> = times.iter().map(|t| format!("{t:.3}")).collect();
    println!("{{\"step_ms\": [{}]}}", list.join(", "));
}
