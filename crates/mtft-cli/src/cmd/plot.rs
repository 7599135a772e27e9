//! `mtft plot`: draw a predictions JSON file (from `mtft predict -o x.json`) as SVG.

use std::path::PathBuf;

use anyhow::{Context, Result};
use mtft_core::output::plot::{self, PlotOptions};
use mtft_core::output::Predictions;

use super::inputs;

/// Draw predictions as an SVG image: history, ground truth and each model's path.
///
/// One panel per scene: the target's observed history (grey), its real future where
/// known (green, dashed) and each model's prediction, in the log's frame and units.
/// (`mtft predict --plot` draws the same and adds the neighbours.)
///
/// Example:
///   mtft predict -i fixtures/logs/highd/01_tracks.csv --model cv,kf-ca -o p.json
///   mtft plot p.json -o p.svg --targets 1,7
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// Predictions written by `mtft predict -o FILE.json`.
    #[arg(value_name = "PREDICTIONS.json")]
    pub input: PathBuf,
    /// The SVG file to write (`-`: stdout).
    #[arg(long, short = 'o', value_name = "FILE.svg")]
    pub output: PathBuf,
    /// Target ids to draw (default: the first scenes).
    #[arg(long, value_name = "IDS", value_delimiter = ',')]
    pub targets: Vec<String>,
    /// At most this many panels.
    #[arg(long, value_name = "N", default_value_t = 12)]
    pub max: usize,
    /// Panels per row.
    #[arg(long, value_name = "N", default_value_t = 3)]
    pub columns: usize,
    /// Print nothing but errors.
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

pub fn run(args: Args) -> Result<()> {
    inputs::check_outputs(&[&args.input], &[("--output", &args.output)])?;
    // A regular file only, read up to its size (a FIFO or a device would block or not end).
    let bytes = mtft_core::files::read_regular(&args.input)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let text = String::from_utf8(bytes)
        .with_context(|| format!("reading {}: not UTF-8 text", args.input.display()))?;
    let predictions = Predictions::from_json(&text)
        .with_context(|| format!("reading {}", args.input.display()))?;
    let opts = PlotOptions {
        targets: args.targets.clone(),
        max_panels: args.max,
        columns: args.columns,
        ..PlotOptions::default()
    };
    let svg = plot::svg(&predictions, &opts)
        .with_context(|| format!("plotting {}", args.input.display()))?;
    inputs::write_output(&args.output, svg.as_bytes())?;
    if args.quiet {
        return Ok(());
    }
    eprintln!(
        "drew {} of {} scenes -> {}",
        svg.matches("<clipPath").count(),
        predictions.scenes.len(),
        match args.output.as_os_str() == "-" {
            true => "stdout".to_string(),
            false => args.output.display().to_string(),
        }
    );
    Ok(())
}
