//! Diagnostic (not a benchmark): how much the model's intermediate features vary across
//! the scenes of a batch file. `cargo run --release --example probe -- W.safetensors B.safetensors`
use candle_core::{Device, Tensor};
use mtft_core::model::nn::Mode;
use mtft_core::{Batch, LoadOptions, Mtft};

fn spread(name: &str, t: &Tensor) {
    // Std over rows, averaged over features; and the mean absolute value.
    let v = t.flatten_from(1).unwrap();
    let std = v
        .broadcast_sub(&v.mean_keepdim(0).unwrap())
        .unwrap()
        .sqr()
        .unwrap()
        .mean(0)
        .unwrap()
        .sqrt()
        .unwrap()
        .mean_all()
        .unwrap();
    let mag = v.abs().unwrap().mean_all().unwrap();
    println!(
        "{name:>10}: std across rows {:.3e}, mean |x| {:.3e}",
        std.to_scalar::<f32>().unwrap(),
        mag.to_scalar::<f32>().unwrap()
    );
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let model = Mtft::load(&args[0], &LoadOptions::default()).unwrap();
    let mut b = Batch::read(&args[1]).unwrap();
    if model.config().align_heading {
        mtft_core::model::heading::align(
            &mut b.history,
            &b.observed,
            &b.scene_sizes,
            b.history_len,
            None,
        );
    }
    let inputs = model
        .inputs(&b.history, &b.observed, &b.scene_sizes)
        .unwrap();
    let out = Device::Cpu
        .with_context(|| model.forward(&inputs, &mut Mode::Eval))
        .unwrap();
    spread("history", &inputs.history);
    let targets: Vec<u32> = b.scene_ranges().iter().map(|r| r.start as u32).collect();
    let rows = Tensor::new(targets.as_slice(), &Device::Cpu).unwrap();
    spread(
        "target history",
        &inputs.history.index_select(&rows, 0).unwrap(),
    );
    spread("e_temp", &out.e_temp);
    spread("target e_temp", &out.e_temp.index_select(&rows, 0).unwrap());
    spread("v_tar", &out.v_tar);
    spread("prediction", &out.prediction);
}
