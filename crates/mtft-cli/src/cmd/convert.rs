//! `mtft convert`: between track-log formats (any readable log to MCAP or generic CSV),
//! or to the JSON-lines stream of `mtft.TrackFrame` messages that `mtft stream` reads.

use std::path::PathBuf;

use std::io::Write;

use anyhow::{bail, Result};
use mtft_core::data::{self, Format, ReadOptions};

use super::inputs;
use super::prepare::CsvArgs;

/// Convert a track log to our MCAP track schema, to a generic CSV
/// (`timestamp,track_id,object_type,x,y,...`, seconds and metres), or to JSON lines
/// (.jsonl, or `-` for stdout): one `mtft.TrackFrame` message per frame, in time order,
/// the input of `mtft stream` (`mtft convert log.csv - | mtft stream`).
#[derive(Debug, clap::Args)]
#[command(after_help = super::inputs::EXIT_CODES)]
pub struct Args {
    /// The log to read (any format `mtft prepare` reads).
    #[arg(value_name = "INPUT")]
    pub input: PathBuf,
    /// The file to write; its extension (.mcap, .csv or .jsonl) picks the format unless
    /// --to is given; `-` writes JSON lines to stdout.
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

/// Where the frames go as JSON lines, if they do: `-` or a `.jsonl` output without --to.
fn json_lines(args: &Args) -> bool {
    args.to.is_none()
        && (args.output.as_os_str() == "-"
            || args
                .output
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("jsonl")))
}

pub fn run(args: Args) -> Result<()> {
    let jsonl = json_lines(&args);
    let to = match args.to {
        None if jsonl => Format::Mcap,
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
                "{}: cannot tell the output format from the extension (.mcap, .csv, .jsonl): give --to mcap or --to csv",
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
        _ if jsonl => write_json_lines(&recordings, &args.output)?,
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
            if jsonl { "json lines".to_string() } else { to.to_string() },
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

/// The frames of every recording as JSON lines, to stdout (`-`) or a file written whole.
fn write_json_lines(recordings: &[data::Recording], out: &std::path::Path) -> Result<()> {
    if recordings.len() > 1 {
        bail!(
            "the input holds {} recordings; a stream of frames holds one (convert to .mcap instead)",
            recordings.len()
        );
    }
    let lines = recordings
        .iter()
        .flat_map(data::readers::mcap::frame_messages);
    if out.as_os_str() == "-" {
        // Written as it is made: a reader downstream starts on the first frame.
        let mut stdout = std::io::BufWriter::new(std::io::stdout().lock());
        for (_, line) in lines {
            stdout.write_all(line.as_bytes())?;
            stdout.write_all(b"\n")?;
        }
        stdout.flush()?;
        return Ok(());
    }
    let mut bytes = Vec::new();
    for (_, line) in lines {
        bytes.extend_from_slice(line.as_bytes());
        bytes.push(b'\n');
    }
    inputs::write_output(out, &bytes)
}
