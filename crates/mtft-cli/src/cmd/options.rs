//! `mtft options`: the forecast options a weight file records, set without training.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mtft_core::baselines::BaselineKind;
use mtft_core::{weights, Storage};

/// Set the options that act around a trained network in every forecast from a weight
/// file: re-centring on the target's last observed position, the mirror mean, the
/// baseline for still targets. They change no weight, so a file can get the options of
/// another (the members of an ensemble, say) without training again; `mtft train`
/// records them the same way (--origin, --mirror-average, --still-baseline). The
/// weights and the training record are copied as they are; options not given keep the
/// file's value.
///
/// Example:
///   mtft options wide.safetensors --recentre on --still-baseline kf-cv -o wide-live.safetensors
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// A weight file of one network written by mtft (its config is in the file).
    pub weights: PathBuf,
    /// Re-centre every scene on its target's last observed position before the network
    /// (on or off).
    #[arg(long, value_name = "ON|OFF", value_parser = on_off)]
    pub recentre: Option<bool>,
    /// Forecast the mean over the scene and its mirror image, two passes (on or off).
    #[arg(long, value_name = "ON|OFF", value_parser = on_off)]
    pub mirror_average: Option<bool>,
    /// Forecast a target slower than 0.5 m/s over its history by this baseline (cv,
    /// kf-cv or kf-ca), or by the network (none).
    #[arg(long, value_name = "BASELINE|none", value_parser = still_rule)]
    pub still_baseline: Option<StillRule>,
    /// Output safetensors file.
    #[arg(long, short = 'o', value_name = "FILE")]
    pub output: PathBuf,
    /// Print nothing but errors.
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

fn on_off(s: &str) -> std::result::Result<bool, String> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("{s:?}: give on or off")),
    }
}

/// `--still-baseline`: a baseline, or none.
#[derive(Clone, Copy, Debug)]
pub struct StillRule(Option<BaselineKind>);

fn still_rule(s: &str) -> std::result::Result<StillRule, String> {
    if s == "none" {
        return Ok(StillRule(None));
    }
    s.parse::<BaselineKind>()
        .map(|b| StillRule(Some(b)))
        .map_err(|e| format!("{e}; or none"))
}

pub fn run(args: Args) -> Result<()> {
    super::inputs::check_outputs(&[&args.weights], &[("--output", &args.output)])?;
    let metadata = weights::metadata(&args.weights)?;
    if !metadata.contains_key(weights::CONFIG_KEY) {
        anyhow::bail!(
            "{}: the file records no config (`mtft.config`); `mtft import` writes one",
            args.weights.display()
        );
    }
    let (mut config, tensors) = weights::load(&args.weights, &Default::default())
        .with_context(|| format!("reading {}", args.weights.display()))?;
    if let Some(on) = args.recentre {
        config.recentre = on;
    }
    if let Some(on) = args.mirror_average {
        config.mirror_average = on;
    }
    if let Some(StillRule(rule)) = args.still_baseline {
        config.still_baseline = rule;
    }
    let extra = metadata
        .into_iter()
        .filter(|(k, _)| {
            ![
                weights::CONFIG_KEY,
                weights::VARIANT_KEY,
                mtft_core::batch::PRESET_KEY,
            ]
            .contains(&k.as_str())
        })
        .collect();
    // f16 weights stay f16.
    let storage = if stored_f16(&args.weights)? {
        Storage::F16
    } else {
        Storage::F32
    };
    weights::save(&args.output, &tensors, &config, &extra, storage)?;
    if !args.quiet {
        eprintln!(
            "recentre {}, mirror_average {}, still_baseline {} -> {}",
            config.recentre,
            config.mirror_average,
            config
                .still_baseline
                .map(|b| b.to_string())
                .unwrap_or_else(|| "none".into()),
            args.output.display()
        );
    }
    Ok(())
}

/// Whether the file stores its weights as f16 (`enc_l1.weight`, a weight every network has).
fn stored_f16(path: &std::path::Path) -> Result<bool> {
    let bytes = mtft_core::files::read_regular(path)?;
    let st = safetensors::SafeTensors::deserialize(&bytes)?;
    Ok(st
        .tensor("enc_l1.weight")
        .map(|t| t.dtype() == safetensors::Dtype::F16)
        .unwrap_or(false))
}
