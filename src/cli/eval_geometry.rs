//! `nvs eval-geometry PRED.ply REF.ply [--json F]`: Accuracy, Completeness, Chamfer and colour distances of a
//! predicted coloured point cloud against a reference one (both in the same frame and units).

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::io::ply::read_point_cloud;
use crate::metrics::geometry::{evaluate_clouds, format_table};

#[derive(clap::Args, Debug)]
pub struct EvalGeometryArgs {
    /// Predicted point cloud (PLY with x y z and optional red green blue).
    pub predicted: PathBuf,
    /// Reference point cloud, in the same frame and units.
    pub reference: PathBuf,
    /// Also write the metrics as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

pub fn run(args: EvalGeometryArgs) -> Result<()> {
    let predicted = read_point_cloud(&args.predicted)?;
    let reference = read_point_cloud(&args.reference)?;
    let metrics = evaluate_clouds(&predicted, &reference).with_context(|| {
        format!(
            "scoring {} against {}",
            args.predicted.display(),
            args.reference.display()
        )
    })?;
    crate::outln!("{}", format_table(&metrics));
    if let Some(path) = &args.json {
        crate::io::atomic::write_json(path, &metrics)?;
    }
    Ok(())
}
