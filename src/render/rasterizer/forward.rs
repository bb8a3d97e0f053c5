//! The forward pass: projection, binning into tiles, sorting, and rasterization of one render.

use anyhow::{Context, Result, bail, ensure};

use super::buffers::{GpuGaussians, RadiusTracking, check_gaussian_sizes};
use super::kernels::RenderUniforms;
use super::{MIN_BINDING_BYTES, Rasterizer, RenderOutput, RenderSettings, SPLAT_FLOATS};
use crate::camera::Camera;
use crate::gpu::{GpuContext, Workgroups};
use crate::render::sh_coeffs;

/// u32 counters of `project_forward` (see `project_forward.wgsl`), a multiple of 16 bytes.
const COUNTERS: u64 = 8;

impl Rasterizer {
    /// Runs the forward pass (one count readback inside, brush style) and returns the image plus the
    /// state the backward needs. The image buffers are ready once the queue has run (reading them waits).
    pub fn forward(
        &self,
        ctx: &GpuContext,
        gaussians: &GpuGaussians,
        camera: &Camera,
        settings: &RenderSettings,
    ) -> Result<RenderOutput> {
        self.forward_tracking_radii(ctx, gaussians, camera, settings, None)
    }

    /// [`Rasterizer::forward`] that also records the splats' screen radii ([`RadiusTracking`]): the
    /// larger half extent of each `α ≥ 1/255` box, whole pixels. The trainer bounds it.
    pub fn forward_tracking_radii(
        &self,
        ctx: &GpuContext,
        gaussians: &GpuGaussians,
        camera: &Camera,
        settings: &RenderSettings,
        tracking: Option<RadiusTracking>,
    ) -> Result<RenderOutput> {
        let (width, height) = (camera.width, camera.height);
        ensure!(width > 0 && height > 0, "cannot render a {width}×{height} image");
        let tiles = settings.tiles.grid(width, height);
        let max_groups = ctx.limits.max_compute_workgroups_per_dimension;
        ensure!(
            tiles.0 <= max_groups && tiles.1 <= max_groups && tiles.0 < 1 << 16 && tiles.1 < 1 << 16,
            "a {width}×{height} image has {}×{} tiles, above this adapter's limit \
             (max_compute_workgroups_per_dimension = {max_groups})",
            tiles.0,
            tiles.1
        );
        let num_tiles = tiles.0 * tiles.1;
        let pixels = u64::from(width) * u64::from(height);
        ctx.check_storage_size(pixels * 16, &format!("a {width}×{height} RGBA image"))?;
        let n = gaussians.count;
        check_gaussian_sizes(ctx, u64::from(n), gaussians.sh_degree)?;

        let active_degree = settings.active_sh_degree.min(gaussians.sh_degree);
        let rot = camera.rotation;
        let row = |i: usize| [rot.x_axis[i], rot.y_axis[i], rot.z_axis[i]];
        let mut uniforms = RenderUniforms {
            rotation_row0: row(0),
            rotation_row1: row(1),
            rotation_row2: row(2),
            translation: camera.translation.to_array(),
            fx: camera.fx,
            fy: camera.fy,
            cx: camera.cx,
            cy: camera.cy,
            background: settings.background,
            width,
            height,
            tiles_x: tiles.0,
            tiles_y: tiles.1,
            gaussian_count: n,
            stored_sh_coeffs: sh_coeffs(gaussians.sh_degree) as u32,
            active_sh_coeffs: sh_coeffs(active_degree) as u32,
            visible_count: 0,
            intersection_count: 0,
            tile_count: num_tiles,
            oversized_radius: tracking.as_ref().map_or(u32::MAX, |t| t.oversized_above),
            tile_side: settings.tiles.side(),
            ..bytemuck::Zeroable::zeroed()
        };
        let uniform_buffer = ctx.params_from("render_uniforms", &uniforms);

        let n64 = u64::from(n);
        // Every buffer is fully written before it is read, except the counters and tile ranges (cleared).
        let take = |bytes: u64| self.pool.take(ctx, bytes.max(MIN_BINDING_BYTES));
        let counters = take(COUNTERS * 4);
        let compact_to_global = take(n64 * 4);
        let depth_keys = take(n64 * 4);
        let depth_order = take(n64 * 4);
        let tile_counts = take(n64 * 4);
        let rects = take(n64 * 8);
        let splats = take(n64 * SPLAT_FLOATS * 4);
        let screen_radii = tracking.as_ref().map(|t| t.radii);
        if let Some(radii) = screen_radii {
            ensure!(
                radii.size() >= n64 * 4,
                "forward: screen_radii holds {} bytes, {n} Gaussians need {}",
                radii.size(),
                n64 * 4
            );
        }
        // Without a caller's buffer the radii go to scratch nobody reads.
        let scratch_radii = screen_radii.is_none().then(|| take(n64 * 4));
        let radii = screen_radii.unwrap_or_else(|| scratch_radii.as_ref().expect("scratch radii"));

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&counters, 0, Some(COUNTERS * 4));
        self.project_forward.dispatch(
            ctx,
            &mut encoder,
            &[
                &uniform_buffer,
                &gaussians.means,
                &gaussians.log_scales,
                &gaussians.quats,
                &gaussians.raw_opacities,
                &gaussians.sh,
                &counters,
                &compact_to_global,
                &depth_keys,
                &depth_order,
                &tile_counts,
                &rects,
                &splats,
                radii,
            ],
            Workgroups::covering(n, 256),
        );
        ctx.queue.submit([encoder.finish()]);
        let counts: Vec<u32> = ctx.read_buffer(&counters, COUNTERS as usize);
        if let Some(b) = scratch_radii {
            self.pool.give_back([b]);
        }
        ctx.profile_lap("forward: project");
        let (num_visible, num_intersections, max_screen_radius) = (counts[0], counts[1], counts[3]);
        let oversized_intersections = counts[4];
        if counts[2] != 0 {
            bail!(
                "the scene has more than 2³² (tile, Gaussian) intersections at {width}×{height}; \
                 use fewer or smaller Gaussians or a smaller image"
            );
        }
        let ni64 = u64::from(num_intersections);
        ctx.check_storage_size(
            ni64 * 4,
            &format!("the {num_intersections} (tile, Gaussian) intersections of this render"),
        )?;
        uniforms.visible_count = num_visible;
        uniforms.intersection_count = num_intersections;
        ctx.queue
            .write_buffer(&uniform_buffer, 0, bytemuck::bytes_of(&uniforms));

