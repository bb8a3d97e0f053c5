// Backward of the rasterization, one 256-invocation workgroup per 16×16 tile, one pixel per invocation
// (driver: src/render/rasterizer.rs; `project_common.wgsl` and the float-atomic helpers are prepended).
// Each pixel replays its forward compositing front to back, up to the last intersection that
// contributed, and computes per splat the gradient of (2D mean, conic, opacity, colour, depth). The
// contributions of the tile's pixels to one splat are summed in workgroup memory (over a subgroup first
// where subgroups exist, see `accumulate`), then one global atomic add per component per splat and
// batch goes to `v_splats[compact · 10 + k]`, k = (mean x, mean y, conic a, b, c, opacity, r, g, b, z).

struct BackwardParams {
    has_v_depth: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<uniform> params: BackwardParams;
@group(0) @binding(2) var<storage, read> tile_ranges: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> isect_splats: array<u32>;
@group(0) @binding(4) var<storage, read> splats: array<Splat>;
@group(0) @binding(5) var<storage, read> out_rgba: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> out_depth: array<f32>;
@group(0) @binding(7) var<storage, read> out_final_t: array<f32>;
@group(0) @binding(8) var<storage, read> out_last: array<u32>;
@group(0) @binding(9) var<storage, read> v_rgba: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read> v_depth: array<f32>;
@group(0) @binding(11) var<storage, read_write> v_splats: array<GradAtomic>;

const BATCH: u32 = 256u;
const GRADS: u32 = 10u;

var<workgroup> batch_xy_opacity: array<vec4<f32>, BATCH>;
var<workgroup> batch_conic: array<vec4<f32>, BATCH>;
var<workgroup> batch_colour_z: array<vec4<f32>, BATCH>;
var<workgroup> batch_compact: array<u32, BATCH>;
// Bit patterns of f32 sums, added with a compare-exchange loop (portable to every adapter).
var<workgroup> batch_grads: array<atomic<u32>, 2560>;
var<workgroup> tile_end: atomic<u32>;
var<workgroup> tile_end_uniform: u32;

fn shared_add(i: u32, v: f32) {
    if v == 0.0 {
        return;
    }
    var old = atomicLoad(&batch_grads[i]);
    loop {
        let r = atomicCompareExchangeWeak(&batch_grads[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

fn shared_add_all(j: u32, g0: vec4<f32>, g1: vec4<f32>, g2: vec2<f32>) {
    let base = j * GRADS;
    shared_add(base, g0.x);
    shared_add(base + 1u, g0.y);
    shared_add(base + 2u, g0.z);
    shared_add(base + 3u, g0.w);
    shared_add(base + 4u, g1.x);
    shared_add(base + 5u, g1.y);
    shared_add(base + 6u, g1.z);
    shared_add(base + 7u, g1.w);
    shared_add(base + 8u, g2.x);
    shared_add(base + 9u, g2.y);
}

//ACCUMULATE

@compute @workgroup_size(256)
fn rasterize_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    //LANE_BUILTIN
) {
    let width = u.image.x;
    let height = u.image.y;
    let px = wid.x * TILE + lid % TILE;
    let py = wid.y * TILE + lid / TILE;
    let inside = px < width && py < height;
    let tile = wid.y * u.image.z + wid.x;
    let range = tile_ranges[tile];
    let centre = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);

    var v_colour = vec3<f32>(0.0);
    var v_alpha_out = 0.0;
    var v_depth_px = 0.0;
    var total_rgb = vec3<f32>(0.0);
    var total_depth = 0.0;
    var t_final = 1.0;
    var last = 0u;
    if inside {
        let pix = py * width + px;
        let vr = v_rgba[pix];
        v_colour = vr.xyz;
        v_alpha_out = vr.w;
        if params.has_v_depth != 0u {
            v_depth_px = v_depth[pix];
        }
        total_rgb = out_rgba[pix].xyz;
        total_depth = out_depth[pix];
        t_final = out_final_t[pix];
        last = out_last[pix];
    }
    // ∂alpha/∂α_j = T_final / (1 − α_j): the T_final factor is common to every splat.
    let v_alpha_folded = v_alpha_out * t_final;
    if lid == 0u {
        atomicStore(&tile_end, range.x);
    }
    workgroupBarrier();
    atomicMax(&tile_end, last);
    workgroupBarrier();
    if lid == 0u {
        tile_end_uniform = atomicLoad(&tile_end);
    }
    let end = workgroupUniformLoad(&tile_end_uniform);

    var t = 1.0;
    var acc_rgb = vec3<f32>(0.0);
    var acc_depth = 0.0;
    for (var batch_start = range.x; batch_start < end; batch_start += BATCH) {
        workgroupBarrier();
        let i = batch_start + lid;
        if i < end {
            let compact = isect_splats[i];
            let s = splats[compact];
            batch_compact[lid] = compact;
            batch_xy_opacity[lid] = vec4<f32>(s.x, s.y, s.opacity, 0.0);
            batch_conic[lid] = vec4<f32>(s.conic_a, s.conic_b, s.conic_c, 0.0);
            batch_colour_z[lid] = vec4<f32>(s.r, s.g, s.b, s.z);
        }
        for (var k = 0u; k < GRADS; k++) {
            atomicStore(&batch_grads[lid * GRADS + k], 0u);
        }
        workgroupBarrier();
        let n = min(BATCH, end - batch_start);
        for (var j = 0u; j < n; j++) {
            var g0 = vec4<f32>(0.0);
            var g1 = vec4<f32>(0.0);
            var g2 = vec2<f32>(0.0);
            var contributes = false;
            if batch_start + j < last {
                let xyo = batch_xy_opacity[j];
                let conic = batch_conic[j].xyz;
                let d = xyo.xy - centre;
                let sigma = 0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) + conic.y * d.x * d.y;
                let gauss = exp(-sigma);
                let raw_alpha = xyo.z * gauss;
                let alpha = min(ALPHA_MAX, raw_alpha);
                if sigma >= 0.0 && alpha >= ALPHA_MIN {
                    contributes = true;
                    let cz = batch_colour_z[j];
                    let weight = alpha * t;
                    let v_rgb_splat = weight * v_colour;
                    let v_z_splat = weight * v_depth_px;
                    acc_rgb += weight * cz.xyz;
                    acc_depth += weight * cz.w;
                    let one_minus = 1.0 - alpha;
                    if raw_alpha <= ALPHA_MAX {
                        let inv = 1.0 / one_minus;
                        let rgb_after = total_rgb - acc_rgb;
                        let depth_after = total_depth - acc_depth;
                        let v_alpha = dot(v_colour, t * cz.xyz - rgb_after * inv) + v_alpha_folded * inv
                            + v_depth_px * (t * cz.w - depth_after * inv);
                        let v_sigma = -v_alpha * alpha;
                        let v_mean = v_sigma
                            * vec2<f32>(conic.x * d.x + conic.y * d.y, conic.y * d.x + conic.z * d.y);
                        g0 = vec4<f32>(v_mean, v_sigma * 0.5 * d.x * d.x, v_sigma * d.x * d.y);
                        g1 = vec4<f32>(v_sigma * 0.5 * d.y * d.y, v_alpha * gauss, v_rgb_splat.x, v_rgb_splat.y);
                    } else {
                        g1 = vec4<f32>(0.0, 0.0, v_rgb_splat.x, v_rgb_splat.y);
                    }
                    g2 = vec2<f32>(v_rgb_splat.z, v_z_splat);
                    t *= one_minus;
                }
            }
            accumulate(j, g0, g1, g2, contributes, LANE_ARG);
        }
        workgroupBarrier();
        if lid < n {
            let base = batch_compact[lid] * GRADS;
            for (var k = 0u; k < GRADS; k++) {
                let v = bitcast<f32>(atomicLoad(&batch_grads[lid * GRADS + k]));
                if v != 0.0 {
                    grad_add_v_splats(base + k, v);
                }
            }
        }
    }
}
