//! gemm at the shapes of a training step's encoder, one thread, for choosing how each
//! product is laid out: `cargo run --release -p mtft-benches --example gemm_shapes [VEHICLES]`
//! (a chunk's vehicles, default 32: a batch of 8 argoverse scenes on 2 threads). Prints the
//! milliseconds and GFLOP/s of each product, `enc_l3`'s in both orientations.

use std::time::Instant;

use mtft_core::matmul::{matmul, Mat, MatMut};

/// Times `c += a b` with `a [m, k]` and `b [k, n]`, each stored as given or transposed.
fn time(name: &str, (m, k, n): (usize, usize, usize), a_transposed: bool, b_transposed: bool) {
    let a = vec![0.5f32; m * k];
    let b = vec![0.25f32; k * n];
    let mut c = vec![0.0f32; m * n];
    let flop = 2.0 * (m * k * n) as f64;
    let reps = (2e9 / flop).max(3.0) as usize;
    let mut run = || {
        let a = match a_transposed {
            true => Mat::new(&a, k, m, m).t(),
            false => Mat::new(&a, m, k, k),
        };
        let b = match b_transposed {
            true => Mat::new(&b, n, k, k).t(),
            false => Mat::new(&b, k, n, n),
        };
        matmul(MatMut::new(&mut c, m, n, n), a, b, true);
    };
    run();
    let start = Instant::now();
    for _ in 0..reps {
        run();
    }
    let s = start.elapsed().as_secs_f64() / reps as f64;
    println!(
        "{name:28} {m:5} x {k:5} x {n:5}: {:8.3} ms {:6.1} GFLOP/s",
        s * 1e3,
        flop / s / 1e9
    );
}

fn main() {
    let vehicles: usize = std::env::args()
        .nth(1)
        .map_or(32, |s| s.parse().expect("vehicles"));
    let (steps, cells, d, hd) = (vehicles * 20, vehicles * 100, 128, 640);
    time("W_Q forward", (steps, d, hd), false, true);
    time("Linear1 forward", (cells, d, 2 * d), false, true);
    time("Linear2 forward", (cells, 2 * d, d), false, true);
    time("enc_l2 forward", (steps, hd, d), false, true);
    time("W_Q weight gradient", (hd, steps, d), true, false);
    time("Linear1 weight gradient", (2 * d, cells, d), true, false);
    time("Linear2 input gradient", (cells, d, 2 * d), false, false);
    time("W_Q input gradient", (steps, hd, d), false, false);
    time("enc_l3 forward x W^T", (vehicles, 3200, 1600), false, true);
    time("enc_l3 forward W x^T", (1600, 3200, vehicles), false, true);
    time(
        "enc_l3 weight gradient",
        (1600, vehicles, 3200),
        true,
        false,
    );
    time(
        "enc_l3 input gradient dy W",
        (vehicles, 1600, 3200),
        false,
        false,
    );
    time(
        "enc_l3 input gradient W^T dy^T",
        (3200, 1600, vehicles),
        true,
        false,
    );
}
