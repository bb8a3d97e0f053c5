// The training loss L = (1 − λ)·mean|x − y| + λ·(1 − mean SSIM(x, y)) and its exact gradient ∂L/∂x
// (driver and the maths: src/train/loss.rs). x: the rendered RGBA [H][W] (alpha ignored), y: the target
// RGB [H][W][3]. SSIM per channel with the separable 11-tap Gaussian window, zero-padded 'same'.
// Five passes, one invocation per pixel, each kernel at most 8 storage buffers:
//   1. blur_rows_stats: horizontal blur of x, y, x², y², (x − y)²;
//   2. ssim_terms: vertical blur, then 1 − s and the partials A = ∂s/∂μx, B = ∂s/∂E[x²], C = ∂s/∂E[xy],
//      written as A, E = 2B + C and C;
//   3. blur_rows_partials: horizontal blur of A, E, C (the window's adjoint is itself);
//   4. gradient: vertical blur, then ∂SSIM/∂x = (G∗A + 2x·G∗B + y·G∗C)/N = (G∗A + x·G∗E + (y − x)·G∗C)/N;
//   5. finish: sums the per-workgroup partial sums into the loss.
// Conditioning in f32: near convergence (x ≈ y) A, B and C are each of order 1/C2 while the gradient is
// tiny, so the terms are rewritten through δ1 = (μx − μy)² = d1 − n1 and δ2 = σ²(x − y) = d2 − n2, the
// latter from the blurred (x − y)² rather than from a difference of large moments. Then A, E and 1 − s
// are products of small quantities and nothing large cancels.

const WG: u32 = 256u;
const RADIUS: i32 = 5;
const C1: f32 = 0.0001;
const C2: f32 = 0.0009;

struct LossParams {
    width: u32,
    height: u32,
    num_groups: u32,
    ssim_weight: f32,
    // 1 / (3·W·H)
    inv_count: f32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
}

// `WINDOW: array<f32, 11>`, the normalised 1-D Gaussian (σ 1.5) for taps −5..5, is prepended by the
// driver from the same f64 values its CPU reference uses.
fn tap(k: i32) -> f32 {
    return WINDOW[k + RADIUS];
}

fn pixel_index(wid: vec3<u32>, nwg: vec3<u32>, t: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + t;
}

// Workgroup sum of a vec4 in shared memory (call from uniform control flow).
var<workgroup> reduce_values: array<vec4<f32>, 256>;

fn workgroup_sum(t: u32, value: vec4<f32>) -> vec4<f32> {
    reduce_values[t] = value;
    workgroupBarrier();
    for (var stride = WG / 2u; stride > 0u; stride /= 2u) {
        if t < stride {
            reduce_values[t] += reduce_values[t + stride];
        }
        workgroupBarrier();
    }
    let total = reduce_values[0];
    workgroupBarrier();
    return total;
}

// ---- 1. horizontal blur of the statistics ----
@group(0) @binding(0) var<storage, read> s1_rendered: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s1_target: array<f32>;
@group(0) @binding(2) var<storage, read_write> s1_x: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> s1_y: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> s1_xx: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> s1_yy: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> s1_dd: array<vec4<f32>>;
@group(0) @binding(7) var<uniform> s1_params: LossParams;

fn target_rgb(p: u32) -> vec3<f32> {
    return vec3<f32>(s1_target[3u * p], s1_target[3u * p + 1u], s1_target[3u * p + 2u]);
}

@compute @workgroup_size(256)
fn blur_rows_stats(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s1_params;
    let p = pixel_index(wid, nwg, t);
    if p >= params.width * params.height {
        return;
    }
    let w = i32(params.width);
    let col = i32(p % params.width);
    let row_start = p - u32(col);
    var bx = vec3<f32>(0.0);
    var by = vec3<f32>(0.0);
    var bxx = vec3<f32>(0.0);
    var byy = vec3<f32>(0.0);
    var bdd = vec3<f32>(0.0);
    for (var k = -RADIUS; k <= RADIUS; k++) {
        let c = col + k;
        if c >= 0 && c < w {
            let q = row_start + u32(c);
            let g = tap(k);
            let x = s1_rendered[q].xyz;
            let y = target_rgb(q);
            bx += g * x;
            by += g * y;
            bxx += g * x * x;
            byy += g * y * y;
            let d = x - y;
            bdd += g * d * d;
        }
    }
    s1_x[p] = vec4<f32>(bx, 0.0);
    s1_y[p] = vec4<f32>(by, 0.0);
    s1_xx[p] = vec4<f32>(bxx, 0.0);
    s1_yy[p] = vec4<f32>(byy, 0.0);
    s1_dd[p] = vec4<f32>(bdd, 0.0);
}

