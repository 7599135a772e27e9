//! `mtft stream`: frames of tracks in as JSON lines, a forecast per frame out as JSON lines.
//!
//! A reader thread reads and parses lines and hands frames over a bounded channel; the
//! main thread keeps them in the core's `stream::Forecaster` and forecasts. When frames
//! wait in the channel (the forecasts are slower than the frames come), `--backlog
//! latest` keeps them all but forecasts only at the newest, counting the forecasts it
//! skipped: the channel's bound stops the reader, so nothing queues without limit.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::PathBuf;
use std::sync::mpsc::{self, SyncSender, TryRecvError};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use mtft_core::data::readers::mcap::{parse_frame, TrackFrame};
use mtft_core::stream::{Forecaster, StreamOptions};
use mtft_core::Preset;

use super::inputs::{self, SceneRules};
use super::ModelArgs;

/// Forecast live: read frames of tracks, write every vehicle's forecast after each frame.
///
/// Input: JSON lines, each one `mtft.TrackFrame` message (the schema of our MCAP track
/// logs: {"timestamp": 12.3, "objects": [{"id": "7", "x": 1.5, "y": -2.0}, ...]},
/// seconds and metres), from stdin or from INPUT; `mtft convert LOG -` writes such a
/// stream from any log. Output: one `mtft.PredictionFrame` message per line on stdout
/// (the schema of /mtft/predictions in `mtft predict`'s MCAP output), for every frame or
/// every --stride frames, flushed at once.
///
/// Each forecast is that of `mtft predict --at T` on the log up to the frame at T: the
/// same resampling, targets (every track with --min-history observed steps in the
/// window, or --ids), neighbours and frames. A track is kept for one history window
/// after the last frame that names it, then dropped.
///
/// Bad lines (malformed JSON, a frame not newer than the last, an id twice in a frame, a
/// NaN or out-of-range position) are reported on stderr with their line number and
/// skipped (counted in the summary at the end), or end the run with exit code 1 under
/// --strict. When the forecasts fall behind, --backlog latest (default) forecasts at the
/// newest frame and counts the forecasts skipped; --backlog all forecasts every due frame
/// (the reader then waits: for replaying a file as fast as it goes).
///
/// --foxglove HOST:PORT also serves the frames and forecasts live to the Foxglove app
/// (Open connection, Foxglove WebSocket, ws://HOST:PORT) on the topics of `mtft
/// predict`'s MCAP output; a slow client misses messages rather than slowing the forecasts.
///
/// Exit codes: 0 success; 1 an error (weights, a bad line under --strict, output closed);
/// 2 a usage error; 3 no frame could be read.
///
/// Examples:
///   mtft convert fixtures/logs/argoverse1/1.csv - | mtft stream --backlog all
///   mtft stream --follow tracks.jsonl --stride 5 -m mtft,kf-cv > forecasts.jsonl
///   mtft convert log.csv - | mtft stream --foxglove 127.0.0.1:8765 > /dev/null
#[derive(Debug, clap::Args)]
#[command(verbatim_doc_comment)]
pub struct Args {
    /// JSON-lines file of frames (default `-`: stdin).
    #[arg(value_name = "INPUT", default_value = "-")]
    pub input: PathBuf,
    /// Keep reading INPUT as it grows (as `tail -f`); ends when INPUT is removed.
    #[arg(long)]
    pub follow: bool,
    #[command(flatten)]
    pub weights: ModelArgs,
    /// One forward pass per forecast: a model file's network without the mirror
    /// averaging it may record (the mean over the scene and its mirror image, twice the
    /// cost), an ensemble file's first network alone; faster, a little less accurate.
    #[arg(long)]
    pub single_pass: bool,
    /// Models: mtft, cv, kf-cv, kf-ca, NAME=FILE or NAME=A+B (an ensemble), comma-separated.
    #[arg(
        long = "model",
        short = 'm',
        value_name = "MODEL",
        default_value = "mtft"
    )]
    pub models: Vec<String>,
    /// Forecast every N frames (1: every frame).
    #[arg(long, value_name = "N", default_value_t = 1)]
    pub stride: usize,
    /// When frames wait: latest (forecast at the newest, count the skipped) or all.
    #[arg(long, value_name = "POLICY", default_value = "latest", value_parser = ["latest", "all"])]
    pub backlog: String,
    /// Forecast only these track ids (comma-separated; default: every track).
    #[arg(long, value_name = "IDS", value_delimiter = ',')]
    pub ids: Vec<String>,
    /// The log's frame period, seconds (default: the median interval between a track's
    /// consecutive samples, over the whole stream, as for a log).
    #[arg(long, value_name = "SECONDS")]
    pub frame_period: Option<f64>,
    /// Recording name written in the predictions.
    #[arg(long, value_name = "NAME", default_value = "stream")]
    pub recording: String,
    /// A bad line ends the run (exit code 1) instead of being skipped.
    #[arg(long)]
    pub strict: bool,
    /// Serve the frames and forecasts live to the Foxglove app on HOST:PORT (port 0: any
    /// free port; the address is printed on stderr).
    #[arg(long, value_name = "HOST:PORT")]
    pub foxglove: Option<String>,
    #[command(flatten)]
    pub rules: SceneRules,
    /// Print nothing but errors (no summary).
    #[arg(long, short = 'q')]
    pub quiet: bool,
}

