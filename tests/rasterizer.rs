//! The wgpu rasterizer against the f64 CPU reference (`nvs::render::reference`), on lavapipe in CI:
//! forward per pixel, gradients per parameter lane and camera with both float-atomic paths, fuzzed
//! inputs, occlusion, and the too-large-scene error.

use nvs::camera::Camera;
use nvs::gpu::{GpuContext, GpuOptions};
use nvs::render::reference::{self, ReferenceOptions};
use nvs::render::{
    Gaussians, GpuGaussians, GpuGradients, RadiusTracking, Rasterizer, RenderSettings, TileSize,
};

fn context(float_atomics: bool) -> GpuContext {
    GpuContext::with_options(GpuOptions { float_atomics }).expect("a wgpu adapter (lavapipe in CI)")
}

/// Largest violation of `|gpu − cpu| ≤ abs + rel·|cpu|`, as (excess ratio, index, gpu, cpu).
#[derive(Debug, Default, Clone, Copy)]
#[allow(dead_code)] // the fields are read through Debug in the messages
struct Worst {
    ratio: f64,
    abs_error: f64,
    index: usize,
    gpu: f64,
    cpu: f64,
}

fn compare(
    gpu: impl IntoIterator<Item = f64>,
    cpu: impl IntoIterator<Item = f64>,
    abs: f64,
    rel: f64,
) -> Worst {
    let mut worst = Worst::default();
    for (index, (g, c)) in gpu.into_iter().zip(cpu).enumerate() {
        let error = (g - c).abs();
        let ratio = if error.is_nan() {
            f64::INFINITY
        } else {
            error / (abs + rel * c.abs())
        };
        worst.abs_error = worst.abs_error.max(error);
        if ratio > worst.ratio {
            worst = Worst {
                ratio,
                abs_error: worst.abs_error,
                index,
                gpu: g,
                cpu: c,
            };
        }
    }
    worst
}

fn forward_case(
    ctx: &GpuContext,
    rasterizer: &Rasterizer,
    n: usize,
    sh_degree: u32,
    size: (u32, u32),
    seed: u64,
) {
    let camera = reference::test_camera(size.0, size.1, seed);
    let scene = reference::random_scene(n, sh_degree, seed + 1, &camera);
    let background = [0.2, 0.5, 0.9];
    let gpu_scene = GpuGaussians::upload(ctx, &scene).unwrap();
    let cpu = reference::render(
        &scene,
        &camera,
        background.map(f64::from),
        sh_degree,
        &ReferenceOptions::default(),
    );
    // Every tile size composites each pixel's splats in the same order: the same image to the bit.
    let mut first: Option<(Vec<[f32; 4]>, Vec<f32>)> = None;
    for tiles in TileSize::ALL {
        let settings = RenderSettings {
            background,
            active_sh_degree: sh_degree,
            tiles,
        };
        let out = rasterizer.forward(ctx, &gpu_scene, &camera, &settings).unwrap();
        let rgba = out.read_rgba(ctx);
        let depth = out.read_depth(ctx);
        check_forward(&out, &rgba, &depth, &cpu, (n, sh_degree, size, tiles));
        match &first {
            None => first = Some((rgba, depth)),
            Some((rgba16, depth16)) => {
                let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(
                    same(rgba.as_flattened(), rgba16.as_flattened()) && same(&depth, depth16),
                    "the {tiles} render differs from the 16×16 one (n={n}, {size:?})"
                );
            }
        }
    }
}