// ---- 2. vertical blur, SSIM map and its partials ----
@group(0) @binding(0) var<storage, read> s2_x: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s2_y: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s2_xx: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> s2_yy: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> s2_dd: array<vec4<f32>>;
// .xyz: A per channel; .w: Σ over channels of 1 − s (reduced in pass 3).
@group(0) @binding(5) var<storage, read_write> s2_a: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> s2_e: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> s2_c: array<vec4<f32>>;
@group(0) @binding(8) var<uniform> s2_params: LossParams;

@compute @workgroup_size(256)
fn ssim_terms(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s2_params;
    let p = pixel_index(wid, nwg, t);
    if p >= params.width * params.height {
        return;
    }
    let h = i32(params.height);
    let row = i32(p / params.width);
    var mx = vec3<f32>(0.0);
    var my = vec3<f32>(0.0);
    var exx = vec3<f32>(0.0);
    var eyy = vec3<f32>(0.0);
    var edd = vec3<f32>(0.0);
    for (var k = -RADIUS; k <= RADIUS; k++) {
        let r = row + k;
        if r >= 0 && r < h {
            let q = u32(i32(p) + k * i32(params.width));
            let g = tap(k);
            mx += g * s2_x[q].xyz;
            my += g * s2_y[q].xyz;
            exx += g * s2_xx[q].xyz;
            eyy += g * s2_yy[q].xyz;
            edd += g * s2_dd[q].xyz;
        }
    }
    let mean_diff = mx - my;
    let delta1 = mean_diff * mean_diff;
    let delta2 = max(edd - delta1, vec3<f32>(0.0));
    let d1 = mx * mx + my * my + C1;
    let d2 = max(exx - mx * mx + eyy - my * my, vec3<f32>(0.0)) + C2;
    let n1 = d1 - delta1;
    let inv_d = 1.0 / (d1 * d2);
    // 1 − s = (d1·d2 − n1·n2)/(d1·d2) with n2 = d2 − δ2.
    let one_minus_s = (delta1 * d2 + delta2 * n1) * inv_d;
    // A = 2(μy(n2 − n1) − μx·s·(d2 − d1))/(d1·d2), regrouped by n2 − n1 = (d2 − d1) − δ2 + δ1.
    let a = 2.0 * ((d2 - d1) * (-mean_diff + mx * one_minus_s) + my * (delta1 - delta2)) * inv_d;
    let c = 2.0 * n1 * inv_d;
    // E = 2B + C with B = −s/d2: 2·n1·δ2/(d1·d2²).
    let e = c * delta2 / d2;
    s2_a[p] = vec4<f32>(a, one_minus_s.x + one_minus_s.y + one_minus_s.z);
    s2_e[p] = vec4<f32>(e, 0.0);
    s2_c[p] = vec4<f32>(c, 0.0);
}

// ---- 3. horizontal blur of the partials (and the SSIM sum per workgroup) ----
@group(0) @binding(0) var<storage, read> s3_a: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s3_e: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s3_c: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> s3_h_a: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> s3_h_e: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> s3_h_c: array<vec4<f32>>;
// [0, num_groups): Σ(1 − s) of pass 3; [num_groups, 2·num_groups): L1 and squared-error sums of pass 4.
@group(0) @binding(6) var<storage, read_write> s3_partials: array<vec4<f32>>;
@group(0) @binding(7) var<uniform> s3_params: LossParams;

