//! The CPU reference rasterizer against hand-computed values and its own gradients against central
//! finite differences, lane by lane; hidden-Gaussian and fuzz checks.

use glam::{Mat3, Vec3};
use nvs::camera::Camera;
use nvs::render::Gaussians;
use nvs::render::reference::{
    Camera64, ReferenceGradients, ReferenceOptions, Scene64, branches, project, random_scene, render,
    render_backward, render_backward_f64, render_f64, test_camera,
};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

const EPS: f64 = 1e-6;
const ABS_TOL: f64 = 1e-6;
const REL_TOL: f64 = 1e-4;

const SMOOTH: ReferenceOptions = ReferenceOptions { smooth_cutoff: true };
const HARD: ReferenceOptions = ReferenceOptions { smooth_cutoff: false };

#[derive(Clone, Copy, Debug)]
enum Lane {
    Mean(usize, usize),
    LogScale(usize, usize),
    Quat(usize, usize),
    Opacity(usize),
    Sh(usize),
    Rotation(usize, usize),
    Translation(usize),
}

fn lanes(scene: &Scene64) -> Vec<Lane> {
    let mut lanes = Vec::new();
    for i in 0..scene.len() {
        lanes.extend((0..3).map(|a| Lane::Mean(i, a)));
        lanes.extend((0..3).map(|a| Lane::LogScale(i, a)));
        lanes.extend((0..4).map(|a| Lane::Quat(i, a)));
        lanes.push(Lane::Opacity(i));
    }
    lanes.extend((0..scene.sh.len()).map(Lane::Sh));
    lanes.extend((0..9).map(|k| Lane::Rotation(k / 3, k % 3)));
    lanes.extend((0..3).map(Lane::Translation));
    lanes
}

fn perturbed(scene: &Scene64, camera: &Camera64, lane: Lane, delta: f64) -> (Scene64, Camera64) {
    let (mut scene, mut camera) = (scene.clone(), *camera);
    match lane {
        Lane::Mean(i, a) => scene.means[i][a] += delta,
        Lane::LogScale(i, a) => scene.log_scales[i][a] += delta,
        Lane::Quat(i, a) => scene.quats[i][a] += delta,
        Lane::Opacity(i) => scene.raw_opacities[i] += delta,
        Lane::Sh(k) => scene.sh[k] += delta,
        Lane::Rotation(i, j) => camera.rotation[i][j] += delta,
        Lane::Translation(i) => camera.translation[i] += delta,
    }
    (scene, camera)
}

fn analytic(grads: &ReferenceGradients, lane: Lane) -> f64 {
    match lane {
        Lane::Mean(i, a) => grads.means[i][a],
        Lane::LogScale(i, a) => grads.log_scales[i][a],
        Lane::Quat(i, a) => grads.quats[i][a],
        Lane::Opacity(i) => grads.raw_opacities[i],
        Lane::Sh(k) => grads.sh[k],
        Lane::Rotation(i, j) => grads.camera_rotation[i][j],
        Lane::Translation(i) => grads.camera_translation[i],
    }
}

/// Random fixed weights of the loss `L = Σ w·rgba + Σ u·depth`.
fn loss_weights(pixels: usize, seed: u64) -> (Vec<[f64; 4]>, Vec<f64>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let w = (0..pixels)
        .map(|_| [0; 4].map(|_| rng.random_range(-1.0..1.0)))
        .collect();
    let u = (0..pixels).map(|_| rng.random_range(-0.3..0.3)).collect();
    (w, u)
}

struct Case<'a> {
    scene: &'a Scene64,
    camera: &'a Camera64,
    background: [f64; 3],
    degree: u32,
    options: ReferenceOptions,
}

impl Case<'_> {
    fn loss(&self, scene: &Scene64, camera: &Camera64, w: &[[f64; 4]], u: &[f64]) -> f64 {
        let image = render_f64(scene, camera, self.background, self.degree, &self.options);
        let colour: f64 = image
            .rgba
            .iter()
            .zip(w)
            .map(|(c, w)| (0..4).map(|k| c[k] * w[k]).sum::<f64>())
            .sum();
        colour + image.depth.iter().zip(u).map(|(d, u)| d * u).sum::<f64>()
    }
}

