//! The `stairnet` command-line tool: run, classify, inspect and benchmark StairNet models.
//!
//! The binary itself is the root package's `stairnet` bin (feature `cli`), which calls [`main`].

mod bench;
mod bundled;
mod cli;
mod demo;
mod files;
mod progress;
mod quantize;
mod random;
mod report;

use std::process::ExitCode;

/// `println!` that exits quietly when stdout is closed (`stairnet info | head`) instead of
/// panicking.
#[macro_export]
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        if writeln!(std::io::stdout(), $($arg)*).is_err() {
            std::process::exit(141);
        }
    }};
}

/// Parses the command line, runs the command and maps an error to one line on stderr: exit
/// status 1, or 2 for a usage error (unknown option, missing or malformed argument).
pub fn main() -> ExitCode {
    let cli = match cli::parse() {
        Ok(Some(c)) => c,
        Ok(None) => return ExitCode::SUCCESS,
        Err(usage) => {
            eprintln!("stairnet: error: {usage}");
            return ExitCode::from(2);
        }
    };
    match cli::main(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("stairnet: error: {e}");
            ExitCode::FAILURE
        }
    }
}