fn check_forward(
    out: &nvs::render::RenderOutput,
    rgba: &[[f32; 4]],
    depth: &[f32],
    cpu: &reference::ReferenceImage,
    (n, sh_degree, size, tiles): (usize, u32, (u32, u32), TileSize),
) {
    let colour = compare(
        rgba.iter().flatten().map(|&v| f64::from(v)),
        cpu.rgba.iter().flatten().copied(),
        1e-5,
        0.01,
    );
    let depth_worst = compare(
        depth.iter().map(|&v| f64::from(v)),
        cpu.depth.iter().copied(),
        1e-5,
        0.01,
    );
    eprintln!(
        "forward n={n} sh={sh_degree} {}×{} tiles {tiles}: visible {} isects {}; rgba max |err| {:.2e} \
         (worst {:?}); depth max |err| {:.2e}",
        size.0,
        size.1,
        out.num_visible,
        out.num_intersections,
        colour.abs_error,
        colour,
        depth_worst.abs_error
    );
    assert!(
        colour.ratio <= 1.0,
        "rgba off the reference: {colour:?} (n={n}, sh={sh_degree}, {size:?}, {tiles})"
    );
    assert!(
        depth_worst.ratio <= 1.0,
        "depth off the reference: {depth_worst:?} (n={n}, {size:?}, {tiles})"
    );
}

#[test]
fn forward_matches_reference() {
    let ctx = context(true);
    let rasterizer = Rasterizer::new(&ctx).unwrap();
    forward_case(&ctx, &rasterizer, 1, 0, (37, 29), 1);
    forward_case(&ctx, &rasterizer, 16, 3, (64, 64), 2);
    forward_case(&ctx, &rasterizer, 16, 0, (83, 50), 3);
    forward_case(&ctx, &rasterizer, 300, 3, (120, 90), 4);
    forward_case(&ctx, &rasterizer, 50_000, 3, (96, 80), 5);
}

/// Deterministic pseudo-random upstream gradients in [−1, 1].
fn upstream(pixels: usize, seed: u64) -> (Vec<[f32; 4]>, Vec<f32>) {
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    let rgba = (0..pixels).map(|_| [next(), next(), next(), next()]).collect();
    let depth = (0..pixels).map(|_| 0.1 * next()).collect();
    (rgba, depth)
}

/// Tolerance `abs + rel·|cpu|`, where `abs` also grows with the group's largest value: a gradient is a
/// sum over pixels, so its f32 rounding scales with the size of the terms rather than of the sum.
fn check_group(name: &str, gpu: &[f32], cpu: &[f64], abs: f64, rel: f64) -> Worst {
    let scale = cpu.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let worst = compare(
        gpu.iter().map(|&v| f64::from(v)),
        cpu.iter().copied(),
        abs + 1e-5 * scale,
        rel,
    );
    eprintln!(
        "  {name:<18} max |cpu| {scale:.3e}, max |err| {:.3e}, worst {worst:?}",
        worst.abs_error
    );
    assert!(worst.ratio <= 1.0, "{name} gradient off the reference: {worst:?}");
    worst
}

/// How the kernels are built: float atomics native or CAS, subgroup sums or none, pixel quads per
/// invocation at 16×16 (lavapipe's defaults are native, subgroups, 8), and the tiles rendered with.
#[derive(Clone, Copy, Debug)]
struct Variant {
    float_atomics: bool,
    subgroups: bool,
    quads: u32,
    tiles: TileSize,
}

const DEFAULT: Variant = Variant {
    float_atomics: true,
    subgroups: true,
    quads: 8,
    tiles: TileSize::Px16,
};

/// [`DEFAULT`] on 8×8 tiles (lavapipe: 8 lanes of 2 quads).
const SMALL_TILES: Variant = Variant {
    tiles: TileSize::Px8,
    ..DEFAULT
};

fn variant_context(variant: Variant) -> (GpuContext, Rasterizer) {
    let mut ctx = context(variant.float_atomics);
    ctx.subgroups &= variant.subgroups;
    let rasterizer = Rasterizer::with_pixel_quads(&ctx, variant.quads).unwrap();
    (ctx, rasterizer)
}

fn backward_case(variant: Variant, n: usize, sh_degree: u32, size: (u32, u32), seed: u64, with_depth: bool) {
    backward_case_active(variant, n, (sh_degree, sh_degree), size, seed, with_depth);
}