struct Report {
    compared: usize,
    skipped: usize,
    nonzero: usize,
    largest_abs_error: f64,
    /// The largest `|fd − analytic| / (ABS_TOL + REL_TOL·|fd|)`: below 1 passes.
    largest_tolerance_fraction: f64,
}

/// Compares every lane's analytic gradient with a central difference; lanes whose ±EPS renders took
/// different branches than the unperturbed one (a discontinuity inside the stencil) are skipped.
fn check_every_lane(case: &Case, seed: u64) -> Report {
    let pixels = case.camera.width as usize * case.camera.height as usize;
    let (w, u) = loss_weights(pixels, seed);
    let grads = render_backward_f64(
        case.scene,
        case.camera,
        case.background,
        case.degree,
        &case.options,
        &w,
        &u,
    );
    let reference_branches = branches(case.scene, case.camera, case.degree, &case.options);
    let mut report = Report {
        compared: 0,
        skipped: 0,
        nonzero: 0,
        largest_abs_error: 0.0,
        largest_tolerance_fraction: 0.0,
    };
    let mut failures = Vec::new();
    for lane in lanes(case.scene) {
        let (scene_plus, camera_plus) = perturbed(case.scene, case.camera, lane, EPS);
        let (scene_minus, camera_minus) = perturbed(case.scene, case.camera, lane, -EPS);
        let same_branches = branches(&scene_plus, &camera_plus, case.degree, &case.options)
            == reference_branches
            && branches(&scene_minus, &camera_minus, case.degree, &case.options) == reference_branches;
        if !same_branches {
            report.skipped += 1;
            continue;
        }
        let fd = (case.loss(&scene_plus, &camera_plus, &w, &u)
            - case.loss(&scene_minus, &camera_minus, &w, &u))
            / (2.0 * EPS);
        let exact = analytic(&grads, lane);
        let error = (fd - exact).abs();
        let fraction = error / (ABS_TOL + REL_TOL * fd.abs());
        report.compared += 1;
        report.nonzero += usize::from(exact != 0.0);
        report.largest_abs_error = report.largest_abs_error.max(error);
        report.largest_tolerance_fraction = report.largest_tolerance_fraction.max(fraction);
        if fraction.is_nan() || fraction > 1.0 {
            failures.push(format!(
                "{lane:?}: finite difference {fd:.9e}, analytic {exact:.9e}"
            ));
        }
    }
    assert!(
        failures.is_empty(),
        "{} lanes disagree:\n{}",
        failures.len(),
        failures.join("\n")
    );
    report
}

fn print_report(name: &str, report: &Report) {
    println!(
        "{name}: {} lanes compared ({} nonzero), {} skipped at a discontinuity, largest |fd − analytic| \
         {:.2e}, largest error / tolerance {:.3}",
        report.compared,
        report.nonzero,
        report.skipped,
        report.largest_abs_error,
        report.largest_tolerance_fraction
    );
}

/// Moves Gaussian `index` to the camera point that projects to pixel (u, v) at depth z, with an
/// isotropic screen size of `size_px` pixels.
fn place(gaussians: &mut Gaussians, index: usize, camera: &Camera, [u, v, z]: [f32; 3], size_px: f32) {
    let camera_point = Vec3::new(
        (u - camera.cx) / camera.fx * z,
        (v - camera.cy) / camera.fy * z,
        z,
    );
    gaussians.means[index] = (camera.rotation.transpose() * (camera_point - camera.translation)).to_array();
    gaussians.log_scales[index] = [(size_px * z / camera.fx).ln(); 3];
}