/// Longest line read (bytes): a longer one is a bad line, not an allocation.
const MAX_LINE: usize = 64 << 20;
/// Frames the reader may be ahead of the forecasts.
const CHANNEL: usize = 64;

/// One line of input: its number and its frame, or why it is not one.
type Line = (u64, std::result::Result<TrackFrame, String>);

pub fn run(args: Args) -> Result<()> {
    if args.stride == 0 {
        return Err(inputs::Exit::usage("--stride must be at least 1").into());
    }
    let specs = inputs::parse_models(&args.models)?;
    let input: Option<PathBuf> = (args.input.as_os_str() != "-").then(|| args.input.clone());
    if args.follow && input.is_none() {
        return Err(inputs::Exit::usage("--follow needs an INPUT file (not stdin)").into());
    }
    let default_preset = args.weights.preset.unwrap_or(Preset::Argoverse);
    let resolved = inputs::resolve(&specs, &args.weights, args.single_pass, || Ok(default_preset))?;
    let build =
        args.rules
            .build_options(resolved.preset, resolved.history_len, resolved.future_len)?;
    let mut opts = StreamOptions::new(build);
    opts.frame_period = args.frame_period;
    opts.recording = args.recording.clone();
    let mut forecaster = Forecaster::new(resolved.predictors, opts)
        .map_err(|e| inputs::Exit::usage(e.to_string()))?;
    // Open before the thread starts, so that a missing file is this run's error.
    let source: Box<dyn Read + Send> = match &input {
        Some(p) => Box::new(
            std::fs::File::open(p).with_context(|| format!("cannot open {}", p.display()))?,
        ),
        None => Box::new(std::io::stdin()),
    };
    let mut live = match &args.foxglove {
        Some(addr) => {
            let l = super::live::Live::start(addr, &args.recording)?;
            let host = addr.rsplit_once(':').map_or(addr.as_str(), |(h, _)| h);
            eprintln!("foxglove: serving on ws://{host}:{}", l.port());
            Some(l)
        }
        None => None,
    };
    let (tx, rx) = mpsc::sync_channel::<Line>(CHANNEL);
    let follow = args.follow.then(|| args.input.clone());
    std::thread::spawn(move || read_lines(source, follow, tx));

    let ids = (!args.ids.is_empty()).then_some(args.ids.as_slice());
    let latest_only = args.backlog == "latest";
    let mut out = std::io::stdout().lock();
    let mut s = Summary::default();
    let mut waiting: Option<Line> = None;
    // Frames due a forecast since the last one.
    let mut due = 0u64;
    loop {
        let (line, frame) = match waiting.take() {
            Some(l) => l,
            None => match rx.recv() {
                Ok(l) => l,
                Err(_) => break,
            },
        };
        s.lines = line;
        let accepted = frame.and_then(|f| {
            forecaster.update_frame(&f).map_err(|e| e.to_string())?;
            if let Some(l) = live.as_mut() {
                l.frame(&f);
            }
            Ok(())
        });
        match accepted {
            Ok(()) => {
                s.frames += 1;
                if (s.frames - 1) % args.stride as u64 == 0 {
                    due += 1;
                }
            }
            Err(e) => {
                let message = format!("line {line}: {e}");
                if args.strict {
                    return Err(anyhow::anyhow!("{}: {message}", args.input.display()));
                }
                s.bad += 1;
                eprintln!("warning: {message}; skipped");
            }
        }
        if due == 0 {
            continue;
        }
        if latest_only {
            match rx.try_recv() {
                Ok(next) => {
                    waiting = Some(next);
                    continue;
                }
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => {}
            }
        }
        let start = Instant::now();
        let Some(f) = forecaster.forecast(ids).context("forecasting")? else {
            continue;
        };
        let n = f.predictions.scenes.len();
        let idx: Vec<usize> = (0..n).collect();
        let msg = f
            .predictions
            .prediction_message(&args.recording, f.time, &idx);
        out.write_all(msg.as_bytes())?;
        out.write_all(b"\n")?;
        out.flush()?;
        if let Some(l) = &live {
            l.forecast(&msg, &f.predictions, f.time);
        }
        s.latencies.push(start.elapsed());
        s.forecasts += 1;
        s.targets += n as u64;
        s.skipped += due - 1;
        due = 0;
        s.max_tracks = s.max_tracks.max(forecaster.num_tracks());
    }
    if !args.quiet {
        let st = forecaster.stats();
        let latency = s.latency_text();
        eprintln!(
            "stream: {} lines, {} frames, {} forecasts ({} targets), {} skipped behind, {} bad lines; \
             {} tracks kept at the end (at most {}), {} dropped; forecast time {}",
            s.lines,
            s.frames,
            s.forecasts,
            s.targets,
            s.skipped,
            s.bad,
            forecaster.num_tracks(),
            s.max_tracks,
            st.dropped_tracks,
            latency
        );
    }
    if s.frames == 0 {
        return Err(inputs::Exit::no_scenes(format!(
            "{}: no frame could be read ({} lines)",
            args.input.display(),
            s.lines
        ))
        .into());
    }
    Ok(())
}

