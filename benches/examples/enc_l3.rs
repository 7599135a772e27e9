//! `enc_l3`'s product (argoverse: 3200 -> 1600) at several row counts, one thread:
//! the panel kernel (`mtft_core::panels`, what `predict` uses) against one gemm call on
//! the plain `[in, out]` weights, with the caches flushed by a 64 MB sweep before each
//! call (in a forward pass the encoder runs in between):
//! `cargo run --release -p mtft-benches --example enc_l3`

use mtft_core::matmul::{matmul, Mat, MatMut};
use mtft_core::panels::Panels;

fn main() {
    let (inputs, outputs) = (3200, 1600);
    let w_t: Vec<f32> = (0..inputs * outputs)
        .map(|i| (i % 7) as f32 * 0.1 - 0.3)
        .collect();
    let weight: Vec<f32> = (0..outputs * inputs)
        .map(|i| (i / inputs + (i % inputs) * outputs) % 7)
        .map(|v| v as f32 * 0.1 - 0.3)
        .collect(); // the same matrix as w_t, as [outputs, inputs]
    let panels = Panels::new(&weight, inputs, outputs);
    let mut sweep = vec![1.0f32; 16 << 20];
    println!("rows | panels ms | gemm ms (best of 10, cold caches)");
    for rows in [1, 9, 18, 36, 48, 72, 96] {
        let x: Vec<f32> = (0..rows * inputs).map(|i| (i % 13) as f32 * 0.1).collect();
        let mut y = vec![0.0f32; rows * outputs];
        let mut best = [f64::INFINITY; 2];
        for _ in 0..10 {
            for (which, best) in best.iter_mut().enumerate() {
                sweep.iter_mut().for_each(|v| *v += 1.0);
                let start = std::time::Instant::now();
                if which == 0 {
                    panels.accumulate(&x, rows, 0..panels.panels(), &mut y);
                } else {
                    matmul(
                        MatMut::new(&mut y, rows, outputs, outputs),
                        Mat::new(&x, rows, inputs, inputs),
                        Mat::new(&w_t, inputs, outputs, outputs),
                        true,
                    );
                }
                *best = best.min(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!("{rows:4} | {:9.3} | {:7.3}", best[0], best[1]);
    }
    std::hint::black_box(&sweep);
}
