//! `nvs render RUN --cameras test|orbit|FILE.json --out DIR`: one PNG per camera, from a run folder or
//! from a 3DGS PLY made elsewhere.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use glam::{Mat3, Mat4, Vec3};

use super::train::BackgroundArg;
use crate::camera::Camera;
use crate::gpu::GpuContext;
use crate::render::rasterizer::{GpuGaussians, Rasterizer, RenderSettings};
use crate::scene::Split;
use crate::scene::poses_json::{PoseEntry, read_poses_json};
use crate::train::config::TrainConfig;
use crate::train::trainer::{cameras_path, config_path, point_cloud_path, render_file_name, render_rgb8};

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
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

/// A camera at `centre` looking at `target` with `up` pointing up in the image (OpenCV axes).
pub fn look_at(centre: Vec3, target: Vec3, up: Vec3, template: &Camera) -> Camera {
    let z = (target - centre).normalize();
    let mut x = z.cross(-up);
    if x.length_squared() < 1e-12 {
        x = z.any_orthonormal_vector();
    }
    let x = x.normalize();
    let y = z.cross(x);
    let c2w = Mat4::from_cols(x.extend(0.0), y.extend(0.0), z.extend(0.0), centre.extend(1.0));
    Camera::from_camera_to_world(
        template.width,
        template.height,
        [template.fx, template.fy, template.cx, template.cy],
        c2w,
    )
}

/// `frames` cameras around the scene the `reference` cameras look at: for cameras spread around an
/// object (a 360° capture), a circle about their mean up axis at their mean distance and height, all
/// looking at the point nearest to every optical axis; for a forward-facing capture, a small circle of
/// the cameras' own spread in the plane facing the scene (a spiral-like wobble).
pub fn orbit(reference: &[Camera], frames: usize) -> Vec<Camera> {
    let n = reference.len() as f32;
    let centres: Vec<Vec3> = reference.iter().map(Camera::centre).collect();
    let forwards: Vec<Vec3> = reference
        .iter()
        .map(|c| c.rotation.transpose() * Vec3::Z)
        .collect();
    let mean_centre = centres.iter().copied().sum::<Vec3>() / n;
    let mean_forward = forwards.iter().copied().sum::<Vec3>() / n;
    let up = -(reference
        .iter()
        .map(|c| c.rotation.transpose() * Vec3::Y)
        .sum::<Vec3>()
        / n)
        .normalize_or(Vec3::Z);
    // Least-squares point nearest to every optical axis: Σ(I − ddᵀ)·p = Σ(I − ddᵀ)·c.
    let mut a = Mat3::ZERO;
    let mut b = Vec3::ZERO;
    for (c, d) in centres.iter().zip(&forwards) {
        let m = Mat3::IDENTITY - Mat3::from_cols(*d * d.x, *d * d.y, *d * d.z);
        a += m;
        b += m * *c;
    }
    let spread = (centres
        .iter()
        .map(|c| (*c - mean_centre).length_squared())
        .sum::<f32>()
        / n)
        .sqrt();
    let forward_facing = mean_forward.length() > 0.9;
    let template = reference[0];
    if !forward_facing && a.determinant().abs() > 1e-6 {
        let target = a.inverse() * b;
        let rel: Vec<Vec3> = centres.iter().map(|c| *c - target).collect();
        let height = rel.iter().map(|r| r.dot(up)).sum::<f32>() / n;
        let radius = rel.iter().map(|r| (*r - up * r.dot(up)).length()).sum::<f32>() / n;
        let e1 = (rel[0] - up * rel[0].dot(up)).normalize_or(up.any_orthonormal_vector());
        let e2 = up.cross(e1);
        (0..frames)
            .map(|i| {
                let t = i as f32 / frames as f32 * std::f32::consts::TAU;
                let centre = target + up * height + (e1 * t.cos() + e2 * t.sin()) * radius;
                look_at(centre, target, up, &template)
            })
            .collect()
    } else {
        let forward = mean_forward.normalize_or(Vec3::Z);
        let depth = if a.determinant().abs() > 1e-6 {
            (a.inverse() * b - mean_centre).dot(forward).abs()
        } else {
            0.0
        };
        let depth = if depth.is_finite() && depth > 1e-3 {
            depth
        } else {
            4.0 * spread.max(1e-3)
        };
        let target = mean_centre + forward * depth;
        let e1 = up.cross(forward).normalize_or(forward.any_orthonormal_vector());
        let e2 = forward.cross(e1);
        let r = spread.max(1e-3);
        (0..frames)
            .map(|i| {
                let t = i as f32 / frames as f32 * std::f32::consts::TAU;
                look_at(
                    mean_centre + (e1 * t.cos() + e2 * t.sin()) * r,
                    target,
                    up,
                    &template,
                )
            })
            .collect()
    }
}

