//! `nvs render`: PNGs of a run (or of a 3DGS PLY made elsewhere) from its test cameras, an orbit, or a
//! poses.json, with a poses.json of the cameras beside them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};

use super::{BackgroundArg, RunFolder, render_file_name};
use crate::camera::Camera;
use crate::gpu::GpuContext;
use crate::render::TileSize;
use crate::render::orbit::{orbit, orbit_around_points};
use crate::render::rasterizer::{GpuGaussians, Rasterizer, RenderSettings, render_rgb8};
use crate::scene::Split;
use crate::scene::poses_json::{PoseEntry, read_poses_json, write_poses_json};
use crate::train::config::TrainConfig;

#[derive(clap::Args, Debug)]
pub struct RenderRequest {
    /// A run folder (point_cloud.ply, cameras.json, config.json) or a 3DGS .ply file.
    pub run: PathBuf,
    /// `test` (the run's test cameras), `orbit` (a path around the scene) or a poses.json file.
    #[arg(long, default_value = "test")]
    pub cameras: String,
    /// Output folder for the PNGs and a poses.json of the cameras they were rendered from.
    #[arg(long)]
    pub out: PathBuf,
    /// Frames of the orbit (at least 60).
    #[arg(long, default_value_t = 60)]
    pub frames: usize,
    /// Background colour (default: the run's, black for a PLY).
    #[arg(long, value_enum)]
    pub background: Option<BackgroundArg>,
    /// Image size of an orbit around a PLY that comes without cameras.
    #[arg(long, default_value_t = 512)]
    pub size: u32,
    /// With `--cameras test`: graphdeco's layout, the renders in DIR/renders/ and each test view's own
    /// image beside them in DIR/gt/ (as the run loaded it), so `nvs eval --renders DIR/renders --gt
    /// DIR/gt` and graphdeco's metrics.py score them.
    #[arg(long)]
    pub gt: bool,
}

/// What was rendered.
pub struct RenderSummary {
    pub images: usize,
    pub gaussians: usize,
    pub seconds: f64,
}

/// What is rendered: a run folder's files, or a PLY alone.
struct Source {
    ply: PathBuf,
    run: Option<RunFolder>,
    cameras: Option<Vec<PoseEntry>>,
    config: Option<TrainConfig>,
}

fn source(path: &Path) -> Result<Source> {
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("ply")) {
        return Ok(Source {
            ply: path.to_path_buf(),
            run: None,
            cameras: None,
            config: None,
        });
    }
    ensure!(
        path.is_dir(),
        "{} is neither a run folder nor a .ply file",
        path.display()
    );
    let run = RunFolder::new(path);
    let config = run.read_config_if_any()?;
    let cameras = run.cameras().is_file().then(|| run.read_cameras()).transpose()?;
    Ok(Source {
        ply: run.point_cloud(),
        cameras,
        config,
        run: Some(run),
    })
}

fn named(entries: &[PoseEntry]) -> Vec<(String, Camera)> {
    entries
        .iter()
        .map(|e| (render_file_name(&e.file), e.camera()))
        .collect()
}

/// The cameras to render, each with its PNG name.
fn cameras(request: &RenderRequest, source: &Source, means: &[[f32; 3]]) -> Result<Vec<(String, Camera)>> {
    match request.cameras.as_str() {
        "test" => {
            let (Some(entries), Some(run)) = (&source.cameras, &source.run) else {
                bail!(
                    "--cameras test needs a run folder with cameras.json; for a PLY give --cameras FILE.json or orbit"
                )
            };
            let test: Vec<PoseEntry> = entries
                .iter()
                .filter(|e| e.split == Some(Split::Test))
                .cloned()
                .collect();
            ensure!(
                !test.is_empty(),
                "{} lists no test cameras",
                run.cameras().display()
            );
            Ok(named(&test))
        }
        "orbit" => {
            ensure!(
                request.frames >= 60,
                "an orbit has at least 60 frames (got --frames {})",
                request.frames
            );
            let path = match &source.cameras {
                Some(entries) if !entries.is_empty() => orbit(
                    &entries.iter().map(PoseEntry::camera).collect::<Vec<_>>(),
                    request.frames,
                ),
                _ => orbit_around_points(means, request.size, request.frames),
            };
            Ok(path
                .into_iter()
                .enumerate()
                .map(|(i, c)| (format!("orbit_{i:04}.png"), c))
                .collect())
        }
        file => {
            let entries = read_poses_json(Path::new(file))?;
            ensure!(!entries.is_empty(), "{file} lists no cameras");
            Ok(named(&entries))
        }
    }
}