#[derive(Default)]
struct Summary {
    lines: u64,
    frames: u64,
    forecasts: u64,
    targets: u64,
    skipped: u64,
    bad: u64,
    max_tracks: usize,
    latencies: Vec<Duration>,
}

impl Summary {
    /// Median and largest forecast time.
    fn latency_text(&mut self) -> String {
        if self.latencies.is_empty() {
            return "-".into();
        }
        self.latencies.sort();
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        format!(
            "median {:.1} ms, max {:.1} ms",
            ms(self.latencies[self.latencies.len() / 2]),
            ms(self.latencies[self.latencies.len() - 1])
        )
    }
}

/// Reads lines (numbered from 1) and sends each parsed frame; with `follow`, waits at
/// the end of the file for more until the file is removed. Ends when the receiver does.
fn read_lines(source: Box<dyn Read + Send>, follow: Option<PathBuf>, tx: SyncSender<Line>) {
    let mut reader = BufReader::new(source);
    let mut buf: Vec<u8> = Vec::new();
    let mut line = 0u64;
    let mut overlong = false;
    loop {
        let room = (MAX_LINE + 1).saturating_sub(buf.len()) as u64;
        let n = match (&mut reader).take(room).read_until(b'\n', &mut buf) {
            Ok(n) => n,
            Err(e) => {
                let _ = tx.send((line + 1, Err(format!("cannot read: {e}"))));
                return;
            }
        };
        let complete = buf.last() == Some(&b'\n');
        if !complete && buf.len() > MAX_LINE {
            // Drop the rest of an overlong line as it comes.
            overlong = true;
            buf.clear();
            continue;
        }
        if n == 0 || !complete {
            if let Some(path) = &follow {
                if !path.exists() {
                    return;
                }
                std::thread::sleep(Duration::from_millis(20));
                continue;
            }
            if buf.is_empty() {
                return;
            }
        }
        line += 1;
        let text = trim(&buf);
        let parsed = if overlong {
            Err(format!("longer than {MAX_LINE} bytes"))
        } else if text.is_empty() {
            buf.clear();
            continue;
        } else {
            parse_frame(text).map_err(|e| e.to_string())
        };
        overlong = false;
        buf.clear();
        if tx.send((line, parsed)).is_err() {
            return;
        }
        if !complete {
            return;
        }
    }
}

fn trim(b: &[u8]) -> &[u8] {
    let end = b
        .iter()
        .rposition(|c| !c.is_ascii_whitespace())
        .map_or(0, |i| i + 1);
    let start = b[..end]
        .iter()
        .position(|c| !c.is_ascii_whitespace())
        .unwrap_or(end);
    &b[start..end]
}
