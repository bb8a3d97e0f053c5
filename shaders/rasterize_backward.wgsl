// Backward of the rasterization, one workgroup per 16×16 tile (driver: src/render/rasterizer.rs;
// `project_common.wgsl` and the float-atomic helpers are prepended). Pixels are owned as in
// `rasterize.wgsl`: a column of `4·QUADS` pixels per invocation as vec4 quads, the `@q` lines and
// `//@quads{ … //@}` blocks repeated per quad by the driver.
// Each pixel replays its forward compositing front to back, up to the last intersection that
// contributed, and computes per splat the gradient of (2D mean, conic, opacity, colour, depth). An
// invocation first sums its own pixels' contributions to a splat, the tile's invocations then sum in
// workgroup memory (over a subgroup first where subgroups exist, see `accumulate`), and one global
// atomic add per component per splat and batch goes to `v_splats[compact · 10 + k]`,
// k = (mean x, mean y, conic a, b, c, opacity, r, g, b, z).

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

const THREADS: u32 = @THREADSu;
const BATCH: u32 = 64u;
const QUADS: u32 = @QUADSu;
const GRADS: u32 = 10u;

var<workgroup> batch_xy_opacity: array<vec4<f32>, BATCH>;
var<workgroup> batch_conic: array<vec4<f32>, BATCH>;
var<workgroup> batch_colour_z: array<vec4<f32>, BATCH>;
var<workgroup> batch_compact: array<u32, BATCH>;
// Bit patterns of f32 sums, added with a compare-exchange loop (portable to every adapter).
var<workgroup> batch_grads: array<atomic<u32>, 640>;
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

