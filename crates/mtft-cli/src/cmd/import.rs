//! `mtft import`: the authors' PyTorch checkpoint to a safetensors file.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mtft_core::{weights, Preset, Storage, Variant};

/// Convert a released PyTorch checkpoint (.pth state_dict of the FMSTF model) into a
/// safetensors file that records its preset, without Python.
///
/// The released checkpoints are FMSTF_54.pth (highd), FMSTF_50.pth (ngsim),
/// FMSTF_189.pth (argoverse) and FMSTF_176.pth (iargoverse). Every tensor is checked
/// by name and shape; the error names the first one that does not fit.
///
/// Example:
///   mtft import FMSTF_54.pth --preset highd -o highd.safetensors
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// The .pth file written by torch.save(model.state_dict()).
    pub checkpoint: PathBuf,
    /// The preset the checkpoint was trained for.
    #[arg(long)]
    pub preset: Preset,
    /// The variant (the released checkpoints are all mtft).
    #[arg(long, default_value = "mtft")]
    pub variant: Variant,
    /// Output safetensors file.
    #[arg(long, short = 'o', value_name = "FILE")]
    pub output: PathBuf,
    /// Store the weights as f16 (half the size; loading converts back to f32).
    #[arg(long)]
    pub f16: bool,
    /// Print nothing but errors.
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

pub fn run(args: Args) -> Result<()> {
    super::inputs::check_outputs(&[&args.checkpoint], &[("--output", &args.output)])?;
    let options = mtft_core::LoadOptions {
        preset: Some(args.preset),
        variant: Some(args.variant),
    };
    let (config, tensors) = weights::load(&args.checkpoint, &options)
        .with_context(|| format!("importing {}", args.checkpoint.display()))?;
    let mut extra = std::collections::BTreeMap::new();
    extra.insert(
        "mtft.imported_from".to_string(),
        args.checkpoint
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
    );
    let storage = if args.f16 { Storage::F16 } else { Storage::F32 };
    weights::save(&args.output, &tensors, &config, &extra, storage)?;
    if args.quiet {
        return Ok(());
    }
    eprintln!(
        "imported {} tensors ({} parameters, preset {}, D = {}) -> {}",
        tensors.len(),
        config.parameter_count(),
        config.preset,
        config.hidden,
        args.output.display()
    );
    Ok(())
}
