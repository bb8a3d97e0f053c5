//! `nvs poses FOLDER --out DIR [--init features|vggt] [--weights FILE] [--session-size N --session-overlap K]
//! [--stream [--window W]] [--reference-cloud PLY [--reference-poses POSES.json]]`: cameras without
//! COLMAP ([`crate::run::poses`]).

use anyhow::Result;

pub use crate::run::poses::PosesRequest as PosesArgs;

pub fn run(args: PosesArgs) -> Result<()> {
    let summary = crate::run::poses::estimate_poses(&args)?;
    crate::errln!(
        "wrote {}: {}/{} images registered, {}, {} points in {:.1} s",
        args.out.display(),
        summary.registered,
        summary.images,
        summary.pieces,
        summary.points,
        summary.seconds
    );
    Ok(())
}
