//! `nvs bench`: speed tables of the GPU stages on this machine's adapter.

use anyhow::Result;
use clap::{Args, Subcommand};

#[derive(Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub command: BenchCommand,
}

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Forward and forward+backward time of the wgpu rasterizer on random scenes.
    Render(crate::render::bench::RenderBenchArgs),
    /// Training steps per second and peak memory (3DGS-MCMC on a scene, from random Gaussians).
    Train(crate::train::bench::TrainBenchArgs),
}

pub fn run(args: BenchArgs) -> Result<()> {
    match args.command {
        BenchCommand::Render(args) => crate::render::bench::run(args),
        BenchCommand::Train(args) => crate::train::bench::run(args),
    }
}