@compute @workgroup_size(256)
fn blur_rows_partials(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s3_params;
    let group = wid.x + wid.y * nwg.x;
    // Surplus workgroups of a 2-D dispatch return as a whole, so the barriers stay in uniform flow.
    if group >= params.num_groups {
        return;
    }
    let p = group * WG + t;
    var dssim_sum = 0.0;
    if p < params.width * params.height {
        let w = i32(params.width);
        let col = i32(p % params.width);
        let row_start = p - u32(col);
        var a = vec3<f32>(0.0);
        var e = vec3<f32>(0.0);
        var c = vec3<f32>(0.0);
        for (var k = -RADIUS; k <= RADIUS; k++) {
            let cc = col + k;
            if cc >= 0 && cc < w {
                let q = row_start + u32(cc);
                let g = tap(k);
                a += g * s3_a[q].xyz;
                e += g * s3_e[q].xyz;
                c += g * s3_c[q].xyz;
            }
        }
        s3_h_a[p] = vec4<f32>(a, 0.0);
        s3_h_e[p] = vec4<f32>(e, 0.0);
        s3_h_c[p] = vec4<f32>(c, 0.0);
        dssim_sum = s3_a[p].w;
    }
    let total = workgroup_sum(t, vec4<f32>(dssim_sum, 0.0, 0.0, 0.0));
    if t == 0u {
        s3_partials[group] = total;
    }
}

// ---- 4. vertical blur and the gradient ----
@group(0) @binding(0) var<storage, read> s4_h_a: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s4_h_e: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s4_h_c: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> s4_rendered: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> s4_target: array<f32>;
@group(0) @binding(5) var<storage, read_write> s4_v_rendered: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> s4_partials: array<vec4<f32>>;
@group(0) @binding(7) var<uniform> s4_params: LossParams;

@compute @workgroup_size(256)
fn gradient(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s4_params;
    let group = wid.x + wid.y * nwg.x;
    if group >= params.num_groups {
        return;
    }
    let p = group * WG + t;
    var sums = vec4<f32>(0.0);
    if p < params.width * params.height {
        let h = i32(params.height);
        let row = i32(p / params.width);
        var a = vec3<f32>(0.0);
        var e = vec3<f32>(0.0);
        var c = vec3<f32>(0.0);
        for (var k = -RADIUS; k <= RADIUS; k++) {
            let r = row + k;
            if r >= 0 && r < h {
                let q = u32(i32(p) + k * i32(params.width));
                let g = tap(k);
                a += g * s4_h_a[q].xyz;
                e += g * s4_h_e[q].xyz;
                c += g * s4_h_c[q].xyz;
            }
        }
        let x = s4_rendered[p].xyz;
        let y = vec3<f32>(s4_target[3u * p], s4_target[3u * p + 1u], s4_target[3u * p + 2u]);
        let diff = x - y;
        let d_ssim = a + x * e - diff * c;
        let grad = ((1.0 - params.ssim_weight) * sign(diff) - params.ssim_weight * d_ssim) * params.inv_count;
        s4_v_rendered[p] = vec4<f32>(grad, 0.0);
        let abs_diff = abs(diff);
        sums = vec4<f32>(abs_diff.x + abs_diff.y + abs_diff.z, dot(diff, diff), 0.0, 0.0);
    }
    let total = workgroup_sum(t, sums);
    if t == 0u {
        s4_partials[params.num_groups + group] = total;
    }
}

// ---- 5. the scalar loss ----
@group(0) @binding(0) var<storage, read> s5_partials: array<vec4<f32>>;
// [0]: the loss; when the buffer holds 4 values also [1]: mean L1, [2]: mean SSIM, [3]: mean squared error.
@group(0) @binding(1) var<storage, read_write> s5_loss: array<f32>;
@group(0) @binding(2) var<uniform> s5_params: LossParams;

@compute @workgroup_size(256)
fn finish(@builtin(local_invocation_index) t: u32) {
    let params = s5_params;
    var sums = vec4<f32>(0.0);
    for (var i = t; i < params.num_groups; i += WG) {
        sums += vec4<f32>(s5_partials[i].x, s5_partials[params.num_groups + i].xy, 0.0);
    }
    let total = workgroup_sum(t, sums);
    if t == 0u {
        let dssim = total.x * params.inv_count;
        let l1 = total.y * params.inv_count;
        s5_loss[0] = (1.0 - params.ssim_weight) * l1 + params.ssim_weight * dssim;
        if arrayLength(&s5_loss) >= 4u {
            s5_loss[1] = l1;
            s5_loss[2] = 1.0 - dssim;
            s5_loss[3] = total.z * params.inv_count;
        }
    }
}