/// [`backward_case`] with Gaussians of SH degree `degrees.0` rendered at the active degree `degrees.1`
/// (as training raises it): coefficients above it get zero gradient.
fn backward_case_active(
    variant: Variant,
    n: usize,
    degrees: (u32, u32),
    size: (u32, u32),
    seed: u64,
    with_depth: bool,
) {
    let (stored, sh_degree) = degrees;
    let (ctx, rasterizer) = variant_context(variant);
    let camera = reference::test_camera(size.0, size.1, seed);
    let scene = reference::random_scene(n, stored, seed + 1, &camera);
    let background = [0.3, 0.1, 0.6];
    let settings = RenderSettings {
        background,
        active_sh_degree: sh_degree,
        tiles: variant.tiles,
    };
    let gpu_scene = GpuGaussians::upload(&ctx, &scene).unwrap();
    let out = rasterizer.forward(&ctx, &gpu_scene, &camera, &settings).unwrap();
    let pixels = (size.0 * size.1) as usize;
    let (v_rgba, mut v_depth) = upstream(pixels, seed + 2);
    if !with_depth {
        v_depth.iter_mut().for_each(|v| *v = 0.0);
    }
    let v_rgba_gpu = ctx.storage_from("v_rgba", &v_rgba);
    let v_depth_gpu = ctx.storage_from("v_depth", &v_depth);
    let grads = GpuGradients::new(&ctx, scene.len() as u32, stored);
    rasterizer
        .backward(
            &ctx,
            &gpu_scene,
            &camera,
            &settings,
            &out,
            &v_rgba_gpu,
            with_depth.then_some(&v_depth_gpu),
            &grads,
        )
        .unwrap();
    let gpu = grads.read(&ctx);
    let cpu = reference::render_backward(
        &scene,
        &camera,
        background.map(f64::from),
        sh_degree,
        &ReferenceOptions::default(),
        &v_rgba.iter().map(|p| p.map(f64::from)).collect::<Vec<_>>(),
        &v_depth.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
    );
    eprintln!(
        "backward n={n} sh={sh_degree} of {stored} {}×{} {variant:?} depth={with_depth}: visible {}",
        size.0, size.1, out.num_visible
    );
    let (abs, rel) = (1e-4, 1e-3);
    let flat3 = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<_>>();
    let flat3d = |v: &[[f64; 3]]| v.iter().flatten().copied().collect::<Vec<_>>();
    check_group(
        "means",
        &flat3(&gpu.gaussians.means),
        &flat3d(&cpu.means),
        abs,
        rel,
    );
    check_group(
        "log_scales",
        &flat3(&gpu.gaussians.log_scales),
        &flat3d(&cpu.log_scales),
        abs,
        rel,
    );
    check_group(
        "quats",
        &gpu.gaussians.quats.iter().flatten().copied().collect::<Vec<_>>(),
        &cpu.quats.iter().flatten().copied().collect::<Vec<_>>(),
        abs,
        rel,
    );
    check_group(
        "raw_opacities",
        &gpu.gaussians.raw_opacities,
        &cpu.raw_opacities,
        abs,
        rel,
    );
    check_group("sh", &gpu.gaussians.sh, &cpu.sh, abs, rel);
    check_group(
        "camera_rotation",
        &gpu.camera_rotation.iter().flatten().copied().collect::<Vec<_>>(),
        &cpu.camera_rotation.iter().flatten().copied().collect::<Vec<_>>(),
        abs,
        rel,
    );
    check_group(
        "camera_translation",
        &gpu.camera_translation,
        &cpu.camera_translation,
        abs,
        rel,
    );
}

#[test]
fn gradients_match_reference_native_atomics() {
    backward_case(DEFAULT, 1, 0, (37, 29), 11, true);
    backward_case(DEFAULT, 16, 3, (64, 48), 12, true);
    backward_case(DEFAULT, 200, 3, (90, 70), 13, false);
    backward_case(DEFAULT, 3000, 3, (100, 84), 14, true);
    // Every SH layout the kernels read (rows of 3, 12, 27 and 48 floats) at every active degree below
    // the stored one.
    backward_case(DEFAULT, 200, 2, (90, 70), 15, true);
    for (stored, active) in [(1, 0), (2, 1), (3, 0), (3, 1), (3, 2)] {
        backward_case_active(
            DEFAULT,
            200,
            (stored, active),
            (90, 70),
            16 + u64::from(4 * stored + active),
            true,
        );
    }
    backward_case(SMALL_TILES, 1, 0, (37, 29), 31, true);
    backward_case(SMALL_TILES, 200, 3, (90, 70), 32, false);
    backward_case(SMALL_TILES, 3000, 3, (100, 84), 33, true);
    backward_case_active(SMALL_TILES, 200, (3, 1), (90, 70), 34, true);
}

