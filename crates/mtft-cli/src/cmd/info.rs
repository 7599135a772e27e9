//! `mtft info`: what a weight file or batch file holds.

use std::path::PathBuf;

use std::io::Write;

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
    // writeln! rather than println!: a closed pipe (`mtft info ... | head`) is an error
    // main treats as a clean exit, where println! would panic.
    let mut out = std::io::stdout().lock();
    if let Some(path) = args.batch {
        let b = Batch::read(&path)?;
        writeln!(
            out,
            "{}: {} scenes, {} vehicles, L = {}, T = {}",
            path.display(),
            b.num_scenes(),
            b.num_rows(),
            b.history_len,
            b.future_len
        )?;
        let observed = b.observed.iter().filter(|&&o| o == 1).count();
        writeln!(
            out,
            "observed history steps: {observed} of {}",
            b.observed.len()
        )?;
        for (k, v) in &b.metadata {
            writeln!(out, "  {k} = {}", truncate(v))?;
        }
        return Ok(());
    }
    let Some(w) = args.weights else {
        anyhow::bail!("give --weights FILE or --batch FILE");
    };
    let (config, tensors) = weights::load(&w.weights, &w.options())?;
    writeln!(
        out,
        "{}: {} model, preset {}, L = {}, T = {}, D = {}, H = {}",
        w.weights.display(),
        config.variant,
        config.preset,
        config.history_len,
        config.future_len,
        config.hidden,
        config.heads
    )?;
    writeln!(
        out,
        "{} tensors, {} parameters",
        tensors.len(),
        config.parameter_count()
    )?;
    for (name, shape) in config.tensor_shapes() {
        if tensors.contains_key(&name) {
            writeln!(out, "  {name} {shape:?}")?;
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
