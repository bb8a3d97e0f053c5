//! The `nvs` command line. Each subcommand lives in its own file with its clap `Args` struct and a
//! `run(args) -> anyhow::Result<()>`; this file only dispatches. Only subcommands that do real work
//! are listed.

use clap::{Parser, Subcommand};

#[derive(Parser, Debug)]
#[command(
    name = "nvs",
    version,
    about = "COLMAP-free novel view synthesis: cameras from photos, 3D Gaussian Splatting, rendering, evaluation"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {}

/// Parses the command line, runs the subcommand and returns the process exit code. Errors are printed
/// as one message with their causes, never as a panic or a backtrace.
#[allow(unreachable_code, unused_variables)] // until the first subcommand lands
pub fn main() -> i32 {
    let cli = Cli::parse();
    let result: anyhow::Result<()> = match cli.command {};
    match result {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("error: {e:#}");
            1
        }
    }
}
