//! `stairnet`: run, classify, inspect and benchmark StairNet models.

mod bench;
mod cli;
mod demo;
mod random;

use std::process::ExitCode;

fn main() -> ExitCode {
    match cli::main() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("stairnet: error: {e}");
            ExitCode::FAILURE
        }
    }
}
