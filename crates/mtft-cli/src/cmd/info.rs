//! `mtft info`: what a weight file or batch file holds.

use std::path::PathBuf;

use anyhow::Result;
use mtft_core::{weights, Batch};

use super::WeightArgs;

/// Describe a weight file (its config and tensors) or, with --batch, a batch file.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// A weight file.
    #[command(flatten)]
    pub weights: Option<WeightArgs>,
    /// A batch file instead of weights.
    #[arg(long, value_name = "FILE", conflicts_with = "weights")]
    pub batch: Option<PathBuf>,
}

pub fn run(args: Args) -> Result<()> {
    if let Some(path) = args.batch {
        let b = Batch::read(&path)?;
        println!("{}: {} scenes, {} vehicles, L = {}, T = {}", path.display(), b.num_scenes(), b.num_rows(), b.history_len, b.future_len);
        let observed = b.observed.iter().filter(|&&o| o == 1).count();
        println!("observed history steps: {observed} of {}", b.observed.len());
        for (k, v) in &b.metadata {
            println!("  {k} = {}", truncate(v));
        }
        return Ok(());
    }
    let Some(w) = args.weights else {
        anyhow::bail!("give --weights FILE or --batch FILE");
    };
    let (config, tensors) = weights::load(&w.weights, &w.options())?;
    println!("{}: {} model, preset {}, L = {}, T = {}, D = {}, H = {}", w.weights.display(), config.variant, config.preset, config.history_len, config.future_len, config.hidden, config.heads);
    println!("{} tensors, {} parameters", tensors.len(), config.parameter_count());
    for (name, shape) in config.tensor_shapes() {
        if tensors.contains_key(&name) {
            println!("  {name} {shape:?}");
        }
    }
    Ok(())
}

fn truncate(s: &str) -> String {
    if s.chars().count() > 100 {
        format!("{}...", s.chars().take(100).collect::<String>())
    } else {
        s.to_string()
    }
}
