//! The backward pass: the gradients of one render with respect to the Gaussians and the camera.

use anyhow::{Result, ensure};

use super::kernels::BackwardParams;
use super::{
    CAMERA_GRADS, GpuGaussians, GpuGradients, MIN_BINDING_BYTES, Rasterizer, RenderOutput, RenderSettings,
    SPLAT_GRADS,
};
use crate::camera::Camera;
use crate::gpu::{GpuContext, Workgroups};

impl Rasterizer {
    /// Writes (overwrites) the gradients of one camera's render into `grads`, given the upstream
    /// gradients `v_rgba` (`[H][W][4]` f32) and `v_depth` (`[H][W]` f32; `None` = zero). `output` must
    /// come from [`Rasterizer::forward`] of the same Gaussians, camera and settings. Nothing is read
    /// back; the work is queued.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        ctx: &GpuContext,
        gaussians: &GpuGaussians,
        camera: &Camera,
        settings: &RenderSettings,
        output: &RenderOutput,
        v_rgba: &wgpu::Buffer,
        v_depth: Option<&wgpu::Buffer>,
        grads: &GpuGradients,
    ) -> Result<()> {
        // The render's own uniforms carry the camera and settings; these only have to agree with them.
        ensure!(
            *camera == output.camera && *settings == output.settings,
            "backward: the camera or render settings differ from those of the forward pass it differentiates"
        );
        ensure!(
            output.gaussian_count == gaussians.count
                && grads.count == gaussians.count
                && grads.sh_degree == gaussians.sh_degree,
            "backward: the render saw {} Gaussians, the parameters hold {} (SH degree {}) and the gradients \
             {} (SH degree {})",
            output.gaussian_count,
            gaussians.count,
            gaussians.sh_degree,
            grads.count,
            grads.sh_degree
        );
        let pixels = u64::from(output.width) * u64::from(output.height);
        ensure!(
            v_rgba.size() >= pixels * 16,
            "backward: v_rgba holds {} bytes, a {}×{} RGBA f32 image needs {}",
            v_rgba.size(),
            output.width,
            output.height,
            pixels * 16
        );
        if let Some(v) = v_depth {
            ensure!(
                v.size() >= pixels * 4,
                "backward: v_depth holds {} bytes, a {}×{} f32 image needs {}",
                v.size(),
                output.width,
                output.height,
                pixels * 4
            );
        }
        let nv = u64::from(output.num_visible);
        ctx.check_storage_size(nv * SPLAT_GRADS * 4, "the per-splat gradients of this render")?;
        let splat_grads_bytes = (nv * SPLAT_GRADS * 4).max(MIN_BINDING_BYTES);
        let splat_grads = self.pool.take(ctx, splat_grads_bytes);
        let camera_partials = self
            .pool
            .take(ctx, (nv * CAMERA_GRADS as u64 * 4).max(MIN_BINDING_BYTES));
        let params = ctx.params_from(
            "backward_params",
            &BackwardParams {
                has_v_depth: u32::from(v_depth.is_some()),
                ..bytemuck::Zeroable::zeroed()
            },
        );
        let no_depth;
        let v_depth = match v_depth {
            Some(v) => v,
            None => {
                no_depth = ctx.storage_zeroed("no_v_depth", 4);
                &no_depth
            }
        };

        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        for buffer in grads.buffers() {
            encoder.clear_buffer(buffer, 0, None);
        }
        encoder.clear_buffer(&splat_grads, 0, Some(splat_grads_bytes));
        ctx.profile_flush(&mut encoder, "backward: clear");
        self.tile_kernels(ctx, output.settings.tiles)
            .rasterize_backward
            .dispatch(
                ctx,
                &mut encoder,
                &[
                    &output.uniforms,
                    &params,
                    &output.tile_ranges,
                    &output.isect_splats,
                    &output.splats,
                    &output.rgba,
                    &output.depth,
                    &output.final_t,
                    &output.last,
                    v_rgba,
                    v_depth,
                    &splat_grads,
                ],
                Workgroups::grid(output.tiles.0, output.tiles.1),
            );
        ctx.profile_flush(&mut encoder, "backward: rasterize");
        {
            let mut pass = encoder.begin_compute_pass(&Default::default());
            let per_splat = Workgroups::covering(output.num_visible, 256);
            self.project_backward.record(
                ctx,
                &mut pass,
                &[
                    &output.uniforms,
                    &gaussians.means,
                    &gaussians.log_scales,
                    &gaussians.quats,
                    &gaussians.raw_opacities,
                    &gaussians.sh,
                    &output.compact_to_global,
                    &splat_grads,
                    &grads.means,
                    &grads.log_scales,
                    &grads.quats,
                    &grads.raw_opacities,
                    &grads.sh,
                    &camera_partials,
                    &grads.visible,
                ],
                per_splat,
            );
            self.reduce_camera_grads.record(
                ctx,
                &mut pass,
                &[&output.uniforms, &camera_partials, &grads.camera],
                per_splat,
            );
        }
        ctx.queue.submit([encoder.finish()]);
        ctx.profile_lap("backward: project");
        self.pool.give_back([splat_grads, camera_partials]);
        Ok(())
    }
}
