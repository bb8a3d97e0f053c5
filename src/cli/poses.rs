//! `nvs poses FOLDER --out DIR [--init features|vggt] [--weights FILE]`: cameras without COLMAP.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};

use crate::sfm::export::write_reconstruction;
use crate::sfm::{SfmOptions, estimate_cameras};

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PoseInit {
    /// ORB features and global SfM (no model weights).
    Features,
    /// The VGGT feed-forward network (needs --weights).
    Vggt,
}

#[derive(clap::Args, Debug)]
pub struct PosesArgs {
    /// Folder of images (PNG or JPEG, all the same size).
    pub folder: PathBuf,
    /// Output folder: poses.json, points.ply, colmap/{cameras,images,points3D}.txt.
    #[arg(long)]
    pub out: PathBuf,
    /// How the cameras are initialised.
    #[arg(long, value_enum, default_value = "features")]
    pub init: PoseInit,
    /// VGGT weights (safetensors) for `--init vggt`.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Shared focal length in pixels (default: EXIF, else 1.2 × the larger side); refined either way.
    #[arg(long)]
    pub focal: Option<f64>,
}

pub fn run(args: PosesArgs) -> Result<()> {
    let start = Instant::now();
    let images = crate::scene::list_images(&args.folder)?;
    if images.len() < 2 {
        bail!(
            "{} holds {} image(s); at least two are needed",
            args.folder.display(),
            images.len()
        );
    }
    let reconstruction = match args.init {
        PoseInit::Features => {
            let options = SfmOptions {
                focal: args.focal,
                ..SfmOptions::default()
            };
            estimate_cameras(&images, &options)
                .with_context(|| format!("estimating cameras for {}", args.folder.display()))?
        }
        PoseInit::Vggt => {
            let weights = args
                .weights
                .as_deref()
                .context("--init vggt needs --weights FILE (VGGT-1B model.safetensors)")?;
            crate::sfm::estimate_cameras_vggt(&images, weights, true)?
        }
    };
    let files: Vec<String> = images
        .iter()
        .map(|p| {
            p.strip_prefix(&args.folder)
                .unwrap_or(p)
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    write_reconstruction(&reconstruction, &files, &args.out)?;
    eprintln!(
        "wrote {} ({} cameras, {} points) in {:.1} s",
        args.out.display(),
        reconstruction.registered(),
        reconstruction.points.len(),
        start.elapsed().as_secs_f64()
    );
    Ok(())
}