/// Eight Gaussians: one beyond the right frustum clamp reaching into the image, one partially hidden
/// behind a nearly opaque one, three stacked opaque ones (α clamped at 0.99) that stop a pixel, the
/// rest random.
fn eight_gaussian_scene(camera: &Camera) -> Gaussians {
    let mut gaussians = random_scene(8, 3, 11, camera);
    let (w, h) = (camera.width as f32, camera.height as f32);
    place(&mut gaussians, 0, camera, [1.25 * w, 0.5 * h, 4.0], 3.5);
    gaussians.raw_opacities[0] = 2.0;
    place(&mut gaussians, 1, camera, [10.0, 8.0, 3.0], 2.0);
    gaussians.raw_opacities[1] = 3.0;
    place(&mut gaussians, 2, camera, [11.5, 8.5, 5.0], 3.0);
    for (index, z) in [(3, 2.0), (4, 2.2), (5, 2.4)] {
        place(&mut gaussians, index, camera, [5.5, 4.5, z], 1.5);
        gaussians.raw_opacities[index] = 7.0;
    }
    gaussians
}

fn background() -> [f64; 3] {
    [0.2, 0.5, 0.9]
}

#[test]
fn single_isotropic_gaussian_matches_hand_computation() {
    // Identity camera; an isotropic Gaussian on the optical axis with only the DC and the −C1·x term.
    let camera = Camera {
        width: 16,
        height: 12,
        fx: 20.0,
        fy: 20.0,
        cx: 7.0,
        cy: 5.0,
        rotation: Mat3::IDENTITY,
        translation: Vec3::ZERO,
    };
    let (z, scale, raw_opacity, dc, x_term) = (2.0f64, 0.1f64, 1.5f64, 0.7f64, 0.4f64);
    let mut sh = vec![0.0f32; 4 * 3];
    sh[0] = dc as f32; // red DC
    sh[3 * 3] = x_term as f32; // red, coefficient 3 (−C1·x)
    let gaussians = Gaussians {
        sh_degree: 1,
        means: vec![[0.0, 0.0, z as f32]],
        log_scales: vec![[(scale as f32).ln(); 3]],
        quats: vec![[0.3, 0.0, 0.0, 0.0]],
        raw_opacities: vec![raw_opacity as f32],
        sh,
    };
    let bg = background();
    let image = render(&gaussians, &camera, bg, 1, &HARD);
    let variance = (20.0 * scale / z).powi(2) + 0.3;
    let opacity = 1.0 / (1.0 + (-raw_opacity).exp());
    // The view direction is +z, so x = 0 and the degree-1 term vanishes.
    let red = dc * 0.28209479177387814 + 0.5;
    // The last pixel is beyond the 1/255 cutoff: background only.
    for (px, py) in [(7usize, 5usize), (6, 5), (9, 3), (8, 6), (3, 8)] {
        let (dx, dy) = (7.0 - (px as f64 + 0.5), 5.0 - (py as f64 + 0.5));
        let alpha = opacity * (-(dx * dx + dy * dy) / (2.0 * variance)).exp();
        let alpha = if alpha < 1.0 / 255.0 { 0.0 } else { alpha };
        let pixel = py * 16 + px;
        let expected = [
            alpha * red + (1.0 - alpha) * bg[0],
            0.5 * alpha + (1.0 - alpha) * bg[1],
        ];
        assert!(
            (image.rgba[pixel][0] - expected[0]).abs() < 1e-6,
            "pixel {px},{py} red"
        );
        assert!(
            (image.rgba[pixel][1] - expected[1]).abs() < 1e-6,
            "pixel {px},{py} green"
        );
        assert!(
            (image.rgba[pixel][3] - alpha).abs() < 1e-6,
            "pixel {px},{py} alpha"
        );
        assert!(
            (image.depth[pixel] - alpha * z).abs() < 1e-6,
            "pixel {px},{py} depth"
        );
    }
    let projected = project(&gaussians, 0, &camera, 1).expect("visible");
    // 1e-6: the f32 log-scale holds 0.1 only to f32 precision.
    assert!((projected.cov2d[0] - variance).abs() < 1e-6 && projected.cov2d[1].abs() < 1e-12);
    let expected_extent = (2.0 * (255.0 * opacity).ln() * variance).sqrt();
    assert!((projected.extent[0] - expected_extent).abs() < 1e-6);
    assert_eq!((projected.tile_min, projected.tile_max), ([0, 0], [1, 1]));

    // Off axis the −C1·x term shows: move the camera so the Gaussian is seen along (−0.3, 0, 2).
    let shifted = Camera {
        translation: Vec3::new(-0.3, 0.0, 0.0),
        ..camera
    };
    let projected = project(&gaussians, 0, &shifted, 1).expect("visible");
    let view_x = -0.3 / (0.09f64 + 4.0).sqrt();
    let expected_red = red - 0.4886025119029199 * x_term * view_x;
    assert!(
        (projected.colour[0] - expected_red).abs() < 1e-6,
        "{:?}",
        projected.colour
    );
}

