//! The MCMC relocation maths against direct evaluation, and the GPU kernels against CPU evaluation.

use rand::SeedableRng;

use super::relocation::multinomial;
use super::*;
use crate::gpu::GpuContext;
use crate::render::Gaussians;
use crate::render::gaussians::sigmoid;
use crate::train::params::{GROUPS, TrainParams};

#[test]
fn relocation_formula_matches_direct_evaluation() {
    let table = binomial_table();
    assert_eq!(table[4][2], 6.0);
    assert_eq!(table[50][25], 126_410_606_437_752.0);
    // The example of the notes: o = 0.9, N = 2.
    let (o, s) = relocated_opacity_and_scale(0.9, 2, &table);
    assert!(
        (o - (1.0 - 0.1f64.sqrt())).abs() < 1e-12 && (o - 0.684).abs() < 5e-4,
        "o' = {o}"
    );
    let direct = 0.9 / (o + (o - o * o / 2f64.sqrt()));
    assert!(
        (s - direct).abs() < 1e-12 && (s - 0.868).abs() < 5e-4,
        "scale factor {s}"
    );
    // N = 1 leaves the Gaussian unchanged.
    let (o1, s1) = relocated_opacity_and_scale(0.37, 1, &table);
    assert!((o1 - 0.37).abs() < 1e-12 && (s1 - 1.0).abs() < 1e-12);
    // N = 3, written out: d = o' + (o' − o'²/√2) + (o' − 2o'²/√2 + o'³/√3).
    let (o3, s3) = relocated_opacity_and_scale(0.5, 3, &table);
    let e = 1.0 - 0.5f64.powf(1.0 / 3.0);
    let d = e + (e - e * e / 2f64.sqrt()) + (e - 2.0 * e * e / 2f64.sqrt() + e.powi(3) / 3f64.sqrt());
    assert!((o3 - e).abs() < 1e-12 && (s3 - 0.5 / d).abs() < 1e-12);
    // The clamp: a tiny opacity split many ways stays at the dead threshold.
    let (oc, _) = relocated_opacity_and_scale(0.006, 40, &table);
    assert_eq!(oc, f64::from(MIN_OPACITY));
    // Counts above 51 are clamped to 51.
    assert_eq!(
        relocated_opacity_and_scale(0.8, 80, &table),
        relocated_opacity_and_scale(0.8, 51, &table)
    );
}

#[test]
fn relocation_plan_moves_dead_onto_live_by_opacity() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let mut o = vec![0.9, 0.001, 0.0, 0.6, 0.004, 0.00499];
    let plan = plan_relocation(&mut o, &mut rng).unwrap();
    let dead: Vec<u32> = plan.copies.iter().map(|c| c.0).collect();
    assert_eq!(dead, vec![1, 2, 4, 5]);
    assert!(plan.copies.iter().all(|c| c.1 == 0 || c.1 == 3));
    let table = binomial_table();
    for s in &plan.sources {
        let times = plan.copies.iter().filter(|c| c.1 == s.index).count();
        let orig = [0.9, 0.0, 0.0, 0.6][s.index as usize];
        let (new_o, factor) = relocated_opacity_and_scale(orig, times + 1, &table);
        assert!((sigmoid(f64::from(s.raw_opacity)) - new_o).abs() < 1e-6);
        assert!((f64::from(s.log_scale_delta) - factor.ln()).abs() < 1e-6);
        assert!((o[s.index as usize] - new_o).abs() < 1e-12);
    }
    // Sampling ∝ opacity: over many draws the 0.9 : 0.6 ratio shows.
    let weights = [(0u32, 0.9), (1, 0.6), (2, 0.0)];
    let draws = multinomial(&weights, 20_000, &mut rng);
    let zeros = draws.iter().filter(|&&d| d == 0).count() as f64;
    assert!(draws.iter().all(|&d| d != 2));
    assert!((zeros / 20_000.0 - 0.6).abs() < 0.02);
    // Growth: 5 %, capped.
    let mut o = vec![0.5; 100];
    let plan = plan_growth(&mut o, 1000, &mut rng).unwrap();
    assert_eq!((plan.copies.len(), o.len(), plan.appended), (5, 105, true));
    let mut o = vec![0.5; 100];
    assert!(plan_growth(&mut o, 100, &mut rng).is_none());
}

fn small_scene(n: usize) -> Gaussians {
    let k = 16;
    Gaussians {
        sh_degree: 3,
        means: (0..n)
            .map(|i| [i as f32 * 0.1, -(i as f32) * 0.05, 1.0 + i as f32 * 0.01])
            .collect(),
        log_scales: (0..n)
            .map(|i| [-1.0 - 0.1 * i as f32, -0.5, -2.0 + 0.05 * i as f32])
            .collect(),
        quats: (0..n).map(|i| [1.0, 0.1 * i as f32, -0.2, 0.3]).collect(),
        raw_opacities: (0..n).map(|i| -6.0 + 0.8 * i as f32).collect(),
        sh: (0..n * k * 3).map(|j| (j % 13) as f32 * 0.01).collect(),
    }
}

