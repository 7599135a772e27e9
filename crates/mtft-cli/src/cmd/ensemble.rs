//! `mtft ensemble`: several weight files joined into one, whose forecast is the mean of
//! theirs.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, Result};
use mtft_core::weights::{self, member_prefix, Network};
use mtft_core::{LoadOptions, Preset};

/// Join weight files into one ensemble file: every forecast from it is the step-by-step
/// mean of the networks' forecasts, each with the options its file records (re-centring,
/// mirror averaging, the still rule). Networks trained apart err apart, so the mean errs
/// less than each, at the cost of running them all.
///
/// The networks must share the preset, L and T; they may differ in width. An input that
/// is itself an ensemble adds all its networks. Each network keeps its training record.
/// `--single-pass` on predict, eval and stream runs the first network alone, one pass.
/// `-m NAME=A+B` averages the same files without joining them.
///
/// Example:
///   mtft ensemble small.safetensors wide.safetensors -o both.safetensors
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// Two or more weight files, the first first (its config is the one `mtft info`
    /// shows first).
    #[arg(required = true, num_args = 2.., value_name = "WEIGHTS")]
    pub weights: Vec<PathBuf>,
    /// The preset of inputs whose file does not record it (imported .pth files).
    #[arg(long, value_name = "PRESET")]
    pub preset: Option<Preset>,
    #[command(flatten)]
    pub out: super::WeightsOutput,
}

pub fn run(args: Args) -> Result<()> {
    let inputs: Vec<&std::path::Path> = args.weights.iter().map(PathBuf::as_path).collect();
    super::inputs::check_outputs(&inputs, &[("--output", &args.out.output)])?;
    let options = LoadOptions {
        preset: args.preset,
        variant: None,
    };
    // (network, its own metadata, the file it came from)
    let mut networks: Vec<(Network, BTreeMap<String, String>, String)> = Vec::new();
    for path in &args.weights {
        let loaded = weights::load_networks(path, &options)
            .with_context(|| format!("reading {}", path.display()))?;
        let metadata = weights::metadata(path)?;
        let count = loaded.len();
        for (k, network) in loaded.into_iter().enumerate() {
            networks.push((
                network,
                own_metadata(&metadata, k, count),
                path.display().to_string(),
            ));
        }
    }
    if networks.len() > weights::MAX_NETWORKS {
        return Err(super::inputs::usage(anyhow::anyhow!(
            "{} networks in all; one file holds at most {}",
            networks.len(),
            weights::MAX_NETWORKS
        )));
    }
    let first = networks[0].0 .0.clone();
    for ((config, _), _, file) in &networks[1..] {
        weights::fits(&first, config)
            .map_err(|reason| anyhow::anyhow!("{file}: {reason} ({})", networks[0].2))?;
    }
    let sources: Vec<String> = args
        .weights
        .iter()
        .map(|p| {
            p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    networks[0].1.insert(
        "mtft.ensemble.sources".into(),
        serde_json::to_string(&sources)?,
    );
    let parts: Vec<_> = networks
        .iter()
        .map(|((config, tensors), extra, _)| (tensors, config, extra))
        .collect();
    let storage = args.out.storage();
    weights::save_networks(&args.out.output, &parts, storage)?;
    if !args.out.quiet {
        let widths: Vec<String> = networks
            .iter()
            .map(|((c, _), _, _)| format!("D = {}", c.hidden))
            .collect();
        eprintln!(
            "joined {} networks ({}, preset {}) -> {}",
            networks.len(),
            widths.join(", "),
            first.preset,
            args.out.output.display()
        );
    }
    Ok(())
}

/// Network `k`'s own metadata in a file of `count` networks (its training record, for
/// example), without its config, which the ensemble file writes anew.
fn own_metadata(
    metadata: &BTreeMap<String, String>,
    k: usize,
    count: usize,
) -> BTreeMap<String, String> {
    let written = [
        weights::CONFIG_KEY,
        weights::VARIANT_KEY,
        weights::MEMBERS_KEY,
        mtft_core::batch::PRESET_KEY,
        "mtft.ensemble.sources",
    ];
    let prefix = member_prefix(k);
    metadata
        .iter()
        .filter_map(|(key, value)| {
            let own = if k == 0 {
                // The first network's keys are those of no further network.
                (!(1..count).any(|j| key.starts_with(&member_prefix(j)))).then_some(key.as_str())
            } else {
                key.strip_prefix(&prefix)
            }?;
            (!written.contains(&own)).then(|| (own.to_string(), value.clone()))
        })
        .collect()
}
