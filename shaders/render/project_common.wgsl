// Shared by every rasterizer kernel (composed in src/render/rasterizer/kernels.rs): the per-render
// uniforms, the projected-splat record, and the per-Gaussian projection maths of the contract in
// src/render/mod.rs. The forward projection and the backward's recomputation both call
// `project_gaussian`, so they agree.

const ALPHA_MIN: f32 = 0.00392156862745098; // 1/255
const ALPHA_MAX: f32 = 0.99;
const T_MIN: f32 = 1e-4;
const NEAR: f32 = 0.01;
const BLUR: f32 = 0.3;

struct RenderUniforms {
    // The rows of the world-to-camera rotation R, and the translation t.
    rotation_row0: vec3<f32>,
    _pad0: f32,
    rotation_row1: vec3<f32>,
    _pad1: f32,
    rotation_row2: vec3<f32>,
    _pad2: f32,
    translation: vec3<f32>,
    _pad3: f32,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    background: vec3<f32>,
    _pad4: f32,
    width: u32,
    height: u32,
    tiles_x: u32,
    tiles_y: u32,
    gaussian_count: u32,
    // SH coefficients per colour channel as stored, and of the active degree.
    stored_sh_coeffs: u32,
    active_sh_coeffs: u32,
    // Set after the projection's count readback, like `intersection_count`.
    visible_count: u32,
    intersection_count: u32,
    tile_count: u32,
    // Screen radius above which a splat's intersections are also counted as oversized.
    oversized_radius: u32,
    tile_side: u32,
}

// One visible Gaussian as the rasterizer sees it (compact index order).
struct Splat {
    x: f32,
    y: f32,
    conic_a: f32,
    conic_b: f32,
    conic_c: f32,
    opacity: f32,
    r: f32,
    g: f32,
    b: f32,
    z: f32,
}

fn is_finite(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7f800000u) != 0x7f800000u;
}

fn is_finite3(v: vec3<f32>) -> bool {
    return is_finite(v.x) && is_finite(v.y) && is_finite(v.z);
}

fn camera_rotation(u: RenderUniforms) -> mat3x3<f32> {
    // WGSL matrices are column-major: the columns of R are built from its rows.
    return transpose(mat3x3<f32>(u.rotation_row0, u.rotation_row1, u.rotation_row2));
}

fn quat_to_rotation(q: vec4<f32>) -> mat3x3<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    // Columns of the row-major matrix of the contract.
    return mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
}

// Everything the forward computes for one Gaussian, kept for the backward's chain rule.
struct Projection {
    visible: bool,
    p: vec3<f32>,
    qn: vec4<f32>,
    q_norm: f32,
    rq: mat3x3<f32>,
    scale: vec3<f32>,
    cov3d: mat3x3<f32>,
    // Clamped tx, ty and whether each stayed inside the clamp.
    txy: vec2<f32>,
    x_inside: bool,
    y_inside: bool,
    // J·R as three columns of a 2×3 matrix.
    jr: mat3x2<f32>,
    // Blurred 2D covariance (a, b, c) and its determinant.
    cov2d: vec3<f32>,
    det: f32,
    conic: vec3<f32>,
    mean2d: vec2<f32>,
    opacity: f32,
    // Tile rectangle [x0, x1) × [y0, y1).
    rect: vec4<u32>,
}

// Half extents, in pixels, of the box where the splat's alpha reaches 1/255.
fn screen_extent(cov2d: vec3<f32>, opacity: f32) -> vec2<f32> {
    let thr = log(255.0 * opacity);
    return vec2<f32>(sqrt(2.0 * thr * cov2d.x), sqrt(2.0 * thr * cov2d.z));
}

// The screen radius the trainer bounds: the larger half extent, whole pixels, saturating.
fn screen_radius(cov2d: vec3<f32>, opacity: f32) -> u32 {
    let extent = screen_extent(cov2d, opacity);
    return u32(min(ceil(max(extent.x, extent.y)), 1e9));
}

// The tile rectangle of the contract's step 9, in tiles of `u.tile_side`; the count pass stores it and
// the emit pass reads it back, so both see the same tiles.
fn tile_rect(u: RenderUniforms, mean2d: vec2<f32>, cov2d: vec3<f32>, opacity: f32) -> vec4<u32> {
    let extent = screen_extent(cov2d, opacity);
    let tiles = vec2<f32>(f32(u.tiles_x), f32(u.tiles_y));
    let side = f32(u.tile_side);
    let lo = floor((mean2d - extent) / side);
    let hi = ceil((mean2d + extent) / side);
    if !(is_finite(lo.x) && is_finite(lo.y) && is_finite(hi.x) && is_finite(hi.y)) {
        return vec4<u32>(0u);
    }
    let lo_c = clamp(lo, vec2<f32>(0.0), tiles);
    let hi_c = clamp(hi, vec2<f32>(0.0), tiles);
    return vec4<u32>(u32(lo_c.x), u32(hi_c.x), u32(lo_c.y), u32(hi_c.y));
}

