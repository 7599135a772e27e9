pub mod convert;
pub mod ensemble;
pub mod eval;
pub mod import;
pub mod info;
pub mod inputs;
pub mod live;
pub mod options;
pub mod plot;
pub mod predict;
pub mod prepare;
pub mod stream;
pub mod train;

use std::path::PathBuf;

use mtft_core::{LoadOptions, Preset, Storage, Variant};

/// The weight flags of every command that loads a model (predict, eval, info).
#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// Weights: a safetensors file written by mtft, or the authors' PyTorch checkpoint
    /// (.pth, e.g. FMSTF_54.pth). predict and eval default to models/PRESET.safetensors,
    /// looked up in $MTFT_MODELS, ./models and the models folder of the installation.
    #[arg(long, short = 'w', value_name = "FILE")]
    pub weights: Option<PathBuf>,
    /// Preset: highd, ngsim, argoverse or iargoverse; needed for weights whose file does
    /// not record it (imported .pth files). Default: the one the weights record; predict
    /// and eval then take the input's (highD logs: highd; NGSIM: ngsim; Argoverse,
    /// INTERACTION, CSV and MCAP: argoverse, or highd for MCAP tracks with a driving
    /// direction).
    #[arg(long, value_name = "PRESET")]
    pub preset: Option<Preset>,
    /// Variant of weights whose file does not record it: mtft, m-tf or v-tf.
    #[arg(long, value_name = "VARIANT")]
    pub variant: Option<Variant>,
}

impl ModelArgs {
    /// The load options of these flags, with `preset` in place of --preset.
    pub fn options_with(&self, preset: Option<Preset>) -> LoadOptions {
        LoadOptions {
            preset,
            variant: self.variant,
        }
    }

    pub fn options(&self) -> LoadOptions {
        self.options_with(self.preset)
    }
}

/// The output flags of the commands that write a weight file (import, ensemble).
#[derive(Debug, clap::Args)]
pub struct WeightsOutput {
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

impl WeightsOutput {
    pub fn storage(&self) -> Storage {
        if self.f16 {
            Storage::F16
        } else {
            Storage::F32
        }
    }
}
