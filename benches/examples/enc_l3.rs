//! `enc_l3`'s product (argoverse: 3200 -> 1600) at several row counts, one thread:
//! the panel kernel (`mtft_core::infer::panels`, what `predict` uses) with f32 panels and with
//! f16 panels (weights that are all f16 values, as in the shipped checkpoints), against
//! one gemm call on the plain `[in, out]` weights, with the caches flushed by a 64 MB sweep
//! before each call (in a forward pass the encoder runs in between):
//! `cargo run --release -p mtft-benches --example enc_l3`

use mtft_core::infer::panels::Panels;
use mtft_core::matmul::{matmul, Mat, MatMut};

fn main() {
    let (inputs, outputs) = (3200, 1600);
    // [outputs, inputs] and the same matrix as [inputs, outputs] for gemm; steps of 0.1
    // are not f16 values, steps of 0.125 are (so those panels are held as f16).
    let matrices = |step: f32| {
        let value = |o: usize, i: usize| ((o + i * outputs) % 7) as f32 * step - 3.0 * step;
        let weight: Vec<f32> = (0..outputs * inputs)
            .map(|j| value(j / inputs, j % inputs))
            .collect();
        let w_t: Vec<f32> = (0..inputs * outputs)
            .map(|j| value(j % outputs, j / outputs))
            .collect();
        (Panels::new(&weight, inputs, outputs), w_t)
    };
    let (single, w_t) = matrices(0.1);
    let (half, _) = matrices(0.125);
    assert!(!single.is_half());
    println!(
        "f16 panels: {}",
        if half.is_half() {
            "yes"
        } else {
            "no (they need AVX-512)"
        }
    );
    let mut sweep = vec![1.0f32; 16 << 20];
    println!("rows | f32 panels ms | f16 panels ms | gemm ms (best of 10, cold caches)");
    for rows in [1, 2, 5, 9, 12, 13, 18, 36, 48, 72, 96] {
        let x: Vec<f32> = (0..rows * inputs).map(|i| (i % 13) as f32 * 0.1).collect();
        let mut y = vec![0.0f32; rows * outputs];
        let mut best = [f64::INFINITY; 3];
        for _ in 0..10 {
            for (which, best) in best.iter_mut().enumerate() {
                sweep.iter_mut().for_each(|v| *v += 1.0);
                let start = std::time::Instant::now();
                match which {
                    0 => single.accumulate(&x, rows, 0..single.panels(), &mut y),
                    1 => half.accumulate(&x, rows, 0..half.panels(), &mut y),
                    _ => matmul(
                        MatMut::new(&mut y, rows, outputs, outputs),
                        Mat::new(&x, rows, inputs, inputs),
                        Mat::new(&w_t, inputs, outputs, outputs),
                        true,
                    ),
                }
                *best = best.min(start.elapsed().as_secs_f64() * 1e3);
            }
        }
        println!(
            "{rows:4} | {:13.3} | {:13.3} | {:7.3}",
            best[0], best[1], best[2]
        );
    }
    std::hint::black_box(&sweep);
}
