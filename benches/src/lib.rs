//! Inputs shared by the benchmarks.

use candle_core::{DType, Device};
use candle_nn::VarBuilder;
use mtft_core::rng::SplitMix64;
use mtft_core::{weights, Batch, Config, Mtft};

/// The model of `config` at a seeded initialisation (latency does not depend on the
/// weights' values).
pub fn seeded_model(config: &Config) -> Mtft {
    let init = weights::init(config, 0).expect("init");
    Mtft::new(
        VarBuilder::from_tensors(init, DType::F32, &Device::Cpu),
        config,
    )
    .expect("model")
}

/// `count` scenes of `vehicles` rows each: straight tracks at random speeds and
/// offsets in the target's frame, each history step missing with probability `missing`
/// (the target's last step always observed). Seeded, so every run sees the same input.
pub fn scenes(config: &Config, count: usize, vehicles: usize, missing: f64, seed: u64) -> Batch {
    let (l, t) = (config.history_len, config.future_len);
    let mut rng = SplitMix64::new(seed);
    let mut b = Batch {
        history_len: l,
        future_len: t,
        future: Some(Vec::with_capacity(count * t * 2)),
        ..Batch::default()
    };
    for _ in 0..count {
        for row in 0..vehicles {
            let speed = 0.5 + 2.5 * rng.next_unit();
            let (ox, oy) = if row == 0 {
                (0.0, 0.0)
            } else {
                (rng.next_unit() * 60.0 - 30.0, rng.next_unit() * 12.0 - 6.0)
            };
            for j in 0..l {
                let k = j as f64 - (l - 1) as f64;
                b.history.extend([(ox + speed * k) as f32, oy as f32]);
                let last_target_step = row == 0 && j == l - 1;
                b.observed
                    .push(u8::from(last_target_step || rng.next_unit() >= missing));
            }
        }
        if let Some(f) = b.future.as_mut() {
            f.extend((1..=t).flat_map(|j| [j as f32, 0.0]));
        }
        b.scene_sizes.push(vehicles);
    }
    b
}