#[test]
fn clamp_and_early_stop_match_hand_composite() {
    // Four isotropic Gaussians on the optical axis, centred on pixel (7, 5), so G = 1 there and α = o:
    // α = 0.995 → 0.99 (clamped), then 0.98 (T = 2e-4), then 0.9 (T would be 2e-5 < 1e-4: stop), and
    // 0.3 behind it, which would leave T ≥ 1e-4 and must not be composited either.
    let camera = Camera {
        width: 16,
        height: 12,
        fx: 20.0,
        fy: 21.0,
        cx: 7.5,
        cy: 5.5,
        rotation: Mat3::IDENTITY,
        translation: Vec3::ZERO,
    };
    let alphas = [0.995f64, 0.98, 0.9, 0.3];
    let raw: Vec<f32> = alphas.iter().map(|a| (a / (1.0 - a)).ln() as f32).collect();
    let reds = [0.1f64, 0.4, 0.7, 1.0];
    let mut sh = Vec::new();
    for red in reds {
        sh.extend([((red - 0.5) / 0.28209479177387814) as f32, 0.0, 0.0]);
    }
    let depths = [2.0f32, 3.0, 4.0, 5.0];
    let gaussians = Gaussians {
        sh_degree: 0,
        means: depths.iter().map(|&z| [0.0, 0.0, z]).collect(),
        log_scales: depths.iter().map(|&z| [(2.0 * z / 20.0).ln(); 3]).collect(),
        quats: vec![[1.0, 0.0, 0.0, 0.0]; 4],
        raw_opacities: raw.clone(),
        sh,
    };
    let bg = background();
    let image = render(&gaussians, &camera, bg, 0, &HARD);
    let opacity: Vec<f64> = raw.iter().map(|&r| 1.0 / (1.0 + (-(r as f64)).exp())).collect();
    let colours: Vec<f64> = (0..4)
        .map(|i| project(&gaussians, i, &camera, 0).unwrap().colour[0])
        .collect();
    for i in 0..4 {
        assert!((colours[i] - reds[i]).abs() < 1e-6);
    }
    let a0 = 0.99;
    let a1 = opacity[1];
    assert!(opacity[0] > 0.99 && (1.0 - a0) * (1.0 - a1) >= 1e-4);
    assert!((1.0 - a0) * (1.0 - a1) * (1.0 - opacity[2]) < 1e-4);
    let t = (1.0 - a0) * (1.0 - a1);
    let pixel = 5 * 16 + 7;
    let red = a0 * colours[0] + (1.0 - a0) * a1 * colours[1] + t * bg[0];
    let depth = a0 * 2.0 + (1.0 - a0) * a1 * 3.0;
    assert!(
        (image.rgba[pixel][0] - red).abs() < 1e-9,
        "{} vs {red}",
        image.rgba[pixel][0]
    );
    assert!((image.rgba[pixel][1] - ((1.0 - t) * 0.5 + t * bg[1])).abs() < 1e-9);
    assert!((image.rgba[pixel][3] - (1.0 - t)).abs() < 1e-12);
    assert!((image.depth[pixel] - depth).abs() < 1e-9);
}

