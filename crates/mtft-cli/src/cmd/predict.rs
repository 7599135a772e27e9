//! `mtft predict`: a batch file in, predictions out.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mtft_core::{batch, Batch, Mtft};

use super::WeightArgs;

/// Predict the future of every scene's target in a batch file.
///
/// The input is a batch file (safetensors with `history` [N, L, 2], `observed` [N, L],
/// `scene_sizes` [B]); the output is a safetensors file with `prediction` [B, T, 2]
/// in metres, in each scene's frame (relative to its target's last observed position).
///
/// Example:
///   mtft predict --weights fixtures/tiny/tiny.safetensors \
///       --input fixtures/tiny/tiny_case.safetensors --output /tmp/pred.safetensors
#[derive(Debug, clap::Args)]
#[command(verbatim_doc_comment)]
pub struct Args {
    #[command(flatten)]
    pub weights: WeightArgs,
    /// Batch file of prepared scenes.
    #[arg(long, short = 'i', value_name = "FILE")]
    pub input: PathBuf,
    /// Where to write the predictions (written whole or not at all).
    #[arg(long, short = 'o', value_name = "FILE")]
    pub output: PathBuf,
}

pub fn run(args: Args) -> Result<()> {
    let model = Mtft::load(&args.weights.weights, &args.weights.options())
        .with_context(|| format!("loading weights {}", args.weights.weights.display()))?;
    let batch = Batch::read(&args.input)?;
    if let Some(preset) = batch.preset() {
        let preset = preset.with_context(|| format!("reading {}", args.input.display()))?;
        let expected = model.config().preset;
        if preset.rate_hz() != expected.rate_hz() || preset.is_highway() != expected.is_highway() {
            anyhow::bail!(
                "{} was prepared for the {preset} preset, but the weights are a {expected} model",
                args.input.display()
            );
        }
    }
    let started = std::time::Instant::now();
    let prediction = model
        .predict_batch(&batch)
        .with_context(|| format!("predicting {}", args.input.display()))?;
    let mut metadata = batch.metadata.clone();
    metadata.insert(batch::PRESET_KEY.into(), model.config().preset.to_string());
    metadata.insert("mtft.variant".into(), model.config().variant.to_string());
    batch::write_prediction(&args.output, &prediction, model.config().future_len, &metadata)?;
    eprintln!(
        "predicted {} scenes ({} vehicles) in {:.1} ms -> {}",
        batch.num_scenes(),
        batch.num_rows(),
        started.elapsed().as_secs_f64() * 1e3,
        args.output.display()
    );
    Ok(())
}