/// Each test view's own image, as the run loaded it (its size, composited on its background), under its
/// render's name in `dir`.
fn write_ground_truth(
    run: &RunFolder,
    config: &TrainConfig,
    entries: &[PoseEntry],
    dir: &Path,
) -> Result<()> {
    let scene = super::scene::load_trained(config, run)?;
    for entry in entries.iter().filter(|e| e.split == Some(Split::Test)) {
        let view = scene
            .views
            .iter()
            .find(|v| v.name == entry.file)
            .with_context(|| {
                format!(
                    "the test camera {} is not a view of {}",
                    entry.file,
                    config.scene.display()
                )
            })?;
        ensure!(
            (view.camera.width, view.camera.height) == (entry.width, entry.height),
            "{} is {}x{} as loaded, its camera {}x{}",
            entry.file,
            view.camera.width,
            view.camera.height,
            entry.width,
            entry.height
        );
        let image = image::DynamicImage::ImageRgb32F(view.load_rgb(config.background)?).to_rgb8();
        crate::io::atomic::save_image(
            &dir.join(render_file_name(&entry.file)),
            &image::DynamicImage::ImageRgb8(image),
        )?;
    }
    Ok(())
}

pub fn render(request: &RenderRequest) -> Result<RenderSummary> {
    let source = source(&request.run)?;
    let gaussians = crate::io::ply::read_gaussians(&source.ply)
        .with_context(|| format!("reading {}", source.ply.display()))?;
    ensure!(
        !gaussians.is_empty(),
        "{} holds no Gaussians",
        source.ply.display()
    );
    let cameras = cameras(request, &source, &gaussians.means)?;
    ensure!(
        !request.gt || (request.cameras == "test" && source.config.is_some()),
        "--gt writes the test views' own images beside their renders: it needs a run folder and --cameras test"
    );
    let (renders_dir, prefix) = if request.gt {
        (request.out.join("renders"), "renders/")
    } else {
        (request.out.clone(), "")
    };
    // Never a user's file: refuse names nvs did not write there, and the folders this render reads.
    let mut outputs: Vec<String> = cameras
        .iter()
        .map(|(name, _)| format!("{prefix}{name}"))
        .collect();
    if request.gt {
        outputs.extend(cameras.iter().map(|(name, _)| format!("gt/{name}")));
    }
    outputs.push("poses.json".to_string());
    let mut inputs: Vec<&Path> = vec![request.run.as_path()];
    if let Some(c) = &source.config {
        inputs.push(c.scene.as_path());
    }
    crate::io::outputs::claim_outputs(&request.out, &outputs, &inputs)?;
    if let (true, Some(run), Some(config), Some(entries)) =
        (request.gt, &source.run, &source.config, &source.cameras)
    {
        write_ground_truth(run, config, entries, &request.out.join("gt"))?;
    }
    let settings = RenderSettings {
        background: match (request.background, &source.config) {
            (Some(b), _) => b.rgb(),
            (None, Some(c)) => c.background,
            (None, None) => [0.0; 3],
        },
        active_sh_degree: source
            .config
            .as_ref()
            .map(|c| c.active_sh_degree(c.steps))
            .unwrap_or(gaussians.sh_degree),
        tiles: TileSize::Px16,
    };
    let ctx = GpuContext::new()?;
    let rasterizer = Rasterizer::new(&ctx)?;
    let gpu = GpuGaussians::upload(&ctx, &gaussians)?;
    let bar = crate::io::progress::bar(
        cameras.len() as u64,
        "render {bar:30} {pos}/{len} [{elapsed}<{eta}]",
    );
    let start = std::time::Instant::now();
    for (name, camera) in &cameras {
        let img = render_rgb8(&ctx, &rasterizer, &gpu, camera, &settings)
            .with_context(|| format!("rendering {name}"))?;
        crate::io::atomic::save_image(&renders_dir.join(name), &image::DynamicImage::ImageRgb8(img))?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    // The rendered cameras beside the images, so a render is a posed dataset (orbits included).
    let entries: Vec<PoseEntry> = cameras
        .iter()
        .map(|(name, camera)| PoseEntry::from_camera(name.clone(), camera))
        .collect();
    write_poses_json(&request.out.join("poses.json"), &entries)?;
    Ok(RenderSummary {
        images: cameras.len(),
        gaussians: gaussians.len(),
        seconds: start.elapsed().as_secs_f64(),
    })
}