#[test]
fn random_scenes_are_deterministic_and_mostly_visible() {
    let camera = test_camera(64, 48, 3);
    assert_eq!(camera, test_camera(64, 48, 3));
    let scene = random_scene(200, 3, 5, &camera);
    assert_eq!(scene, random_scene(200, 3, 5, &camera));
    scene.validate().unwrap();
    let visible = (0..scene.len())
        .filter(|&i| project(&scene, i, &camera, 3).is_some())
        .count();
    assert!(visible > 150 && visible < 200, "{visible} of 200 visible");
    assert!(project(&scene, 0, &camera, 3).is_some());
    // The f32 and f64 entry points agree.
    let image = render(&scene, &camera, background(), 3, &HARD);
    let image64 = render_f64(
        &Scene64::from_gaussians(&scene),
        &Camera64::from(&camera),
        background(),
        3,
        &HARD,
    );
    assert_eq!(image, image64);
    assert!(image.rgba.iter().any(|p| p[3] > 0.5));
}

#[test]
fn gradients_match_finite_differences_one_gaussian_sh0() {
    let camera = test_camera(16, 12, 1);
    let mut gaussians = random_scene(1, 0, 2, &camera);
    place(&mut gaussians, 0, &camera, [8.0, 6.0, 3.0], 3.0);
    let scene = Scene64::from_gaussians(&gaussians);
    let camera = Camera64::from(&camera);
    let case = Case {
        scene: &scene,
        camera: &camera,
        background: background(),
        degree: 0,
        options: SMOOTH,
    };
    let report = check_every_lane(&case, 100);
    print_report("1 Gaussian, SH 0, 16×12", &report);
    assert_eq!(report.skipped, 0);
    assert!(report.nonzero >= 20, "{} nonzero lanes", report.nonzero);
}

#[test]
fn gradients_match_finite_differences_three_gaussians_sh3() {
    let camera = test_camera(23, 17, 4);
    let mut gaussians = random_scene(3, 3, 5, &camera);
    place(&mut gaussians, 0, &camera, [9.0, 7.0, 3.0], 3.0);
    place(&mut gaussians, 1, &camera, [14.0, 9.0, 4.0], 2.5);
    place(&mut gaussians, 2, &camera, [4.0, 12.0, 2.0], 4.0);
    gaussians.log_scales[2][1] -= 0.7;
    let scene = Scene64::from_gaussians(&gaussians);
    let camera = Camera64::from(&camera);
    let case = Case {
        scene: &scene,
        camera: &camera,
        background: background(),
        degree: 3,
        options: SMOOTH,
    };
    let report = check_every_lane(&case, 101);
    print_report("3 Gaussians, SH 3, 23×17", &report);
    assert!(report.skipped <= 2, "{} lanes skipped", report.skipped);
    assert!(report.nonzero >= 3 * 59, "{} nonzero lanes", report.nonzero);
}

#[test]
fn gradients_match_finite_differences_eight_gaussians_clamp_and_occlusion() {
    let camera = test_camera(23, 17, 7);
    let gaussians = eight_gaussian_scene(&camera);
    let clamped = project(&gaussians, 0, &camera, 3).expect("the clamped Gaussian reaches the image");
    assert!(clamped.frustum_clamped[0] && !clamped.frustum_clamped[1]);
    let scene = Scene64::from_gaussians(&gaussians);
    let camera64 = Camera64::from(&camera);
    let case = Case {
        scene: &scene,
        camera: &camera64,
        background: background(),
        degree: 3,
        options: SMOOTH,
    };
    let report = check_every_lane(&case, 102);
    print_report(
        "8 Gaussians, SH 3, 23×17, frustum clamp and occlusion, smooth cutoff",
        &report,
    );
    assert!(report.skipped <= 10, "{} lanes skipped", report.skipped);
    // The clamped Gaussian and the partly hidden one do receive gradient.
    let pixels = 23 * 17;
    let (w, u) = loss_weights(pixels, 102);
    let grads = render_backward(&gaussians, &camera, background(), 3, &SMOOTH, &w, &u);
    for index in [0, 2] {
        assert!(
            grads.means[index].iter().all(|g| *g != 0.0),
            "Gaussian {index}: {:?}",
            grads.means[index]
        );
    }
    // Active degree 1 of stored degree 3: the coefficients above it get no gradient.
    let case = Case { degree: 1, ..case };
    let report = check_every_lane(&case, 103);
    print_report("8 Gaussians, active SH 1 of 3, smooth cutoff", &report);
    let grads = render_backward(&gaussians, &camera, background(), 1, &SMOOTH, &w, &u);
    for (k, g) in grads.sh.iter().enumerate() {
        if (k / 3) % 16 >= 4 {
            assert_eq!(*g, 0.0, "SH lane {k}");
        }
    }
}