#[test]
#[allow(clippy::needless_range_loop)] // parallel arrays indexed together
fn gpu_noise_matches_cpu_evaluation() {
    let ctx = GpuContext::new().unwrap();
    let kernels = McmcKernels::new(&ctx);
    let g = small_scene(20);
    let params = TrainParams::new(&ctx, &g, 32).unwrap();
    let seed = noise_seed(7, 123);
    let scale = NOISE_LR * 1.6e-4 * 0.01;
    let mut encoder = ctx.device.create_command_encoder(&Default::default());
    kernels.record_noise(&ctx, &mut encoder, &params, seed, scale);
    ctx.queue.submit([encoder.finish()]);
    let after = params.download(&ctx);
    let mut moved = 0;
    for i in 0..g.len() {
        let eps = standard_normals(seed, i as u32);
        let d = noise_displacement(
            g.log_scales[i],
            g.quats[i],
            g.raw_opacities[i],
            eps,
            f64::from(scale),
        );
        for c in 0..3 {
            let got = f64::from(after.means[i][c]) - f64::from(g.means[i][c]);
            assert!(
                (got - d[c]).abs() < 1e-6 + 1e-4 * d[c].abs(),
                "Gaussian {i} axis {c}: {got} vs {}",
                d[c]
            );
            if d[c].abs() > 1e-5 {
                moved += 1;
            }
        }
    }
    assert!(moved > 10, "the low-opacity Gaussians must move");
    // Opaque Gaussians barely move: the gate at o = 0.9 is e^-89.5.
    let last = g.len() - 1;
    assert!((after.means[last][0] - g.means[last][0]).abs() < 1e-9);
}

#[test]
fn hashed_normals_are_standard() {
    let n = 30_000;
    let v: Vec<f64> = (0..n)
        .flat_map(|i| standard_normals(99, i))
        .map(f64::from)
        .collect();
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / v.len() as f64;
    assert!(
        mean.abs() < 0.02 && (var - 1.0).abs() < 0.03,
        "mean {mean} var {var}"
    );
    assert_ne!(noise_seed(1, 5), noise_seed(1, 6));
}

#[test]
fn gpu_regulariser_gradients_match_formula() {
    let ctx = GpuContext::new().unwrap();
    let kernels = McmcKernels::new(&ctx);
    let g = small_scene(10);
    let params = TrainParams::new(&ctx, &g, 10).unwrap();
    let base_op: Vec<f32> = (0..10).map(|i| i as f32 * 0.1).collect();
    let base_sc: Vec<f32> = (0..30).map(|i| -(i as f32) * 0.01).collect();
    let grad_op = ctx.storage_from("g op", &base_op);
    let grad_sc = ctx.storage_from("g sc", &base_sc);
    let mut encoder = ctx.device.create_command_encoder(&Default::default());
    kernels.record_regularisers(&ctx, &mut encoder, &params, &grad_op, &grad_sc, 0.01, 0.01);
    ctx.queue.submit([encoder.finish()]);
    let op: Vec<f32> = ctx.read_buffer(&grad_op, 10);
    let sc: Vec<f32> = ctx.read_buffer(&grad_sc, 30);
    // Finite differences of the regulariser itself.
    let reg = |raw: &[f32], ls: &[[f32; 3]]| -> f64 {
        0.01 * raw.iter().map(|&r| sigmoid(f64::from(r))).sum::<f64>() / raw.len() as f64
            + 0.01 * ls.iter().flatten().map(|&l| f64::from(l).exp()).sum::<f64>() / (3 * ls.len()) as f64
    };
    let h = 1e-3f32;
    for i in 0..10 {
        let (mut a, mut b) = (g.raw_opacities.clone(), g.raw_opacities.clone());
        a[i] += h;
        b[i] -= h;
        let fd = (reg(&a, &g.log_scales) - reg(&b, &g.log_scales)) / (2.0 * f64::from(h));
        assert!(
            (f64::from(op[i] - base_op[i]) - fd).abs() < 1e-7 + 1e-3 * fd.abs(),
            "opacity {i}"
        );
        for c in 0..3 {
            let (mut a, mut b) = (g.log_scales.clone(), g.log_scales.clone());
            a[i][c] += h;
            b[i][c] -= h;
            let fd = (reg(&g.raw_opacities, &a) - reg(&g.raw_opacities, &b)) / (2.0 * f64::from(h));
            let got = f64::from(sc[3 * i + c] - base_sc[3 * i + c]);
            assert!(
                (got - fd).abs() < 1e-8 + 1e-3 * fd.abs(),
                "scale {i},{c}: {got} vs {fd}"
            );
        }
    }
}

const UNBOUNDED: FootprintBounds = FootprintBounds {
    max_world_scale: f32::INFINITY,
    max_screen_radius: u32::MAX,
};

