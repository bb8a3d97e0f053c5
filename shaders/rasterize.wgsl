// Forward rasterization, one 256-invocation workgroup per 16×16 tile, one pixel per invocation (driver:
// src/render/rasterizer.rs; `project_common.wgsl` is prepended). The tile's splats, already in depth
// order, are staged through workgroup memory 256 at a time; the tile stops as soon as every pixel is
// done. Besides RGBA and depth it keeps, per pixel, the final transmittance and one past the last
// intersection that contributed, which the backward replays up to.

@group(0) @binding(0) var<uniform> u: Uniforms;
@group(0) @binding(1) var<storage, read> tile_ranges: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> isect_splats: array<u32>;
@group(0) @binding(3) var<storage, read> splats: array<Splat>;
@group(0) @binding(4) var<storage, read_write> out_rgba: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(6) var<storage, read_write> out_final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_last: array<u32>;

const BATCH: u32 = 256u;

var<workgroup> batch_xy_opacity: array<vec4<f32>, BATCH>;
var<workgroup> batch_conic: array<vec4<f32>, BATCH>;
var<workgroup> batch_colour_z: array<vec4<f32>, BATCH>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> all_done: u32;

@compute @workgroup_size(256)
fn rasterize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let width = u.image.x;
    let height = u.image.y;
    let px = wid.x * TILE + lid % TILE;
    let py = wid.y * TILE + lid / TILE;
    let inside = px < width && py < height;
    let tile = wid.y * u.image.z + wid.x;
    let range = tile_ranges[tile];
    let centre = vec2<f32>(f32(px) + 0.5, f32(py) + 0.5);

    var t = 1.0;
    var rgb = vec3<f32>(0.0);
    var depth = 0.0;
    var last = 0u;
    var done = !inside;
    var counted = false;
    if lid == 0u {
        atomicStore(&done_count, 0u);
    }
    for (var batch_start = range.x; batch_start < range.y; batch_start += BATCH) {
        workgroupBarrier();
        if lid == 0u {
            all_done = select(0u, 1u, atomicLoad(&done_count) >= 256u);
        }
        let i = batch_start + lid;
        if i < range.y {
            let s = splats[isect_splats[i]];
            batch_xy_opacity[lid] = vec4<f32>(s.x, s.y, s.opacity, 0.0);
            batch_conic[lid] = vec4<f32>(s.conic_a, s.conic_b, s.conic_c, 0.0);
            batch_colour_z[lid] = vec4<f32>(s.r, s.g, s.b, s.z);
        }
        if workgroupUniformLoad(&all_done) != 0u {
            break;
        }
        let n = min(BATCH, range.y - batch_start);
        for (var j = 0u; j < n && !done; j++) {
            let xyo = batch_xy_opacity[j];
            let conic = batch_conic[j].xyz;
            let d = xyo.xy - centre;
            let sigma = 0.5 * (conic.x * d.x * d.x + conic.z * d.y * d.y) + conic.y * d.x * d.y;
            if sigma < 0.0 {
                continue;
            }
            let alpha = min(ALPHA_MAX, xyo.z * exp(-sigma));
            if alpha < ALPHA_MIN {
                continue;
            }
            let next_t = t * (1.0 - alpha);
            if next_t < T_MIN {
                done = true;
                break;
            }
            let cz = batch_colour_z[j];
            let weight = alpha * t;
            rgb += weight * cz.xyz;
            depth += weight * cz.w;
            t = next_t;
            last = batch_start + j + 1u;
        }
        if done && !counted {
            counted = true;
            atomicAdd(&done_count, 1u);
        }
    }
    if inside {
        let pix = py * width + px;
        out_rgba[pix] = vec4<f32>(rgb + t * u.background.xyz, 1.0 - t);
        out_depth[pix] = depth;
        out_final_t[pix] = t;
        out_last[pix] = last;
    }
}