#[test]
fn gradients_match_finite_differences_without_smoothing() {
    let camera = test_camera(23, 17, 7);
    let gaussians = eight_gaussian_scene(&camera);
    let scene = Scene64::from_gaussians(&gaussians);
    let camera64 = Camera64::from(&camera);
    let case = Case {
        scene: &scene,
        camera: &camera64,
        background: background(),
        degree: 3,
        options: HARD,
    };
    // The scene exercises the 0.99 clamp and the early stop.
    let taken = branches(&scene, &camera64, 3, &HARD);
    assert!(
        taken.pixels.iter().any(|p| p.stopped_by.is_some()),
        "no pixel stops early"
    );
    assert!(
        taken
            .pixels
            .iter()
            .any(|p| p.contributors.iter().any(|&(_, clamped)| clamped)),
        "no α clamped"
    );
    assert!(
        taken
            .gaussians
            .iter()
            .flatten()
            .any(|(_, colour)| colour.iter().any(|&c| c)),
        "no colour clamp"
    );
    let report = check_every_lane(&case, 104);
    print_report("8 Gaussians, SH 3, 23×17, exact contract (no smoothing)", &report);
    assert!(
        report.skipped * 10 <= report.compared,
        "{} lanes skipped",
        report.skipped
    );
    assert!(report.compared >= 8 * 59, "{} lanes compared", report.compared);
}

#[test]
fn hidden_gaussian_gets_exactly_zero_gradient() {
    let camera = test_camera(16, 12, 9);
    let mut gaussians = random_scene(4, 3, 10, &camera);
    // Three wide nearly opaque Gaussians in front: T falls below 1e-4 at the third in every pixel.
    for index in 0..3 {
        place(
            &mut gaussians,
            index,
            &camera,
            [8.0, 6.0, 2.0 + 0.1 * index as f32],
            100.0,
        );
        gaussians.raw_opacities[index] = 8.0;
    }
    place(&mut gaussians, 3, &camera, [8.0, 6.0, 5.0], 3.0);
    gaussians.raw_opacities[3] = 2.0;
    assert!(
        project(&gaussians, 3, &camera, 3).is_some(),
        "the hidden Gaussian is visible before occlusion"
    );
    let pixels = 16 * 12;
    let (w, u) = loss_weights(pixels, 105);
    let grads = render_backward(&gaussians, &camera, background(), 3, &HARD, &w, &u);
    assert_eq!(grads.means[3], [0.0; 3]);
    assert_eq!(grads.log_scales[3], [0.0; 3]);
    assert_eq!(grads.quats[3], [0.0; 4]);
    assert_eq!(grads.raw_opacities[3], 0.0);
    assert!(grads.sh[3 * 48..4 * 48].iter().all(|g| *g == 0.0));
    // The Gaussian that only stops the pixels gets none either; the front ones do.
    assert!(grads.sh[2 * 48..3 * 48].iter().all(|g| *g == 0.0));
    assert!(grads.sh[0] != 0.0 && grads.sh[48] != 0.0);

    // The check can fail: without the occluders the same Gaussian has gradient.
    for index in 0..3 {
        gaussians.raw_opacities[index] = -10.0;
    }
    let grads = render_backward(&gaussians, &camera, background(), 3, &HARD, &w, &u);
    assert!(grads.means[3].iter().all(|g| *g != 0.0));
}

fn assert_all_finite(name: &str, values: impl IntoIterator<Item = f64>) {
    for (k, v) in values.into_iter().enumerate() {
        assert!(v.is_finite(), "{name}[{k}] = {v}");
    }
}