fn project_gaussian(u: RenderUniforms, mean: vec3<f32>, log_scale: vec3<f32>, quat: vec4<f32>, raw_opacity: f32)
    -> Projection {
    var r: Projection;
    r.visible = false;
    if !(is_finite3(mean) && is_finite3(log_scale) && is_finite(quat.x) && is_finite3(quat.yzw)
        && is_finite(raw_opacity)) {
        return r;
    }
    let rot = camera_rotation(u);
    let p = rot * mean + u.translation;
    r.p = p;
    if !(p.z > NEAR) || !is_finite3(p) {
        return r;
    }
    let q_norm2 = dot(quat, quat);
    if !(q_norm2 >= 1e-12) || !is_finite(q_norm2) {
        return r;
    }
    r.q_norm = sqrt(q_norm2);
    r.qn = quat / r.q_norm;
    r.rq = quat_to_rotation(r.qn);
    r.scale = exp(log_scale);
    let m = mat3x3<f32>(r.rq[0] * r.scale.x, r.rq[1] * r.scale.y, r.rq[2] * r.scale.z);
    r.cov3d = m * transpose(m);

    let fx = u.fx;
    let fy = u.fy;
    let cx = u.cx;
    let cy = u.cy;
    let w = f32(u.width);
    let h = f32(u.height);
    let z = p.z;
    let ux = p.x / z;
    let uy = p.y / z;
    let lim_x = vec2<f32>((-0.15 * w - cx) / fx, (1.15 * w - cx) / fx);
    let lim_y = vec2<f32>((-0.15 * h - cy) / fy, (1.15 * h - cy) / fy);
    r.x_inside = ux >= lim_x.x && ux <= lim_x.y;
    r.y_inside = uy >= lim_y.x && uy <= lim_y.y;
    let tx = z * clamp(ux, lim_x.x, lim_x.y);
    let ty = z * clamp(uy, lim_y.x, lim_y.y);
    r.txy = vec2<f32>(tx, ty);
    // J as a 2×3 matrix (three columns).
    let jac = mat3x2<f32>(
        vec2<f32>(fx / z, 0.0),
        vec2<f32>(0.0, fy / z),
        vec2<f32>(-fx * tx / (z * z), -fy * ty / (z * z)),
    );
    r.jr = jac * rot;
    let cov2 = r.jr * r.cov3d * transpose(r.jr);
    let a = cov2[0][0] + BLUR;
    let b = cov2[1][0];
    let c = cov2[1][1] + BLUR;
    r.cov2d = vec3<f32>(a, b, c);
    // Not fused: the same rounding everywhere the determinant is needed.
    let ac = a * c;
    let bb = b * b;
    let det = ac - bb;
    r.det = det;
    if !(det > 0.0) || !is_finite(det) || !is_finite(a) || !is_finite(c) {
        return r;
    }
    r.conic = vec3<f32>(c / det, -b / det, a / det);
    r.mean2d = vec2<f32>(fx * ux + cx, fy * uy + cy);
    if !is_finite(r.mean2d.x) || !is_finite(r.mean2d.y) || !is_finite3(r.conic) {
        return r;
    }
    r.opacity = 1.0 / (1.0 + exp(-raw_opacity));
    if !(r.opacity >= ALPHA_MIN) {
        return r;
    }
    r.rect = tile_rect(u, r.mean2d, r.cov2d, r.opacity);
    r.visible = r.rect.y > r.rect.x && r.rect.w > r.rect.z;
    return r;
}

const SH_C0: f32 = 0.28209479177387814;
const SH_C1: f32 = 0.4886025119029199;
const SH_C2_0: f32 = 1.0925484305920792;
const SH_C2_1: f32 = -1.0925484305920792;
const SH_C2_2: f32 = 0.31539156525252005;
const SH_C2_3: f32 = -1.0925484305920792;
const SH_C2_4: f32 = 0.5462742152960396;
const SH_C3_0: f32 = -0.5900435899266435;
const SH_C3_1: f32 = 2.890611442640554;
const SH_C3_2: f32 = -0.4570457994644658;
const SH_C3_3: f32 = 0.3731763325901154;
const SH_C3_4: f32 = -0.4570457994644658;
const SH_C3_5: f32 = 1.445305721320277;
const SH_C3_6: f32 = -0.5900435899266435;

