pub mod convert;
pub mod eval;
pub mod import;
pub mod info;
pub mod inputs;
pub mod plot;
pub mod predict;
pub mod prepare;
pub mod train;

use mtft_core::{LoadOptions, Preset, Variant};

/// Flags shared by every command that loads weights.
#[derive(Debug, clap::Args)]
pub struct WeightArgs {
    /// Weights: a safetensors file written by mtft, or the authors' PyTorch checkpoint
    /// (.pth, e.g. FMSTF_54.pth).
    #[arg(long, short = 'w', value_name = "FILE")]
    pub weights: std::path::PathBuf,
    /// Preset of weights whose file does not record it (imported .pth files):
    /// highd, ngsim, argoverse or iargoverse.
    #[arg(long, value_name = "PRESET")]
    pub preset: Option<Preset>,
    /// Variant of weights whose file does not record it: mtft, m-tf or v-tf.
    #[arg(long, value_name = "VARIANT")]
    pub variant: Option<Variant>,
}

impl WeightArgs {
    pub fn options(&self) -> LoadOptions {
        LoadOptions {
            preset: self.preset,
            variant: self.variant,
        }
    }
}