        let gathered_counts = take(u64::from(num_visible) * 4);
        let offsets = take(u64::from(num_visible) * 4);
        let isect_tiles = take(ni64 * 4);
        let isect_splats = take(ni64 * 4);
        let tile_ranges_bytes = (u64::from(num_tiles + 1) * 8).next_multiple_of(16);
        let tile_ranges = take(tile_ranges_bytes);
        let rgba = take(pixels * 16);
        let depth = take(pixels * 4);
        let final_t = take(pixels * 4);
        let last = take(pixels * 4);

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        encoder.clear_buffer(&tile_ranges, 0, Some(tile_ranges_bytes));
        self.sort
            .sort(ctx, &mut encoder, &depth_keys, &depth_order, num_visible, 32)?;
        ctx.profile_flush(&mut encoder, "forward: depth sort");
        self.gather_counts.dispatch(
            ctx,
            &mut encoder,
            &[&uniform_buffer, &depth_order, &tile_counts, &gathered_counts],
            Workgroups::covering(num_visible, 256),
        );
        self.prefix_sum
            .exclusive(ctx, &mut encoder, &gathered_counts, &offsets, num_visible)?;
        self.emit_intersections.dispatch(
            ctx,
            &mut encoder,
            &[
                &uniform_buffer,
                &depth_order,
                &offsets,
                &tile_counts,
                &rects,
                &isect_tiles,
                &isect_splats,
            ],
            Workgroups::covering(num_visible, 256),
        );
        ctx.profile_flush(&mut encoder, "forward: emit intersections");
        // Tile ids 0..num_tiles, the sentinel num_tiles included.
        let tile_bits = 32 - num_tiles.leading_zeros();
        self.sort.sort(
            ctx,
            &mut encoder,
            &isect_tiles,
            &isect_splats,
            num_intersections,
            tile_bits,
        )?;
        ctx.profile_flush(&mut encoder, "forward: tile sort");
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            self.tile_ranges.record(
                ctx,
                &mut pass,
                &[&uniform_buffer, &isect_tiles, &tile_ranges],
                Workgroups::covering(num_intersections, 256),
            );
            self.tile_kernels(ctx, settings.tiles).rasterize.record(
                ctx,
                &mut pass,
                &[
                    &uniform_buffer,
                    &tile_ranges,
                    &isect_splats,
                    &splats,
                    &rgba,
                    &depth,
                    &final_t,
                    &last,
                ],
                Workgroups::grid(tiles.0, tiles.1),
            );
        }
        ctx.queue.submit([encoder.finish()]);
        ctx.profile_lap("forward: rasterize");
        self.pool.give_back([
            counters,
            depth_keys,
            depth_order,
            tile_counts,
            rects,
            gathered_counts,
            offsets,
            isect_tiles,
        ]);

        Ok(RenderOutput {
            width,
            height,
            rgba,
            depth,
            num_visible,
            num_intersections,
            max_screen_radius,
            oversized_intersections,
            uniforms: uniform_buffer,
            compact_to_global,
            splats,
            isect_splats,
            tile_ranges,
            final_t,
            last,
            tiles,
            gaussian_count: n,
            camera: *camera,
            settings: *settings,
            pool: self.pool.clone(),
        })
    }
}

/// Renders `camera` to 8-bit RGB.
pub fn render_rgb8(
    ctx: &GpuContext,
    rasterizer: &Rasterizer,
    gaussians: &GpuGaussians,
    camera: &Camera,
    settings: &RenderSettings,
) -> Result<image::RgbImage> {
    let out = rasterizer.forward(ctx, gaussians, camera, settings)?;
    let rgba = out.read_rgba(ctx);
    let raw: Vec<u8> = rgba
        .iter()
        .flat_map(|p| [p[0], p[1], p[2]])
        .map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8)
        .collect();
    image::RgbImage::from_raw(out.width, out.height, raw).context("render has the wrong size")
}