#[test]
fn fuzz_degenerate_inputs_give_finite_outputs() {
    let camera = test_camera(40, 30, 12);
    let mut gaussians = random_scene(40, 3, 13, &camera);
    let (nan, inf) = (f32::NAN, f32::INFINITY);
    gaussians.means[1] = [nan, 0.0, 0.0];
    gaussians.means[2] = [inf, -inf, 1.0];
    gaussians.log_scales[3] = [nan; 3];
    gaussians.log_scales[4] = [inf, 0.0, 0.0];
    gaussians.quats[5] = [0.0; 4];
    gaussians.quats[6] = [nan, 1.0, 0.0, 0.0];
    gaussians.quats[7] = [1e-30, 0.0, 0.0, 0.0];
    gaussians.raw_opacities[8] = nan;
    gaussians.raw_opacities[9] = inf;
    gaussians.raw_opacities[10] = -inf;
    gaussians.raw_opacities[11] = 1e30;
    gaussians.sh[12 * 48] = nan;
    gaussians.sh[13 * 48 + 47] = inf;
    // Behind the camera, on its plane, at the near plane.
    for (index, z) in [(14, -2.0f32), (15, 0.0), (16, 0.01), (17, 0.0100001)] {
        let camera_point = Vec3::new(0.1, -0.1, z);
        gaussians.means[index] =
            (camera.rotation.transpose() * (camera_point - camera.translation)).to_array();
    }
    gaussians.means[18] = camera.centre().to_array();
    // Huge and tiny scales.
    gaussians.log_scales[19] = [80.0, 80.0, 80.0];
    gaussians.log_scales[20] = [40.0, -40.0, 0.0];
    gaussians.log_scales[21] = [-80.0; 3];
    gaussians.log_scales[22] = [-1000.0, -1000.0, 3.0];
    gaussians.log_scales[23] = [300.0, 0.0, 0.0];
    gaussians.means[24] = [1e30, 1e30, 1e30];
    gaussians.means[25] = [3e38, -3e38, 3e38];
    gaussians.quats[26] = [1e30, 1e30, 0.0, 0.0];
    gaussians.sh[27 * 48..28 * 48].fill(1e30);

    let pixels = 40 * 30;
    let (w, u) = loss_weights(pixels, 106);
    for options in [HARD, SMOOTH] {
        for degree in [0, 3] {
            let image = render(&gaussians, &camera, background(), degree, &options);
            assert_all_finite("rgba", image.rgba.iter().flatten().copied());
            assert_all_finite("depth", image.depth.iter().copied());
            let grads = render_backward(&gaussians, &camera, background(), degree, &options, &w, &u);
            assert_all_finite("means", grads.means.iter().flatten().copied());
            assert_all_finite("log_scales", grads.log_scales.iter().flatten().copied());
            assert_all_finite("quats", grads.quats.iter().flatten().copied());
            assert_all_finite("raw_opacities", grads.raw_opacities.iter().copied());
            assert_all_finite("sh", grads.sh.iter().copied());
            assert_all_finite("camera_rotation", grads.camera_rotation.iter().flatten().copied());
            assert_all_finite("camera_translation", grads.camera_translation.iter().copied());
            let culled = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 15, 18];
            for index in culled.into_iter().chain((degree == 3).then_some(13)) {
                assert!(
                    project(&gaussians, index, &camera, degree).is_none(),
                    "Gaussian {index} visible"
                );
                assert!(
                    grads.means[index] == [0.0; 3],
                    "culled Gaussian {index} has gradient"
                );
            }
        }
    }

    let empty = Gaussians {
        sh_degree: 3,
        ..Default::default()
    };
    let image = render(&empty, &camera, background(), 3, &HARD);
    assert!(image.rgba.iter().all(|p| *p == [0.2, 0.5, 0.9, 0.0]));
    assert!(image.depth.iter().all(|d| *d == 0.0));
    let grads = render_backward(&empty, &camera, background(), 3, &HARD, &w, &u);
    assert_eq!(grads.camera_rotation, [[0.0; 3]; 3]);
    assert_eq!(grads.camera_translation, [0.0; 3]);
}
