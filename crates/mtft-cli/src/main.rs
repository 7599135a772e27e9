//! The `mtft` command. Each subcommand lives in its own file under `cmd/`.
//!
//! Exit codes, the same for every command: 0 success, 1 a runtime error (bad input,
//! unreadable file, model failure), 2 a usage error (clap's, or a flag value or output
//! path the command refuses before reading anything), 3 no scene could be built from
//! the input (`predict`, `eval`, `prepare`; nothing is written); 130 and 143 when
//! stopped by SIGINT or SIGTERM (a file being written is removed, never left half done).
//!
//! Error messages are printed with their control characters escaped
//! ([`mtft_core::error::printable`]): text from a file cannot drive the terminal.

use std::process::ExitCode;

use clap::{Parser, Subcommand};
use mtft_core::error::printable;

mod alloc;
mod cmd;

/// MTFT trajectory prediction: predict where vehicles drive next from incomplete tracks.
#[derive(Debug, Parser)]
#[command(name = "mtft", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    Predict(cmd::predict::Args),
    Eval(cmd::eval::Args),
    Plot(cmd::plot::Args),
    Import(cmd::import::Args),
    Ensemble(cmd::ensemble::Args),
    Options(cmd::options::Args),
    Info(cmd::info::Args),
    Train(cmd::train::Args),
    Prepare(cmd::prepare::Args),
    Convert(cmd::convert::Args),
    Stream(cmd::stream::Args),
}

fn main() -> ExitCode {
    // Libraries (candle) append a backtrace to ordinary errors when RUST_BACKTRACE is
    // set; panics still get theirs (RUST_LIB_BACKTRACE only concerns captured ones).
    if std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        std::env::set_var("RUST_LIB_BACKTRACE", "0");
    }
    let cli = Cli::parse();
    remove_temporaries_on_signals();
    // Bulk inference holds few, long-lived buffers; training's candle graph frees and
    // allocates large tensors at every op, so it keeps mimalloc's delay.
    if matches!(
        cli.command,
        Command::Predict(_) | Command::Eval(_) | Command::Stream(_)
    ) {
        alloc::release_freed_memory_promptly();
    }
    if matches!(cli.command, Command::Train(_)) {
        mtft_core::train::candle_ops_on_calling_thread();
    }
    let result = match cli.command {
        Command::Predict(a) => cmd::predict::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Plot(a) => cmd::plot::run(a),
        Command::Import(a) => cmd::import::run(a),
        Command::Ensemble(a) => cmd::ensemble::run(a),
        Command::Options(a) => cmd::options::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Train(a) => cmd::train::run(a),
        Command::Prepare(a) => cmd::prepare::run(a),
        Command::Convert(a) => cmd::convert::run(a),
        Command::Stream(a) => cmd::stream::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            let broken_pipe = e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            });
            eprintln!("error: {}", printable(&e.to_string()));
            // A cause already quoted by the message above it (an OS error inside
            // "path: reason") is not printed again.
            let mut above = e.to_string();
            for cause in e.chain().skip(1) {
                let text = cause.to_string();
                if !above.contains(&text) {
                    eprintln!("  caused by: {}", printable(&text));
                }
                above = text;
            }
            if broken_pipe {
                // `mtft ... -o - | head`: what was read is not the whole output.
                eprintln!("  the reader of the output closed it early: the output is incomplete");
            }
            if let Some(exit) = e.downcast_ref::<cmd::inputs::Exit>() {
                return ExitCode::from(exit.code);
            }
            ExitCode::FAILURE
        }
    }
}

/// On SIGINT or SIGTERM, removes the temporary file of a write in progress (the output
/// is then neither half written nor replaced) and exits as a shell reports a signal:
/// 128 + its number (130, 143).
fn remove_temporaries_on_signals() {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM]) else {
        return;
    };
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            mtft_core::tempfiles::remove_all();
            std::process::exit(128 + signal);
        }
    });
}