#[test]
fn gpu_refine_relocates_the_oversized() {
    let ctx = GpuContext::new().unwrap();
    let kernels = McmcKernels::new(&ctx);
    let mut g = small_scene(40);
    // Gaussian 0 is dead (opacity 0.0025); 20 is huge in the world, 30 on the screen.
    g.log_scales[20] = [5.0, -1.0, -1.0];
    let mut params = TrainParams::new(&ctx, &g, 40).unwrap();
    let mut radii = vec![3u32; 40];
    radii[30] = 500;
    ctx.queue
        .write_buffer(&params.screen_radii, 0, bytemuck::cast_slice(&radii));
    let bounds = FootprintBounds {
        max_world_scale: 10.0,
        max_screen_radius: 100,
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let report = refine(&ctx, &kernels, &mut params, 40, &bounds, &mut rng).unwrap();
    assert_eq!(
        report,
        RefineReport {
            relocated: 3,
            oversized: 2,
            added: 0
        }
    );
    let after = params.download(&ctx);
    assert!(after.log_scales.iter().flatten().all(|&l| l < 10f32.ln()));
    for i in [0, 20, 30] {
        assert_ne!(after.means[i], g.means[i], "Gaussian {i} was not relocated");
    }
    let unchanged = (1..40).filter(|&i| after.means[i] == g.means[i]).count();
    assert_eq!(unchanged, 37);
    assert!(params.download_screen_radii(&ctx).iter().all(|&r| r == 0));
}

#[test]
#[allow(clippy::needless_range_loop)] // parallel arrays indexed together
fn gpu_refine_relocates_and_grows() {
    let ctx = GpuContext::new().unwrap();
    let kernels = McmcKernels::new(&ctx);
    let mut g = small_scene(40);
    // Eight dead Gaussians, the rest alive.
    for i in 0..8 {
        g.raw_opacities[i * 5] = -9.0;
    }
    let mut params = TrainParams::new(&ctx, &g, 40).unwrap();
    // Non-zero moments everywhere, to see which are reset.
    for gi in 0..5 {
        let n = 40 * params.stride(GROUPS[gi]) as usize;
        ctx.queue
            .write_buffer(&params.exp_avg[gi], 0, bytemuck::cast_slice(&vec![1.0f32; n]));
        ctx.queue
            .write_buffer(&params.exp_avg_sq[gi], 0, bytemuck::cast_slice(&vec![2.0f32; n]));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let mut expected_rng = rand::rngs::StdRng::seed_from_u64(11);
    let report = refine(&ctx, &kernels, &mut params, 1000, &UNBOUNDED, &mut rng).unwrap();
    assert_eq!((report.relocated, report.added, params.count), (8, 2, 42));
    assert_eq!(report.oversized, 0);
    assert!(params.capacity >= 42);
    // Replay the plans on the CPU.
    let mut o = opacities_of(&g.raw_opacities);
    let reloc = plan_relocation(&mut o, &mut expected_rng).unwrap();
    let growth = plan_growth(&mut o, 1000, &mut expected_rng).unwrap();
    let mut cpu = crate::train::params::gaussians_to_groups(&g);
    for plan in [&reloc, &growth] {
        for s in &plan.sources {
            cpu[3][s.index as usize] = s.raw_opacity;
            for c in 0..3 {
                cpu[1][3 * s.index as usize + c] += s.log_scale_delta;
            }
        }
        for (gi, &grp) in GROUPS.iter().enumerate() {
            let st = params.stride(grp) as usize;
            for &(dst, src) in &plan.copies {
                let row: Vec<f32> = cpu[gi][src as usize * st..(src as usize + 1) * st].to_vec();
                if dst as usize * st >= cpu[gi].len() {
                    cpu[gi].extend_from_slice(&row);
                } else {
                    cpu[gi][dst as usize * st..(dst as usize + 1) * st].copy_from_slice(&row);
                }
            }
        }
    }
    let gpu = params.download_params(&ctx);
    for gi in 0..5 {
        assert_eq!(gpu[gi].len(), cpu[gi].len());
        for (a, b) in gpu[gi].iter().zip(&cpu[gi]) {
            assert!((a - b).abs() < 1e-6, "group {gi}: {a} vs {b}");
        }
    }
    let (m, v) = params.download_moments(&ctx);
    let zeroed: std::collections::BTreeSet<u32> = reloc
        .sources
        .iter()
        .chain(&growth.sources)
        .map(|s| s.index)
        .chain(40..42)
        .collect();
    for i in 0..42u32 {
        let want_m = if zeroed.contains(&i) { 0.0 } else { 1.0 };
        assert_eq!(m[3][i as usize], want_m, "exp_avg of opacity {i}");
        assert_eq!(v[4][i as usize * 48 + 7], 2.0 * want_m, "exp_avg_sq of SH {i}");
    }
    // Every relocated Gaussian is alive now.
    assert!(
        opacities_of(&gpu[3])
            .iter()
            .all(|&o| o >= f64::from(MIN_OPACITY) - 1e-6)
    );
}
