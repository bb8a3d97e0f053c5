// What the two backward rasterization kernels share (`rasterize_backward.wgsl`,
// `rasterize_backward_lanes.wgsl`; composed in src/render/rasterizer/kernels.rs; `project_common.wgsl`
// and `grad_atomic.wgsl` are prepended; `//@if` lines are kept per flag; the rules: src/gpu/wgsl.rs): the
// bindings, a quad's replay state and the gradient of one splat over a quad. One workgroup per tile
// (`TILE` pixels a side), pixels owned as in the forward. Each pixel replays its forward compositing front to back, up to
// the last intersection that contributed, and computes per splat the gradient of (2D mean, conic,
// opacity, colour, depth); the kernels sum it over the tile and add it once per splat and batch to
// `grad_out[compact · 10 + k]`, k = (mean x, mean y, conic a, b, c, opacity, r, g, b, z).

struct BackwardParams {
    has_v_depth: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

@group(0) @binding(0) var<storage, read> u: RenderUniforms;
@group(0) @binding(1) var<storage, read> params: BackwardParams;
@group(0) @binding(2) var<storage, read> tile_ranges: array<vec2<u32>>;
@group(0) @binding(3) var<storage, read> isect_splats: array<u32>;
@group(0) @binding(4) var<storage, read> splats: array<Splat>;
@group(0) @binding(5) var<storage, read> out_rgba: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> out_depth: array<f32>;
@group(0) @binding(7) var<storage, read> out_final_t: array<f32>;
@group(0) @binding(8) var<storage, read> out_last: array<u32>;
@group(0) @binding(9) var<storage, read> v_rgba: array<vec4<f32>>;
@group(0) @binding(10) var<storage, read> v_depth: array<f32>;
@group(0) @binding(11) var<storage, read_write> grad_out: array<GradAtomic>;

const TILE: u32 = @TILEu;
const THREADS: u32 = @THREADSu;
const QUADS: u32 = @QUADSu;
const GRADS: u32 = 10u;

struct BackwardQuad {
    at: TileQuad,
    // Upstream gradients of the pixels, v_alpha already times the final transmittance.
    v_r: vec4<f32>,
    v_g: vec4<f32>,
    v_b: vec4<f32>,
    v_alpha: vec4<f32>,
    v_depth: vec4<f32>,
    // The forward's composited colour and depth (without background) and its `last`.
    total_r: vec4<f32>,
    total_g: vec4<f32>,
    total_b: vec4<f32>,
    total_depth: vec4<f32>,
    last: vec4<u32>,
    // The replay: transmittance and what the splats so far contributed.
    t: vec4<f32>,
    acc_r: vec4<f32>,
    acc_g: vec4<f32>,
    acc_b: vec4<f32>,
    acc_depth: vec4<f32>,
}

fn backward_quad(tile_xy: vec2<u32>, g: u32, width: u32, height: u32) -> BackwardQuad {
    var q: BackwardQuad;
    q.at = tile_quad(tile_xy, g, TILE, width, height);
    q.t = vec4<f32>(1.0);
    for (var k = 0u; k < 4u; k++) {
        if q.at.inside[k] {
            let pix = q.at.pys[k] * width + q.at.px;
            let vr = v_rgba[pix];
            let total = out_rgba[pix];
            q.v_r[k] = vr.x;
            q.v_g[k] = vr.y;
            q.v_b[k] = vr.z;
            // ∂alpha/∂α_j = T_final / (1 − α_j): the T_final factor is common to every splat.
            q.v_alpha[k] = vr.w * out_final_t[pix];
            if params.has_v_depth != 0u {
                q.v_depth[k] = v_depth[pix];
            }
            q.total_r[k] = total.x;
            q.total_g[k] = total.y;
            q.total_b[k] = total.z;
            q.total_depth[k] = out_depth[pix];
            q.last[k] = out_last[pix];
        }
    }
    return q;
}

// One past the last intersection any pixel of the quad replays.
fn quad_end(q: BackwardQuad) -> u32 {
    return max(max(q.last.x, q.last.y), max(q.last.z, q.last.w));
}

fn sum4(v: vec4<f32>) -> f32 {
    return (v.x + v.y) + (v.z + v.w);
}

// One splat's gradient, summed over pixels: (mean x, mean y, conic a, b), (conic c, opacity, r, g),
// (b, z); `contributes` when any pixel took it.
struct SplatGrads {
    g0: vec4<f32>,
    g1: vec4<f32>,
    g2: vec2<f32>,
    contributes: bool,
}

fn no_grads() -> SplatGrads {
    return SplatGrads(vec4<f32>(0.0), vec4<f32>(0.0), vec2<f32>(0.0), false);
}

// Replays intersection `index` (splat `s`) over quad `q` and adds its pixels' gradients to `grads`.
fn backprop(q: ptr<function, BackwardQuad>, s: StagedSplat, index: u32, grads: ptr<function, SplatGrads>) {
    // Skip the whole quad's column when no pixel of it can reach α = 1/255.
    let dx = s.xyo.x - (*q).at.cx;
    if 0.5 * dx * dx * s.conic.w > s.xyo.w {
        return;
    }
    let dy = vec4<f32>(s.xyo.y) - (*q).at.cys;
    let sigma = 0.5 * s.conic.x * dx * dx + (0.5 * s.conic.z * dy + s.conic.y * dx) * dy;
    let live = vec4<u32>(index) < (*q).last;
    if !any(live & (sigma <= vec4<f32>(s.xyo.w))) {
        return;
    }
    let gauss = exp(-sigma);
    let raw_alpha = s.xyo.z * gauss;
    let alpha = min(vec4<f32>(ALPHA_MAX), raw_alpha);
    let hit = live & (sigma >= vec4<f32>(0.0)) & (alpha >= vec4<f32>(ALPHA_MIN));
    if !any(hit) {
        return;
    }
    let cz = s.cz;
    let conic = s.conic;
    let t = (*q).t;
    let weight = select(vec4<f32>(0.0), alpha * t, hit);
    (*grads).contributes = true;
    (*grads).g1.z += dot(weight, (*q).v_r);
    (*grads).g1.w += dot(weight, (*q).v_g);
    (*grads).g2.x += dot(weight, (*q).v_b);
    (*grads).g2.y += dot(weight, (*q).v_depth);
    let acc_r = (*q).acc_r + weight * cz.x;
    let acc_g = (*q).acc_g + weight * cz.y;
    let acc_b = (*q).acc_b + weight * cz.z;
    let acc_depth = (*q).acc_depth + weight * cz.w;
    (*q).acc_r = acc_r;
    (*q).acc_g = acc_g;
    (*q).acc_b = acc_b;
    (*q).acc_depth = acc_depth;
    let one_minus = 1.0 - alpha;
    let inv = 1.0 / one_minus;
    var v_alpha = (*q).v_r * (t * cz.x - ((*q).total_r - acc_r) * inv)
        + (*q).v_g * (t * cz.y - ((*q).total_g - acc_g) * inv)
        + (*q).v_b * (t * cz.z - ((*q).total_b - acc_b) * inv)
        + (*q).v_alpha * inv
        + (*q).v_depth * (t * cz.w - ((*q).total_depth - acc_depth) * inv);
    // No gradient through α where o·G is clamped at 0.99, nor for pixels it skipped.
    v_alpha = select(vec4<f32>(0.0), v_alpha, hit & (raw_alpha <= vec4<f32>(ALPHA_MAX)));
    let v_sigma = -v_alpha * alpha;
    (*grads).g0.x += dot(v_sigma, conic.x * dx + conic.y * dy);
    (*grads).g0.y += dot(v_sigma, conic.y * dx + conic.z * dy);
    (*grads).g0.z += 0.5 * dx * dx * sum4(v_sigma);
    (*grads).g0.w += dx * dot(v_sigma, dy);
    (*grads).g1.x += 0.5 * dot(v_sigma, dy * dy);
    (*grads).g1.y += dot(v_alpha, gauss);
    (*q).t = select(t, t * one_minus, hit);
}

fn global_add(i: u32, v: f32) {
    if v != 0.0 {
        grad_add(i, v);
    }
}

// A splat's gradient as the 10 values of its `grad_out` row, in order.
fn grad_values(g: SplatGrads) -> array<f32, 10> {
    return array<f32, 10>(g.g0.x, g.g0.y, g.g0.z, g.g0.w, g.g1.x, g.g1.y, g.g1.z, g.g1.w, g.g2.x, g.g2.y);
}

// Adds a splat's tile sums to its global gradient.
fn add_splat_grads(compact: u32, g: SplatGrads) {
    var values = grad_values(g);
    for (var k = 0u; k < GRADS; k++) {
        global_add(compact * GRADS + k, values[k]);
    }
}
