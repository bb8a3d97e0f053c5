// What the two forward rasterization kernels share (`rasterize.wgsl`, `rasterize_lanes.wgsl`; composed
// in src/render/rasterizer/kernels.rs; `project_common.wgsl` is prepended): the bindings, a quad's
// compositing state and the compositing of one splat over a quad. One workgroup per tile (`TILE` pixels a side); each
// invocation owns `QUADS` vec4 quads of pixels (a column of 4 pixels each), so that one splat read
// serves many pixels. Besides RGBA and depth each pixel keeps the final transmittance and one past the
// last intersection that contributed, which the backward replays up to.

@group(0) @binding(0) var<storage, read> u: RenderUniforms;
@group(0) @binding(1) var<storage, read> tile_ranges: array<vec2<u32>>;
@group(0) @binding(2) var<storage, read> isect_splats: array<u32>;
@group(0) @binding(3) var<storage, read> splats: array<Splat>;
@group(0) @binding(4) var<storage, read_write> out_rgba: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> out_depth: array<f32>;
@group(0) @binding(6) var<storage, read_write> out_final_t: array<f32>;
@group(0) @binding(7) var<storage, read_write> out_last: array<u32>;

const TILE: u32 = @TILEu;
const THREADS: u32 = @THREADSu;
const QUADS: u32 = @QUADSu;

struct ForwardQuad {
    at: TileQuad,
    t: vec4<f32>,
    r: vec4<f32>,
    g: vec4<f32>,
    b: vec4<f32>,
    depth: vec4<f32>,
    last: vec4<u32>,
    done: vec4<bool>,
}

fn forward_quad(tile_xy: vec2<u32>, g: u32, width: u32, height: u32) -> ForwardQuad {
    let at = tile_quad(tile_xy, g, TILE, width, height);
    return ForwardQuad(at, vec4<f32>(1.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0),
        vec4<u32>(0u), !at.inside);
}

// Composites intersection `index` (splat `s`) front to back over quad `q`.
fn composite(q: ptr<function, ForwardQuad>, s: StagedSplat, index: u32) {
    // Skip the whole quad's column when no pixel of it can reach α = 1/255.
    let dx = s.xyo.x - (*q).at.cx;
    if 0.5 * dx * dx * s.conic.w <= s.xyo.w {
        let dy = vec4<f32>(s.xyo.y) - (*q).at.cys;
        let sigma = 0.5 * s.conic.x * dx * dx + (0.5 * s.conic.z * dy + s.conic.y * dx) * dy;
        let done = (*q).done;
        if any(!done & (sigma <= vec4<f32>(s.xyo.w))) {
            let t = (*q).t;
            let alpha = min(vec4<f32>(ALPHA_MAX), s.xyo.z * exp(-sigma));
            let next_t = t * (1.0 - alpha);
            let hit = !done & (sigma >= vec4<f32>(0.0)) & (alpha >= vec4<f32>(ALPHA_MIN));
            let stop = hit & (next_t < vec4<f32>(T_MIN));
            let take = hit & !stop;
            let weight = select(vec4<f32>(0.0), alpha * t, take);
            (*q).done = done | stop;
            (*q).r += weight * s.cz.x;
            (*q).g += weight * s.cz.y;
            (*q).b += weight * s.cz.z;
            (*q).depth += weight * s.cz.w;
            (*q).t = select(t, next_t, take);
            (*q).last = select((*q).last, vec4<u32>(index + 1u), take);
        }
    }
}

fn write_quad(q: ForwardQuad, width: u32) {
    for (var k = 0u; k < 4u; k++) {
        if q.at.inside[k] {
            let pix = q.at.pys[k] * width + q.at.px;
            out_rgba[pix] = vec4<f32>(vec3<f32>(q.r[k], q.g[k], q.b[k]) + q.t[k] * u.background, 1.0 - q.t[k]);
            out_depth[pix] = q.depth[k];
            out_final_t[pix] = q.t[k];
            out_last[pix] = q.last[k];
        }
    }
}
