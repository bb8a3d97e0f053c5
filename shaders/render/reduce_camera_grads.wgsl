// The camera gradient of a render: sums the 12 per-splat values `project_backward` wrote (∂L/∂R
// row-major, then ∂L/∂t) per workgroup of 256 splats and adds each workgroup's sums with one atomic per
// component (composed in src/render/rasterizer/kernels.rs; `project_common.wgsl` and
// `grad_atomic.wgsl` are prepended; `//@if` lines are kept per flag; the rules: src/gpu/wgsl.rs).

@group(0) @binding(0) var<storage, read> u: RenderUniforms;
@group(0) @binding(1) var<storage, read> camera_partials: array<f32>;
@group(0) @binding(2) var<storage, read_write> grad_out: array<GradAtomic>;

const CAMERA_GRADS: u32 = 12u;

var<workgroup> partials: array<f32, 3072>;

@compute @workgroup_size(256)
fn reduce_camera_grads(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
) {
    let c = gid.x + gid.y * nwg.x * 256u;
    let visible = c < u.visible_count;
    for (var k = 0u; k < CAMERA_GRADS; k++) {
        partials[lid * CAMERA_GRADS + k] = select(0.0, camera_partials[c * CAMERA_GRADS + k], visible);
    }
    workgroupBarrier();
    if lid < CAMERA_GRADS {
        var sum = 0.0;
        for (var i = 0u; i < 256u; i++) {
            sum += partials[i * CAMERA_GRADS + lid];
        }
        if sum != 0.0 {
            grad_add(lid, sum);
        }
    }
}