#[test]
fn gradients_match_reference_cas_atomics() {
    let cas = Variant {
        float_atomics: false,
        ..DEFAULT
    };
    backward_case(cas, 16, 1, (50, 40), 21, true);
    backward_case(cas, 200, 3, (90, 70), 22, true);
    backward_case(
        Variant {
            tiles: TileSize::Px8,
            ..cas
        },
        200,
        3,
        (90, 70),
        23,
        true,
    );
}

#[test]
fn other_kernel_variants_match_reference() {
    for (i, variant) in [
        Variant {
            float_atomics: true,
            subgroups: false,
            quads: 1,
            tiles: TileSize::Px16,
        },
        Variant {
            float_atomics: false,
            subgroups: false,
            quads: 2,
            tiles: TileSize::Px16,
        },
        Variant {
            float_atomics: true,
            subgroups: true,
            quads: 1,
            tiles: TileSize::Px16,
        },
        Variant {
            float_atomics: false,
            subgroups: true,
            quads: 4,
            tiles: TileSize::Px16,
        },
        // 8×8 through workgroup memory: 16 invocations of one quad each, with and without subgroups.
        Variant {
            float_atomics: true,
            subgroups: false,
            quads: 4,
            tiles: TileSize::Px8,
        },
        Variant {
            float_atomics: false,
            subgroups: true,
            quads: 1,
            tiles: TileSize::Px8,
        },
    ]
    .into_iter()
    .enumerate()
    {
        let (ctx, rasterizer) = variant_context(variant);
        forward_case(&ctx, &rasterizer, 400, 3, (75, 61), 61 + i as u64);
        backward_case(variant, 150, 2, (70, 52), 71 + i as u64, true);
    }
}

/// Every value of the image, depth and every gradient is finite.
fn assert_all_finite(ctx: &GpuContext, scene: &Gaussians, camera: &Camera, what: &str) {
    let rasterizer = Rasterizer::new(ctx).unwrap();
    let settings = RenderSettings {
        background: [0.1, 0.2, 0.3],
        active_sh_degree: scene.sh_degree,
        tiles: TileSize::Px16,
    };
    let gpu_scene = GpuGaussians::upload(ctx, scene).unwrap();
    let out = rasterizer.forward(ctx, &gpu_scene, camera, &settings).unwrap();
    let rgba = out.read_rgba(ctx);
    let depth = out.read_depth(ctx);
    assert!(
        rgba.iter().flatten().all(|v| v.is_finite()),
        "{what}: non-finite pixel"
    );
    assert!(depth.iter().all(|v| v.is_finite()), "{what}: non-finite depth");
    let pixels = (camera.width * camera.height) as usize;
    let (v_rgba, v_depth) = upstream(pixels, 99);
    let v_rgba = ctx.storage_from("v_rgba", &v_rgba);
    let v_depth = ctx.storage_from("v_depth", &v_depth);
    let grads = GpuGradients::new(ctx, gpu_scene.count, scene.sh_degree);
    rasterizer
        .backward(
            ctx,
            &gpu_scene,
            camera,
            &settings,
            &out,
            &v_rgba,
            Some(&v_depth),
            &grads,
        )
        .unwrap();
    let g = grads.read(ctx);
    let all = g
        .gaussians
        .means
        .iter()
        .flatten()
        .chain(g.gaussians.log_scales.iter().flatten())
        .chain(g.gaussians.quats.iter().flatten())
        .chain(&g.gaussians.raw_opacities)
        .chain(&g.gaussians.sh)
        .chain(g.camera_rotation.iter().flatten())
        .chain(&g.camera_translation);
    for v in all {
        assert!(v.is_finite(), "{what}: non-finite gradient {v}");
    }
    eprintln!(
        "{what}: {} Gaussians, {} visible, all finite",
        scene.len(),
        out.num_visible
    );
}

