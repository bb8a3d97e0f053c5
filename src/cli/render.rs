//! `nvs render RUN --cameras test|orbit|FILE.json --out DIR`: one PNG per camera, from a run folder or
//! from a 3DGS PLY made elsewhere ([`crate::run::render`]).

use anyhow::Result;

pub use crate::run::render::RenderRequest as RenderArgs;

pub fn run(args: RenderArgs) -> Result<()> {
    let summary = crate::run::render::render(&args)?;
    crate::errln!(
        "rendered {} images of {} Gaussians in {:.1} s → {}",
        summary.images,
        summary.gaussians,
        summary.seconds,
        args.out.display()
    );
    Ok(())
}
