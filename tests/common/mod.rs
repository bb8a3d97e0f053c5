//! Scenes the training tests share: a synthetic object rendered from an orbit of cameras.
#![allow(dead_code)] // each test binary uses its own part

use std::path::Path;

use glam::{Mat4, Vec3};
use nvs::camera::Camera;
use nvs::gpu::GpuContext;
use nvs::render::rasterizer::{GpuGaussians, Rasterizer, RenderSettings};
use nvs::render::{Gaussians, TileSize, gaussians::rgb_to_sh_dc};
use nvs::scene::poses_json::{PoseEntry, write_poses_json};
use nvs::scene::{LoadOptions, Scene, Split};
use rand::{RngExt, SeedableRng};

/// A colourful blob of `n` opaque Gaussians in the unit ball (SH degree 3, view-independent).
pub fn object(n: usize, seed: u64) -> Gaussians {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut g = Gaussians {
        sh_degree: 3,
        ..Default::default()
    };
    while g.len() < n {
        let p: [f32; 3] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        if p.iter().map(|v| v * v).sum::<f32>() > 1.0 {
            continue;
        }
        g.means.push(p);
        g.log_scales
            .push(std::array::from_fn(|_| rng.random_range(0.06f32..0.16).ln()));
        g.quats.push(std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
        g.raw_opacities.push(rng.random_range(1.0..4.0));
        let mut sh = vec![0.0; 48];
        for dc in &mut sh[..3] {
            *dc = rgb_to_sh_dc(rng.random_range(0.0..1.0));
        }
        g.sh.extend(sh);
    }
    g
}

/// Cameras on a sphere of radius 4 looking at the origin (OpenCV axes).
pub fn orbit_cameras(count: usize, size: u32) -> Vec<Camera> {
    (0..count)
        .map(|i| {
            let a = i as f32 * 2.399_963; // golden angle
            let y = 0.8 - 1.6 * (i as f32 + 0.5) / count as f32;
            let r = (1.0 - y * y).sqrt();
            let centre = Vec3::new(r * a.cos(), y, r * a.sin()) * 4.0;
            // OpenCV axes: z towards the origin, x = z × up, y = z × x (down).
            let z = (-centre).normalize();
            let x = z.cross(Vec3::Y).normalize();
            let y = z.cross(x);
            let c2w = Mat4::from_cols(x.extend(0.0), y.extend(0.0), z.extend(0.0), centre.extend(1.0));
            let f = size as f32 * 1.2;
            Camera::from_camera_to_world(size, size, [f, f, size as f32 / 2.0, size as f32 / 2.0], c2w)
        })
        .collect()
}

/// Renders `truth` from `cameras` into `dir` (PNGs + poses.json, every 4th view a test view) and loads it.
pub fn synthetic_scene(
    ctx: &GpuContext,
    raster: &Rasterizer,
    dir: &Path,
    truth: &Gaussians,
    cameras: &[Camera],
) -> Scene {
    std::fs::create_dir_all(dir).unwrap();
    let gpu = GpuGaussians::upload(ctx, truth).unwrap();
    let settings = RenderSettings {
        background: [1.0; 3],
        active_sh_degree: 0,
        tiles: TileSize::Px16,
    };
    let mut entries = Vec::new();
    for (i, cam) in cameras.iter().enumerate() {
        let img = nvs::render::rasterizer::render_rgb8(ctx, raster, &gpu, cam, &settings).unwrap();
        let file = format!("view_{i:02}.png");
        img.save(dir.join(&file)).unwrap();
        let split = if i % 4 == 0 { Split::Test } else { Split::Train };
        entries.push(PoseEntry {
            split: Some(split),
            ..PoseEntry::from_camera(file, cam)
        });
    }
    write_poses_json(&dir.join("poses.json"), &entries).unwrap();
    Scene::load(dir, &LoadOptions::default()).unwrap()
}