/// Writes one extreme value into Gaussian `i` of the scene.
type Corruption<'a> = dyn Fn(&mut Gaussians, usize) + 'a;

#[test]
fn fuzzed_inputs_stay_finite() {
    for float_atomics in [true, false] {
        let ctx = context(float_atomics);
        let camera = reference::test_camera(70, 45, 31);
        assert_all_finite(
            &ctx,
            &Gaussians {
                sh_degree: 2,
                ..Default::default()
            },
            &camera,
            "empty scene",
        );

        let mut scene = reference::random_scene(64, 3, 32, &camera);
        let k = scene.sh_stride() * 3;
        let centre = camera.centre();
        let forward = camera.rotation.transpose() * glam::Vec3::Z;
        let behind = centre - forward * 2.0;
        let on_plane = centre + camera.rotation.transpose() * glam::Vec3::X * 0.5;
        let specials: [(usize, &Corruption); 20] = [
            (0, &|s, i| s.means[i][0] = f32::NAN),
            (1, &|s, i| s.means[i][1] = f32::INFINITY),
            (2, &|s, i| s.log_scales[i][2] = f32::NAN),
            (3, &|s, i| s.log_scales[i] = [f32::INFINITY; 3]),
            (4, &|s, i| s.quats[i] = [f32::NAN, 0.0, 0.0, 0.0]),
            (5, &|s, i| s.quats[i] = [0.0; 4]),
            (6, &|s, i| s.quats[i] = [1e-30, 0.0, 0.0, 0.0]),
            (7, &|s, i| s.raw_opacities[i] = f32::NAN),
            (8, &|s, i| s.raw_opacities[i] = f32::NEG_INFINITY),
            (9, &|s, i| s.raw_opacities[i] = 1e30),
            (10, &|s, i| s.sh[i * k] = f32::INFINITY),
            (11, &|s, i| s.log_scales[i] = [50.0; 3]),
            (12, &|s, i| s.log_scales[i] = [30.0, -30.0, 0.0]),
            (13, &|s, i| s.log_scales[i] = [-50.0; 3]),
            (14, &|s, i| s.log_scales[i] = [10.0, 10.0, -40.0]),
            (15, &|s, i| s.means[i] = [1e30, 1e30, 1e30]),
            (16, &|s, i| s.sh[i * k + 1] = 1e30),
            (17, &|s, i| s.quats[i] = [1e30, 1e30, 0.0, 0.0]),
            (18, &|s, i| s.raw_opacities[i] = -1e30),
            (19, &|s, i| s.sh[i * k + 5] = f32::NAN),
        ];
        for (i, f) in specials {
            f(&mut scene, i);
        }
        scene.means[20] = behind.to_array();
        scene.means[21] = on_plane.to_array();
        scene.means[22] = centre.to_array();
        scene.means[23] = (centre + forward * 0.0101).to_array();
        scene.log_scales[23] = [2.0; 3];
        assert_all_finite(&ctx, &scene, &camera, "fuzzed scene");
    }
}

