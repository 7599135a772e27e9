//! `mtft convert`: between track-log formats (any readable log to MCAP or generic CSV).

use std::path::PathBuf;

use std::io::Write;

use anyhow::{bail, Result};
use mtft_core::data::{self, Format, ReadOptions};

use super::inputs;
use super::prepare::CsvArgs;

/// Convert a track log to our MCAP track schema or to a generic CSV
/// (`timestamp,track_id,object_type,x,y,...`, seconds and metres).
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
pub struct Args {
    /// The log to read (any format `mtft prepare` reads).
    #[arg(value_name = "INPUT")]
    pub input: PathBuf,
    /// The file to write; its extension (.mcap or .csv) picks the format unless --to is given.
    #[arg(value_name = "OUTPUT")]
    pub output: PathBuf,
    /// Force the reader: csv, highd, ngsim, argoverse, interaction or mcap.
    #[arg(long, value_name = "FORMAT")]
    pub format: Option<Format>,
    /// Output format: mcap or csv.
    #[arg(long, value_name = "FORMAT")]
    pub to: Option<Format>,
    /// Skip and count malformed rows (and read a damaged MCAP up to the damage).
    #[arg(long)]
    pub skip_bad_rows: bool,
    /// Print nothing but errors.
    #[arg(long, short = 'q')]
    pub quiet: bool,
    #[command(flatten)]
    pub csv: CsvArgs,
}

pub fn run(args: Args) -> Result<()> {
    let to = match args.to {
        Some(f) => f,
        None => match args
            .output
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
            .as_deref()
        {
            Some("mcap") => Format::Mcap,
            Some("csv") => Format::Csv,
            _ => {
                return Err(inputs::usage(anyhow::anyhow!(
                "{}: cannot tell the output format from the extension: give --to mcap or --to csv",
                args.output.display()
            )))
            }
        },
    };
    if !matches!(to, Format::Mcap | Format::Csv) {
        return Err(inputs::usage(anyhow::anyhow!(
            "--to {to}: only mcap and csv can be written"
        )));
    }
    inputs::check_outputs(&[&args.input], &[("OUTPUT", &args.output)])?;
    let opts = ReadOptions {
        skip_bad_rows: args.skip_bad_rows,
        layout: args.csv.layout(),
    };
    let inputs = data::discover(&args.input, args.format)?;
    if inputs.len() != 1 {
        bail!(
            "{}: a folder of {} files; convert takes one log file",
            args.input.display(),
            inputs.len()
        );
    }
    let input = &inputs[0];
    let (recordings, warning) = data::read_input_lenient(input, &opts)?;
    match to {
        Format::Mcap => data::readers::mcap::write(&recordings, &args.output)?,
        _ => data::readers::generic::write(&recordings, &args.output)?,
    }
    if !args.quiet {
        let mut stats = data::ReadStats::default();
        for r in &recordings {
            stats.add(&r.stats);
        }
        let tracks: usize = recordings.iter().map(|r| r.tracks.len()).sum();
        let samples: usize = recordings.iter().map(|r| r.num_samples()).sum();
        // The summary goes to stderr, as every command's (stdout is for data); a locked
        // handle, not eprintln!: a closed pipe must not panic.
        let mut out = std::io::stderr().lock();
        writeln!(
            out,
            "{} ({}) -> {} ({}): {} recordings, {} tracks, {} samples; {} rows skipped, {} duplicates, {} missing coordinates",
            input.path.display(),
            input.format,
            args.output.display(),
            to,
            recordings.len(),
            tracks,
            samples,
            stats.bad_rows,
            stats.duplicates,
            stats.non_finite
        )?;
        if let Some(w) = warning {
            writeln!(out, "warning: {w}")?;
        }
    }
    Ok(())
}