// The 16 real SH basis values (graphdeco's order) at unit direction d, straight-line: CPU adapters run
// every case of a `switch` under masks, so a per-coefficient switch would cost 16×.
fn sh_basis16(d: vec3<f32>) -> array<f32, 16> {
    let x = d.x;
    let y = d.y;
    let z = d.z;
    let xx = x * x;
    let yy = y * y;
    let zz = z * z;
    return array<f32, 16>(
        SH_C0,
        -SH_C1 * y,
        SH_C1 * z,
        -SH_C1 * x,
        SH_C2_0 * x * y,
        SH_C2_1 * y * z,
        SH_C2_2 * (2.0 * zz - xx - yy),
        SH_C2_3 * x * z,
        SH_C2_4 * (xx - yy),
        SH_C3_0 * y * (3.0 * xx - yy),
        SH_C3_1 * x * y * z,
        SH_C3_2 * y * (4.0 * zz - xx - yy),
        SH_C3_3 * z * (2.0 * zz - 3.0 * xx - 3.0 * yy),
        SH_C3_4 * x * (4.0 * zz - xx - yy),
        SH_C3_5 * z * (xx - yy),
        SH_C3_6 * x * (xx - 3.0 * yy),
    );
}

// Gradients of the 16 basis values with respect to the direction's components.
fn sh_basis_grad16(d: vec3<f32>) -> array<vec3<f32>, 16> {
    let x = d.x;
    let y = d.y;
    let z = d.z;
    let xx = x * x;
    let yy = y * y;
    let zz = z * z;
    return array<vec3<f32>, 16>(
        vec3<f32>(0.0),
        vec3<f32>(0.0, -SH_C1, 0.0),
        vec3<f32>(0.0, 0.0, SH_C1),
        vec3<f32>(-SH_C1, 0.0, 0.0),
        SH_C2_0 * vec3<f32>(y, x, 0.0),
        SH_C2_1 * vec3<f32>(0.0, z, y),
        SH_C2_2 * vec3<f32>(-2.0 * x, -2.0 * y, 4.0 * z),
        SH_C2_3 * vec3<f32>(z, 0.0, x),
        SH_C2_4 * vec3<f32>(2.0 * x, -2.0 * y, 0.0),
        SH_C3_0 * vec3<f32>(6.0 * x * y, 3.0 * xx - 3.0 * yy, 0.0),
        SH_C3_1 * vec3<f32>(y * z, x * z, x * y),
        SH_C3_2 * vec3<f32>(-2.0 * x * y, 4.0 * zz - xx - 3.0 * yy, 8.0 * y * z),
        SH_C3_3 * vec3<f32>(-6.0 * x * z, -6.0 * y * z, 6.0 * zz - 3.0 * xx - 3.0 * yy),
        SH_C3_4 * vec3<f32>(4.0 * zz - 3.0 * xx - yy, -2.0 * x * y, 8.0 * x * z),
        SH_C3_5 * vec3<f32>(2.0 * x * z, -2.0 * y * z, xx - yy),
        SH_C3_6 * vec3<f32>(3.0 * xx - 3.0 * yy, -6.0 * x * y, 0.0),
    );
}

// Camera centre C = −Rᵀ·t.
fn camera_centre(u: RenderUniforms) -> vec3<f32> {
    return -(transpose(camera_rotation(u)) * u.translation);
}

// The pixels of quad `g` (0..side²/4) of tile `tile_xy` of side `side`: column g mod side, rows
// 4·(g / side) to 4·(g / side) + 3. The forward and backward rasterizers both take their pixels from
// here, so they walk the same ones.
struct TileQuad {
    px: u32,
    cx: f32,
    pys: vec4<u32>,
    cys: vec4<f32>,
    inside: vec4<bool>,
}

fn tile_quad(tile_xy: vec2<u32>, g: u32, side: u32, width: u32, height: u32) -> TileQuad {
    let px = tile_xy.x * side + g % side;
    let pys = vec4<u32>(tile_xy.y * side + 4u * (g / side)) + vec4<u32>(0u, 1u, 2u, 3u);
    let inside = vec4<bool>(px < width) & (pys < vec4<u32>(height));
    return TileQuad(px, f32(px) + 0.5, pys, vec4<f32>(pys) + 0.5, inside);
}

// A splat as both rasterizers read it: (x, y, opacity, gate) where gate is the σ below which α can
// reach 1/255 (with slack: only a gate, the exact test follows); (conic a, b, c, A − B²/C), so that
// ½·dx²·(A − B²/C) is the least σ over a pixel column at offset dx; (r, g, b, depth).
struct StagedSplat {
    xyo: vec4<f32>,
    conic: vec4<f32>,
    cz: vec4<f32>,
}

fn stage_splat(s: Splat) -> StagedSplat {
    return StagedSplat(
        vec4<f32>(s.x, s.y, s.opacity, log(255.0 * s.opacity) + 1e-3),
        vec4<f32>(s.conic_a, s.conic_b, s.conic_c, s.conic_a - s.conic_b * s.conic_b / s.conic_c),
        vec4<f32>(s.r, s.g, s.b, s.z),
    );
}

// A staged splat no pixel can see (its gate is below every σ).
fn no_splat() -> StagedSplat {
    return StagedSplat(vec4<f32>(0.0, 0.0, 0.0, -1.0), vec4<f32>(1.0, 0.0, 1.0, 1.0), vec4<f32>(0.0));
}