#[test]
fn hidden_gaussian_gets_zero_gradient() {
    let ctx = context(true);
    let rasterizer = Rasterizer::new(&ctx).unwrap();
    let camera = reference::test_camera(48, 40, 41);
    let to_world = |p: glam::Vec3| (camera.rotation.transpose() * (p - camera.translation)).to_array();
    // Three huge opaque layers in front of the optical axis, one small Gaussian well behind them.
    let mut scene = Gaussians {
        sh_degree: 0,
        ..Default::default()
    };
    let axis_point = |z: f32| {
        glam::Vec3::new(
            (camera.cx - 24.0) / camera.fx * z,
            (camera.cy - 20.0) / camera.fy * z,
            z,
        )
    };
    for (i, z) in [2.0f32, 2.1, 2.2, 4.0].into_iter().enumerate() {
        let hidden = i == 3;
        scene.means.push(to_world(axis_point(z)));
        scene.log_scales.push(if hidden { [-2.5; 3] } else { [3.0; 3] });
        scene.quats.push([1.0, 0.0, 0.0, 0.0]);
        scene.raw_opacities.push(if hidden { 3.0 } else { 20.0 });
        scene.sh.extend([0.5, -0.3, 0.2]);
    }
    let settings = RenderSettings {
        background: [0.5; 3],
        active_sh_degree: 0,
        tiles: TileSize::Px16,
    };
    let gpu_scene = GpuGaussians::upload(&ctx, &scene).unwrap();
    let out = rasterizer.forward(&ctx, &gpu_scene, &camera, &settings).unwrap();
    assert_eq!(
        out.num_visible, 4,
        "every Gaussian, the hidden one too, survives culling"
    );
    let pixels = (camera.width * camera.height) as usize;
    let (v_rgba, v_depth) = upstream(pixels, 5);
    let v_rgba_gpu = ctx.storage_from("v_rgba", &v_rgba);
    let v_depth_gpu = ctx.storage_from("v_depth", &v_depth);
    let grads = GpuGradients::new(&ctx, 4, 0);
    rasterizer
        .backward(
            &ctx,
            &gpu_scene,
            &camera,
            &settings,
            &out,
            &v_rgba_gpu,
            Some(&v_depth_gpu),
            &grads,
        )
        .unwrap();
    let g = grads.read(&ctx);
    let hidden = [
        g.gaussians.means[3].as_slice(),
        &g.gaussians.log_scales[3],
        &g.gaussians.quats[3],
        &[g.gaussians.raw_opacities[3]],
        &g.gaussians.sh[9..12],
    ]
    .concat();
    assert!(
        hidden.iter().all(|&v| v == 0.0),
        "hidden Gaussian got gradient {hidden:?}"
    );
    assert_eq!(g.visible, vec![1, 1, 1, 1]);
    let front: f32 = g.gaussians.sh[0..3].iter().map(|v| v.abs()).sum();
    assert!(front > 0.0, "the front layer must get colour gradient");
    // The reference agrees that the hidden one gets nothing.
    let cpu = reference::render_backward(
        &scene,
        &camera,
        [0.5; 3],
        0,
        &ReferenceOptions::default(),
        &v_rgba.iter().map(|p| p.map(f64::from)).collect::<Vec<_>>(),
        &v_depth.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
    );
    assert!(cpu.means[3].iter().chain(&cpu.log_scales[3]).all(|&v| v == 0.0));
}

#[test]
fn too_large_scene_is_a_clear_error() {
    let ctx = context(true);
    let rasterizer = Rasterizer::new(&ctx).unwrap();
    let limit = ctx.limits.max_storage_buffer_binding_size;
    // An image whose RGBA buffer exceeds one storage binding.
    let side = ((limit / 16) as f64).sqrt() as u32 + 16;
    let camera = Camera {
        width: side,
        height: side,
        ..reference::test_camera(64, 64, 51)
    };
    let scene = reference::random_scene(4, 0, 52, &reference::test_camera(64, 64, 51));
    let gpu_scene = GpuGaussians::upload(&ctx, &scene).unwrap();
    let settings = RenderSettings {
        background: [0.0; 3],
        active_sh_degree: 0,
        tiles: TileSize::Px16,
    };
    let error = format!(
        "{:#}",
        rasterizer
            .forward(&ctx, &gpu_scene, &camera, &settings)
            .err()
            .expect("an error")
    );
    assert!(
        error.contains("max_storage_buffer_binding_size"),
        "unclear error: {error}"
    );
    // More Gaussians than one SH binding holds: refused before anything is uploaded.
    let n = (limit / (16 * 3 * 4)) as usize + 1;
    let scene = Gaussians {
        sh_degree: 3,
        means: vec![[0.0; 3]; n],
        log_scales: vec![[0.0; 3]; n],
        quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
        raw_opacities: vec![0.0; n],
        sh: vec![0.0; n * 48],
    };
    let error = format!(
        "{:#}",
        GpuGaussians::upload(&ctx, &scene).err().expect("an error")
    );
    assert!(
        error.contains("max_storage_buffer_binding_size"),
        "unclear error: {error}"
    );
}

