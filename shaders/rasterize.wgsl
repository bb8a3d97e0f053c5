// Forward rasterization, one workgroup per 16×16 tile (driver: src/render/rasterizer.rs;
// `project_common.wgsl` is prepended). Each invocation owns a column of `4·QUADS` pixels held as
// `QUADS` vec4 quads: lines marked `@q` and `//@quads{ … //@}` blocks are repeated per quad by the
// driver, with `QUADS` 8 (8 invocations) on CPU adapters and 1 (64 invocations) elsewhere. On lavapipe
// every workgroup-memory load costs about as much as a whole vec4 of arithmetic, so owning many pixels
// per invocation divides the loads per splat. The tile's splats, already in depth order, are staged
// through workgroup memory 64 at a time, composited front to back, and the tile stops as soon as every
// pixel is done. Besides RGBA and depth it keeps, per pixel, the final transmittance and one past the
// last intersection that contributed, which the backward replays up to.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> tile_ranges: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> isect_splats: array<u32>;
@group(0) @binding(3) var<storage, read> splats: array<Splat>;
@group(0) @binding(4) var<storage, read_write> out_rgba: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(6) var<storage, read_write> out_final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_last: array<u32>;

const THREADS: u32 = @THREADSu;
const BATCH: u32 = 64u;
const QUADS: u32 = @QUADSu;

var<workgroup> batch_xy_opacity: array<vec4<f32>, BATCH>;
var<workgroup> batch_conic: array<vec4<f32>, BATCH>;
var<workgroup> batch_colour_z: array<vec4<f32>, BATCH>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> all_done: u32;

@compute @workgroup_size(@THREADS)
fn rasterize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let width = u.image.x;
    let height = u.image.y;
    let tile = wid.y * u.image.z + wid.x;
    let range = tile_ranges[tile];
//@quads{
    let quad_@q = tile_quad(wid.xy, @qu * THREADS + lid, width, height);
    let px_@q = quad_@q.px;
    let cx_@q = quad_@q.cx;
    let pys_@q = quad_@q.pys;
    let inside_@q = quad_@q.inside;
    let cys_@q = quad_@q.cys;
    var t_@q = vec4<f32>(1.0);
    var r_@q = vec4<f32>(0.0);
    var g_@q = vec4<f32>(0.0);
    var b_@q = vec4<f32>(0.0);
    var depth_@q = vec4<f32>(0.0);
    var last_@q = vec4<u32>(0u);
    var done_@q = !inside_@q;
//@}
    var counted = false;
    if lid == 0u {
        atomicStore(&done_count, 0u);
    }
    for (var batch_start = range.x; batch_start < range.y; batch_start += BATCH) {
        workgroupBarrier();
        if lid == 0u {
            all_done = select(0u, 1u, atomicLoad(&done_count) >= THREADS);
        }
        for (var i = lid; i < BATCH; i += THREADS) {
            if batch_start + i < range.y {
                let s = splats[isect_splats[batch_start + i]];
                // w: the σ below which α can reach 1/255 (with slack: only a gate, the exact test follows).
                batch_xy_opacity[i] = vec4<f32>(s.x, s.y, s.opacity, log(255.0 * s.opacity) + 1e-3);
                // w: A − B²/C, so that ½·dx²·w is the least σ over a pixel column at offset dx.
                batch_conic[i] = vec4<f32>(s.conic_a, s.conic_b, s.conic_c, s.conic_a - s.conic_b * s.conic_b / s.conic_c);
                batch_colour_z[i] = vec4<f32>(s.r, s.g, s.b, s.z);
            }
        }
        if workgroupUniformLoad(&all_done) != 0u {
            break;
        }
        let n = min(BATCH, range.y - batch_start);
        var any_left = true;
        for (var j = 0u; j < n && any_left; j++) {
            let xyo = batch_xy_opacity[j];
            let conic = batch_conic[j];
            let cz = batch_colour_z[j];
//@quads{
            // Skip the whole quad's column when no pixel of it can reach α = 1/255.
            let dx_@q = xyo.x - cx_@q;
            if 0.5 * dx_@q * dx_@q * conic.w <= xyo.w {
                let dx = dx_@q;
                let quad_x = 0.5 * conic.x * dx * dx;
                let quad_y = conic.y * dx;
                let dy = vec4<f32>(xyo.y) - cys_@q;
                let sigma = quad_x + (0.5 * conic.z * dy + quad_y) * dy;
                if any(!done_@q & (sigma <= vec4<f32>(xyo.w))) {
                let alpha = min(vec4<f32>(ALPHA_MAX), xyo.z * exp(-sigma));
                let next_t = t_@q * (1.0 - alpha);
                let hit = !done_@q & (sigma >= vec4<f32>(0.0)) & (alpha >= vec4<f32>(ALPHA_MIN));
                let stop = hit & (next_t < vec4<f32>(T_MIN));
                done_@q = done_@q | stop;
                let take = hit & !stop;
                let weight = select(vec4<f32>(0.0), alpha * t_@q, take);
                r_@q += weight * cz.x;
                g_@q += weight * cz.y;
                b_@q += weight * cz.z;
                depth_@q += weight * cz.w;
                t_@q = select(t_@q, next_t, take);
                last_@q = select(last_@q, vec4<u32>(batch_start + j + 1u), take);
                }
            }
//@}
            any_left = false
            || !all(done_@q)
            ;
        }
        if !any_left && !counted {
            counted = true;
            atomicAdd(&done_count, 1u);
        }
    }
//@quads{
    for (var k = 0u; k < 4u; k++) {
        if inside_@q[k] {
            let pix = pys_@q[k] * width + px_@q;
            out_rgba[pix] = vec4<f32>(vec3<f32>(r_@q[k], g_@q[k], b_@q[k]) + t_@q[k] * u.background.xyz, 1.0 - t_@q[k]);
            out_depth[pix] = depth_@q[k];
            out_final_t[pix] = t_@q[k];
            out_last[pix] = last_@q[k];
        }
    }
//@}
}
