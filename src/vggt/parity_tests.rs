//! Parity of the intermediates with the PyTorch reference (tests/fixtures/vggt, README in
//! /work/shared/fixtures §1.3): both fixture cases, f32.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};

use super::{Vggt, VggtConfig, VggtDtype, dpt::DptTrace, layers::Rope2d};

const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/vggt");

fn fixture() -> (Vggt, HashMap<String, Tensor>) {
    let config = VggtConfig::from_reference_json(
        &std::fs::read_to_string(format!("{DIR}/vggt_tiny_config.json")).unwrap(),
    )
    .unwrap();
    let model = Vggt::load(
        format!("{DIR}/vggt_tiny.safetensors").as_ref(),
        config,
        VggtDtype::F32,
    )
    .unwrap();
    let io = candle_core::safetensors::load(format!("{DIR}/vggt_tiny_io.safetensors"), &Device::Cpu).unwrap();
    (model, io)
}

/// Largest `|a − b| − rtol·|b|` must stay under `atol`; returns the largest absolute difference.
fn check(name: &str, got: &Tensor, want: &Tensor, atol: f32, rtol: f32) -> f32 {
    let got = got
        .to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let want = want
        .to_dtype(DType::F32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    assert_eq!(
        got.len(),
        want.len(),
        "{name}: {} values, expected {}",
        got.len(),
        want.len()
    );
    let mut worst = 0f32;
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        let d = (g - w).abs();
        assert!(
            d <= atol + rtol * w.abs(),
            "{name}[{i}]: got {g}, expected {w} (diff {d})"
        );
        worst = worst.max(d);
    }
    crate::errln!("{name}: max abs err {worst:.2e}");
    worst
}

fn intermediates(prefix: &str) {
    let (model, io) = fixture();
    let t = |n: &str| {
        io.get(&format!("{prefix}{n}"))
            .unwrap_or_else(|| panic!("fixture has no {prefix}{n}"))
            .clone()
    };
    let (atol, rtol) = (1e-4, 1e-3);
    let agg = &model.aggregator;
    let images = t("images");
    let (s, _, hh, ww) = images.dims4().unwrap();
    let (h, w) = (hh / 14, ww / 14);
    let normalized = agg.normalize(&images).unwrap();
    check(
        "normalized_images",
        &normalized,
        &t("agg.normalized_images"),
        1e-6,
        1e-6,
    );
    let dino = agg.dino();
    check(
        "patch_embed_proj_out",
        &dino.patchify(&normalized).unwrap(),
        &t("dino.patch_embed_proj_out"),
        atol,
        rtol,
    );
    check(
        "pos_embed_interp",
        &dino.position_embedding(h, w).unwrap(),
        &t("dino.pos_embed_interp"),
        1e-5,
        1e-4,
    );
    let prepared = dino.prepare_tokens(&normalized).unwrap();
    check(
        "prepared_tokens",
        &prepared,
        &t("dino.prepared_tokens"),
        atol,
        rtol,
    );
    check(
        "dino.block0_out",
        &dino.blocks[0].forward(&prepared, None).unwrap(),
        &t("dino.block0_out"),
        atol,
        rtol,
    );
    check(
        "x_norm_patchtokens",
        &dino.forward(&normalized).unwrap(),
        &t("dino.x_norm_patchtokens"),
        atol,
        rtol,
    );
    let tokens = agg.tokens(&images, 2).unwrap();
    check("tokens_in", &tokens, &t("agg.tokens_in"), atol, rtol);
    let pos = agg.positions(h, w);
    let want_pos = t("agg.rope_pos").to_vec3::<i64>().unwrap();
    for frame in &want_pos {
        let frame: Vec<(u32, u32)> = frame.iter().map(|p| (p[0] as u32, p[1] as u32)).collect();
        assert_eq!(frame, pos, "rope positions");
    }
    let rope = Rope2d::new(&pos, 16, 100.0, &Device::Cpu).unwrap();
    let f0 = agg.frame_blocks[0].forward(&tokens, Some(&rope)).unwrap();
    check("frame_block0_out", &f0, &t("agg.frame_block0_out"), atol, rtol);
    let all: Vec<usize> = (0..6).collect();
    let out = agg
        .forward(&images, &all, 2, &indicatif::ProgressBar::hidden())
        .unwrap();
    for i in 0..6 {
        let want = t(&format!("agg.output.{i}")).squeeze(0).unwrap();
        check(&format!("agg.output.{i}"), &out.layers[&i], &want, atol, rtol);
    }
    assert_eq!(out.layers[&0].dims(), &[s, 5 + h * w, 128]);
    for (head, name) in [
        (&model.depth_head, "depth_head"),
        (&model.point_head, "point_head"),
    ] {
        let mut trace = DptTrace::default();
        head.forward(&out.layers, (h, w), (0, s), Some(&mut trace))
            .unwrap();
        if name == "depth_head" {
            for k in 0..4 {
                check(
                    &format!("resize_layers.{k}"),
                    &trace.resized[k],
                    &t(&format!("{name}.resize_layers.{k}_out")),
                    atol,
                    rtol,
                );
            }
            for (k, r) in [4, 3, 2, 1].iter().enumerate() {
                check(
                    &format!("refinenet{r}"),
                    &trace.refined[k],
                    &t(&format!("{name}.refinenet{r}_out")),
                    atol,
                    rtol,
                );
            }
        }
        check(
            "output_conv1",
            trace.output_conv1.as_ref().unwrap(),
            &t(&format!("{name}.output_conv1_out")),
            atol,
            rtol,
        );
        check(
            "output_conv2",
            trace.output_conv2.as_ref().unwrap(),
            &t(&format!("{name}.output_conv2_out")),
            atol,
            rtol,
        );
    }
}

#[test]
fn vggt_intermediates_match_reference_case_a() {
    intermediates("");
}

#[test]
fn vggt_intermediates_match_reference_case_b() {
    intermediates("b.");
}

#[test]
fn vggt_pos_embed_resize_matches_reference_at_real_sizes() {
    let (model, io) = fixture();
    for (hh, ww) in [(392, 518), (518, 392), (294, 518), (518, 518)] {
        let got = model
            .aggregator
            .dino()
            .position_embedding(hh / 14, ww / 14)
            .unwrap();
        check(
            &format!("pos_embed {hh}x{ww}"),
            &got,
            &io[&format!("pos_embed_interp.{hh}x{ww}")],
            1e-5,
            1e-4,
        );
    }
}