/// The screen radii the trainer bounds: per Gaussian the larger half extent of its `α ≥ 1/255` box,
/// whole pixels, raised to the largest over the renders, the render's largest, and the intersections of
/// the splats above a radius, against the f64 projection.
#[test]
fn screen_radii_match_reference_extents() {
    let ctx = context(true);
    let rasterizer = Rasterizer::new(&ctx).unwrap();
    let first = reference::test_camera(70, 50, 3);
    // The second view a little closer and aside, so each Gaussian's radius differs between the two.
    let second = Camera {
        translation: first.translation + glam::Vec3::new(0.2, -0.1, -0.3),
        ..first
    };
    let cameras = [first, second];
    let scene = reference::random_scene(300, 1, 5, &cameras[0]);
    let gpu_scene = GpuGaussians::upload(&ctx, &scene).unwrap();
    let settings = RenderSettings {
        background: [0.0; 3],
        active_sh_degree: 1,
        tiles: TileSize::Px16,
    };
    let radii = ctx.storage_zeroed("radii", 300 * 4);
    let mut expected = vec![0.0f64; 300];
    for camera in &cameras {
        let projected = reference::project_all(&scene, camera, 1);
        let reference_radii: Vec<Option<(f64, u32)>> = projected
            .iter()
            .map(|p| {
                p.as_ref().map(|p| {
                    let tiles = (p.tile_max[0] - p.tile_min[0]) * (p.tile_max[1] - p.tile_min[1]);
                    (p.extent[0].max(p.extent[1]).ceil(), tiles)
                })
            })
            .collect();
        // Oversized above the median radius of the visible splats.
        let mut sorted: Vec<f64> = reference_radii.iter().flatten().map(|r| r.0).collect();
        sorted.sort_by(f64::total_cmp);
        let above = sorted[sorted.len() / 2] as u32;
        let tracking = RadiusTracking {
            radii: &radii,
            oversized_above: above,
        };
        let out = rasterizer
            .forward_tracking_radii(&ctx, &gpu_scene, camera, &settings, Some(tracking))
            .unwrap();
        let mut largest = 0.0f64;
        // The oversized intersections, bracketed: a radius within a pixel of the bound may fall either way.
        let (mut surely, mut maybe) = (0u32, 0u32);
        for (i, r) in reference_radii.iter().enumerate() {
            if let Some((r, tiles)) = *r {
                expected[i] = expected[i].max(r);
                largest = largest.max(r);
                if r > f64::from(above) + 1.0 {
                    surely += tiles;
                }
                if r > f64::from(above) - 1.0 {
                    maybe += tiles;
                }
            }
        }
        assert!(largest > 0.0, "nothing visible");
        assert!(
            (f64::from(out.max_screen_radius) - largest).abs() <= 1.0,
            "largest radius {} px, reference {largest}",
            out.max_screen_radius
        );
        assert!(
            surely > 0 && maybe < out.num_intersections,
            "the bound {above} px splits nothing: {surely}..{maybe} of {}",
            out.num_intersections
        );
        assert!(
            (surely..=maybe).contains(&out.oversized_intersections),
            "{} intersections above {above} px, reference {surely}..{maybe}",
            out.oversized_intersections
        );
    }
    let got: Vec<u32> = ctx.read_buffer(&radii, 300);
    let visible = expected.iter().filter(|&&r| r > 0.0).count();
    assert!(visible > 100, "only {visible} of 300 Gaussians visible");
    for (i, (&g, &e)) in got.iter().zip(&expected).enumerate() {
        // Ceil of f32 against ceil of f64: one pixel apart at most, at an integer boundary.
        assert!(
            (f64::from(g) - e).abs() <= 1.0,
            "Gaussian {i}: radius {g} px, reference {e}"
        );
    }
}
