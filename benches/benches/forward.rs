//! Forward latency of the model (issue 7), through `Mtft::predict` (the inference path
//! users run; `examples/latency.rs` also times the candle graph training uses): the highd
//! preset (L = 15, T = 25) and the argoverse preset (L = 20, T = 30), batches of 1, 8, 32
//! and 256 scenes of 9 vehicles each with 30 % of the history missing. Weights are a
//! seeded initialisation (latency does not depend on their values). The thread count
//! (RAYON_NUM_THREADS, default all cores) is part of each benchmark's name.
//!
//!   cargo bench -p mtft-benches --bench forward          # or: cargo bench --workspace
//!   RAYON_NUM_THREADS=1 cargo bench --workspace --bench forward

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use mtft_benches::{scenes, seeded_model};
use mtft_core::{Config, Preset};

/// As the `mtft` binary and the Python module.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn forward(c: &mut Criterion) {
    let threads = rayon::current_num_threads();
    for preset in [Preset::Highd, Preset::Argoverse] {
        let config = Config::preset(preset);
        let model = seeded_model(&config);
        let mut group = c.benchmark_group(format!("forward/{preset}/{threads}-threads"));
        group.sample_size(10);
        for scenes_per_batch in [1usize, 8, 32, 256] {
            let batch = scenes(&config, scenes_per_batch, 9, 0.3, 7);
            group.throughput(Throughput::Elements(scenes_per_batch as u64));
            group.bench_with_input(
                BenchmarkId::new("scenes", scenes_per_batch),
                &batch,
                |b, batch| b.iter(|| model.predict_batch(batch).expect("predict")),
            );
        }
        group.finish();
    }
}

criterion_group!(benches, forward);
criterion_main!(benches);
