//! The `mtft` command. Each subcommand lives in its own file under `cmd/`.
//!
//! Exit codes: 0 success, 1 a runtime error (bad input, unreadable file, model
//! failure), 2 a usage error (clap), 3 `predict`/`eval` found no scene in the input.

use std::process::ExitCode;

use clap::{Parser, Subcommand};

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
    Info(cmd::info::Args),
    Train(cmd::train::Args),
    Prepare(cmd::prepare::Args),
    Convert(cmd::convert::Args),
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    // Bulk inference holds few, long-lived buffers; training's candle graph frees and
    // allocates large tensors at every op, so it keeps mimalloc's delay.
    if matches!(cli.command, Command::Predict(_) | Command::Eval(_)) {
        alloc::release_freed_memory_promptly();
    }
    let result = match cli.command {
        Command::Predict(a) => cmd::predict::run(a),
        Command::Eval(a) => cmd::eval::run(a),
        Command::Plot(a) => cmd::plot::run(a),
        Command::Import(a) => cmd::import::run(a),
        Command::Info(a) => cmd::info::run(a),
        Command::Train(a) => cmd::train::run(a),
        Command::Prepare(a) => cmd::prepare::run(a),
        Command::Convert(a) => cmd::convert::run(a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // A closed pipe (`mtft ... | head`) is not an error worth reporting.
            if e.chain().any(|c| {
                c.downcast_ref::<std::io::Error>()
                    .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
            }) {
                return ExitCode::SUCCESS;
            }
            eprintln!("error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            if let Some(exit) = e.downcast_ref::<cmd::inputs::Exit>() {
                return ExitCode::from(exit.code);
            }
            ExitCode::FAILURE
        }
    }
}
