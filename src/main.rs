//! The `stairnet` command-line tool (the `cli` feature, on by default); its code lives in the
//! `stairnet-tools` crate.

fn main() -> std::process::ExitCode {
    stairnet_tools::main()
}