/// Cameras on a circle around Gaussians that come without any cameras: at 2.5× their spread.
fn orbit_around_points(means: &[[f32; 3]], size: u32, frames: usize) -> Vec<Camera> {
    let n = means.len().max(1) as f32;
    let centre = means.iter().map(|m| Vec3::from_array(*m)).sum::<Vec3>() / n;
    let spread = (means
        .iter()
        .map(|m| (Vec3::from_array(*m) - centre).length_squared())
        .sum::<f32>()
        / n)
        .sqrt()
        .max(1e-3);
    let template = Camera {
        width: size,
        height: size,
        fx: size as f32,
        fy: size as f32,
        cx: size as f32 / 2.0,
        cy: size as f32 / 2.0,
        rotation: Mat3::IDENTITY,
        translation: Vec3::ZERO,
    };
    (0..frames)
        .map(|i| {
            let t = i as f32 / frames as f32 * std::f32::consts::TAU;
            let eye = centre + Vec3::new(t.cos(), 0.4, t.sin()) * 2.5 * spread;
            look_at(eye, centre, Vec3::Y, &template)
        })
        .collect()
}

/// Each test view's own image, as the run loaded it (its size, composited on its background), under its
/// render's name in `dir`.
fn write_ground_truth(run: &Path, config: &TrainConfig, entries: &[PoseEntry], dir: &Path) -> Result<()> {
    let scene = super::eval::load_run_scene(run, config)?;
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

fn entries_cameras(entries: &[PoseEntry]) -> Vec<(String, Camera)> {
    entries
        .iter()
        .map(|e| (render_file_name(&e.file), e.camera()))
        .collect()
}

pub fn run(args: RenderArgs) -> Result<()> {
    let is_ply = args
        .run
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("ply"));
    let (ply, run_cameras, config): (PathBuf, Option<Vec<PoseEntry>>, Option<TrainConfig>) = if is_ply {
        (args.run.clone(), None, None)
    } else {
        ensure!(
            args.run.is_dir(),
            "{} is neither a run folder nor a .ply file",
            args.run.display()
        );
        let config = std::fs::read_to_string(config_path(&args.run))
            .ok()
            .map(|t| serde_json::from_str::<TrainConfig>(&t))
            .transpose()
            .with_context(|| format!("{} is not a valid config", config_path(&args.run).display()))?;
        let cams = cameras_path(&args.run);
        let cameras = if cams.is_file() {
            Some(read_poses_json(&cams)?)
        } else {
            None
        };
        (point_cloud_path(&args.run), cameras, config)
    };
    let gaussians =
        crate::io::ply::read_gaussians(&ply).with_context(|| format!("reading {}", ply.display()))?;
    ensure!(!gaussians.is_empty(), "{} holds no Gaussians", ply.display());
    let cameras: Vec<(String, Camera)> = match args.cameras.as_str() {
        "test" => {
            let Some(entries) = &run_cameras else {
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
                cameras_path(&args.run).display()
            );
            entries_cameras(&test)
        }
        "orbit" => {
            ensure!(
                args.frames >= 60,
                "an orbit has at least 60 frames (got --frames {})",
                args.frames
            );
            let path = match &run_cameras {
                Some(entries) if !entries.is_empty() => orbit(
                    &entries.iter().map(PoseEntry::camera).collect::<Vec<_>>(),
                    args.frames,
                ),
                _ => orbit_around_points(&gaussians.means, args.size, args.frames),
            };
            path.into_iter()
                .enumerate()
                .map(|(i, c)| (format!("orbit_{i:04}.png"), c))
                .collect()
        }
        file => {
            let entries = read_poses_json(Path::new(file))?;
            ensure!(!entries.is_empty(), "{file} lists no cameras");
            entries_cameras(&entries)
        }
    };
    ensure!(
        !args.gt || (args.cameras == "test" && config.is_some()),
        "--gt writes the test views' own images beside their renders: it needs a run folder and --cameras test"
    );
    let renders_dir = if args.gt {
        args.out.join("renders")
    } else {
        args.out.clone()
    };
    let prefix = if args.gt { "renders/" } else { "" };
    // Never a user's file: refuse names nvs did not write there, and the folders this render reads.
    let mut outputs: Vec<String> = cameras
        .iter()
        .map(|(name, _)| format!("{prefix}{name}"))
        .collect();
    if args.gt {
        outputs.extend(cameras.iter().map(|(name, _)| format!("gt/{name}")));
    }
    outputs.push("poses.json".to_string());
    let mut inputs: Vec<&Path> = vec![args.run.as_path()];
    if let Some(c) = &config {
        inputs.push(c.scene.as_path());
    }
    crate::io::outputs::claim_outputs(&args.out, &outputs, &inputs)?;
    if let (true, Some(config), Some(entries)) = (args.gt, &config, &run_cameras) {
        write_ground_truth(&args.run, config, entries, &args.out.join("gt"))?;
    }
    let background = match (args.background, &config) {
        (Some(b), _) => b.rgb(),
        (None, Some(c)) => c.background,
        (None, None) => [0.0; 3],
    };
    let active_sh_degree = config
        .as_ref()
        .map(|c| c.active_sh_degree(c.steps))
        .unwrap_or(gaussians.sh_degree);
    let settings = RenderSettings {
        background,
        active_sh_degree,
    };
    let ctx = GpuContext::new()?;
    let rasterizer = Rasterizer::new(&ctx)?;
    let gpu = GpuGaussians::upload(&ctx, &gaussians)?;
    let bar = indicatif::ProgressBar::new(cameras.len() as u64).with_style(
        indicatif::ProgressStyle::with_template("render {bar:30} {pos}/{len} [{elapsed}<{eta}]")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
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
    crate::scene::poses_json::write_poses_json(&args.out.join("poses.json"), &entries)?;
    crate::errln!(
        "rendered {} images of {} Gaussians in {:.1} s → {}",
        cameras.len(),
        gaussians.len(),
        start.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn orbit_circles_an_object_capture_and_looks_at_it() {
        let template = Camera {
            width: 32,
            height: 32,
            fx: 30.0,
            fy: 30.0,
            cx: 16.0,
            cy: 16.0,
            rotation: Mat3::IDENTITY,
            translation: Vec3::ZERO,
        };
        let target = Vec3::new(1.0, 2.0, 0.5);
        let refs: Vec<Camera> = (0..12)
            .map(|i| {
                let t = i as f32 * std::f32::consts::TAU / 12.0;
                look_at(
                    target + Vec3::new(3.0 * t.cos(), 1.0, 3.0 * t.sin()),
                    target,
                    Vec3::Y,
                    &template,
                )
            })
            .collect();
        let path = orbit(&refs, 60);
        assert_eq!(path.len(), 60);
        for cam in &path {
            // The target projects to the image centre, and the camera is 3 away horizontally, 1 up.
            let p = cam.project(target).unwrap();
            assert!((p - glam::Vec2::new(16.0, 16.0)).length() < 1e-2, "{p}");
            let rel = cam.centre() - target;
            assert!((rel.y - 1.0).abs() < 1e-3 && (Vec3::new(rel.x, 0.0, rel.z).length() - 3.0).abs() < 1e-3);
        }
        // Up stays up: a point above the target is above the image centre.
        assert!(path[0].project(target + Vec3::Y * 0.1).unwrap().y < 16.0);
    }
}
