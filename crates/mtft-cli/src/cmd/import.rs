//! `mtft import`: the authors' PyTorch checkpoint to a safetensors file.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mtft_core::{weights, Preset, Variant};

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
    #[command(flatten)]
    pub out: super::WeightsOutput,
}

pub fn run(args: Args) -> Result<()> {
    super::inputs::check_outputs(&[&args.checkpoint], &[("--output", &args.out.output)])?;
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
    let storage = args.out.storage();
    weights::save(&args.out.output, &tensors, &config, &extra, storage)?;
    if args.out.quiet {
        return Ok(());
    }
    eprintln!(
        "imported {} tensors ({} parameters, preset {}, D = {}) -> {}",
        tensors.len(),
        config.parameter_count(),
        config.preset,
        config.hidden,
        args.out.output.display()
    );
    Ok(())
}
