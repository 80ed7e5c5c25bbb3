//! The `recell` binary: parse the flags, run the command, print any error as
//! one message with its causes and exit non-zero (1; 3 for a stream that a
//! server shutdown cut short, whose poses were saved).

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = recell::cli::Cli::parse();
    match recell::cli::run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(error) => match error.downcast_ref::<recell::cli::CutShort>() {
            Some(cut_short) => {
                eprintln!("cut short: {cut_short}");
                ExitCode::from(recell::cli::CUT_SHORT_STATUS)
            }
            None => {
                eprintln!("error: {error:#}");
                ExitCode::FAILURE
            }
        },
    }
}