fn sum4(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

@compute @workgroup_size(@THREADS)
fn rasterize_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    //LANE_BUILTIN
) {
    let width = u.image.x;
    let height = u.image.y;
    let tile = wid.y * u.image.z + wid.x;
    let range = tile_ranges[tile];
    let has_v_depth = params.has_v_depth != 0u;
    var my_end = range.x;
//@quads{
    let quad_@q = tile_quad(wid.xy, @qu * THREADS + lid, width, height);
    let px_@q = quad_@q.px;
    let cx_@q = quad_@q.cx;
    let pys_@q = quad_@q.pys;
    let inside_@q = quad_@q.inside;
    let cys_@q = quad_@q.cys;
    var v_r_@q = vec4<f32>(0.0);
    var v_g_@q = vec4<f32>(0.0);
    var v_b_@q = vec4<f32>(0.0);
    var v_alpha_@q = vec4<f32>(0.0);
    var v_depth_@q = vec4<f32>(0.0);
    var total_r_@q = vec4<f32>(0.0);
    var total_g_@q = vec4<f32>(0.0);
    var total_b_@q = vec4<f32>(0.0);
    var total_depth_@q = vec4<f32>(0.0);
    var last_@q = vec4<u32>(0u);
    for (var k = 0u; k < 4u; k++) {
        if inside_@q[k] {
            let pix = pys_@q[k] * width + px_@q;
            let vr = v_rgba[pix];
            let final_t = out_final_t[pix];
            let total = out_rgba[pix];
            v_r_@q[k] = vr.x;
            v_g_@q[k] = vr.y;
            v_b_@q[k] = vr.z;
            // ∂alpha/∂α_j = T_final / (1 − α_j): the T_final factor is common to every splat.
            v_alpha_@q[k] = vr.w * final_t;
            if has_v_depth {
                v_depth_@q[k] = v_depth[pix];
            }
            total_r_@q[k] = total.x;
            total_g_@q[k] = total.y;
            total_b_@q[k] = total.z;
            total_depth_@q[k] = out_depth[pix];
            last_@q[k] = out_last[pix];
            my_end = max(my_end, last_@q[k]);
        }
    }
    var t_@q = vec4<f32>(1.0);
    var acc_r_@q = vec4<f32>(0.0);
    var acc_g_@q = vec4<f32>(0.0);
    var acc_b_@q = vec4<f32>(0.0);
    var acc_depth_@q = vec4<f32>(0.0);
//@}
    if lid == 0u {
        atomicStore(&tile_end, range.x);
    }
    workgroupBarrier();
    atomicMax(&tile_end, my_end);
    workgroupBarrier();
    if lid == 0u {
        tile_end_uniform = atomicLoad(&tile_end);
    }
    let end = workgroupUniformLoad(&tile_end_uniform);

    for (var batch_start = range.x; batch_start < end; batch_start += BATCH) {
        workgroupBarrier();
        for (var i = lid; i < BATCH; i += THREADS) {
            if batch_start + i < end {
                let compact = isect_splats[batch_start + i];
                let s = splats[compact];
                batch_compact[i] = compact;
                // w: the σ below which α can reach 1/255 (with slack: only a gate, the exact test follows).
                batch_xy_opacity[i] = vec4<f32>(s.x, s.y, s.opacity, log(255.0 * s.opacity) + 1e-3);
                // w: A − B²/C, so that ½·dx²·w is the least σ over a pixel column at offset dx.
                batch_conic[i] = vec4<f32>(s.conic_a, s.conic_b, s.conic_c, s.conic_a - s.conic_b * s.conic_b / s.conic_c);
                batch_colour_z[i] = vec4<f32>(s.r, s.g, s.b, s.z);
            }
            for (var k = 0u; k < GRADS; k++) {
                atomicStore(&batch_grads[i * GRADS + k], 0u);
            }
        }
        workgroupBarrier();
        let n = min(BATCH, end - batch_start);
        for (var j = 0u; j < n; j++) {
            let index = vec4<u32>(batch_start + j);
            let xyo = batch_xy_opacity[j];
            let conic = batch_conic[j];
            let cz = batch_colour_z[j];
            var g0 = vec4<f32>(0.0);
            var g1 = vec4<f32>(0.0);
            var g2 = vec2<f32>(0.0);
            var contributes = false;
//@quads{
            // Skip the whole quad's column when no pixel of it can reach α = 1/255.
            let dx_@q = xyo.x - cx_@q;
            if 0.5 * dx_@q * dx_@q * conic.w <= xyo.w {
                let dx = dx_@q;
                let quad_x = 0.5 * conic.x * dx * dx;
                let quad_y = conic.y * dx;
                let dy = vec4<f32>(xyo.y) - cys_@q;
                let sigma = quad_x + (0.5 * conic.z * dy + quad_y) * dy;
                let live = index < last_@q;
                if any(live & (sigma <= vec4<f32>(xyo.w))) {
                let gauss = exp(-sigma);
                let raw_alpha = xyo.z * gauss;
                let alpha = min(vec4<f32>(ALPHA_MAX), raw_alpha);
                let hit = live & (sigma >= vec4<f32>(0.0)) & (alpha >= vec4<f32>(ALPHA_MIN));
                if any(hit) {
                    contributes = true;
                    let weight = select(vec4<f32>(0.0), alpha * t_@q, hit);
                    g1.z += dot(weight, v_r_@q);
                    g1.w += dot(weight, v_g_@q);
                    g2.x += dot(weight, v_b_@q);
                    g2.y += dot(weight, v_depth_@q);
                    acc_r_@q += weight * cz.x;
                    acc_g_@q += weight * cz.y;
                    acc_b_@q += weight * cz.z;
                    acc_depth_@q += weight * cz.w;
                    let one_minus = 1.0 - alpha;
                    let inv = 1.0 / one_minus;
                    let t = t_@q;
                    var v_alpha = v_r_@q * (t * cz.x - (total_r_@q - acc_r_@q) * inv)
                        + v_g_@q * (t * cz.y - (total_g_@q - acc_g_@q) * inv)
                        + v_b_@q * (t * cz.z - (total_b_@q - acc_b_@q) * inv)
                        + v_alpha_@q * inv
                        + v_depth_@q * (t * cz.w - (total_depth_@q - acc_depth_@q) * inv);
                    // No gradient through α where o·G is clamped at 0.99, nor for pixels it skipped.
                    v_alpha = select(vec4<f32>(0.0), v_alpha, hit & (raw_alpha <= vec4<f32>(ALPHA_MAX)));
                    let v_sigma = -v_alpha * alpha;
                    g0.x += dot(v_sigma, conic.x * dx + conic.y * dy);
                    g0.y += dot(v_sigma, conic.y * dx + conic.z * dy);
                    g0.z += 0.5 * dx * dx * sum4(v_sigma);
                    g0.w += dx * dot(v_sigma, dy);
                    g1.x += 0.5 * dot(v_sigma, dy * dy);
                    g1.y += dot(v_alpha, gauss);
                    t_@q = select(t, t * one_minus, hit);
                }
                }
            }
//@}
            accumulate(j, g0, g1, g2, contributes, LANE_ARG);
        }
        workgroupBarrier();
        for (var i = lid; i < n; i += THREADS) {
            let base = batch_compact[i] * GRADS;
            for (var k = 0u; k < GRADS; k++) {
                let v = bitcast<f32>(atomicLoad(&batch_grads[i * GRADS + k]));
                if v != 0.0 {
                    grad_add_v_splats(base + k, v);
                }
            }
        }
    }
}
