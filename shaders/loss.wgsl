// The training loss L = (1 − λ)·mean|x − y| + λ·(1 − mean SSIM(x, y)) and its exact gradient ∂L/∂x
// (driver and the maths: src/train/loss.rs). x: the rendered RGBA [H][W] (alpha ignored), y: the target
// RGB [H][W][3]. SSIM per channel with the separable 11-tap Gaussian window, zero-padded 'same'.
// Five passes, one invocation per pixel, each kernel at most 8 storage buffers:
//   1. blur_rows_stats: horizontal blur of x, y, x², y², xy;
//   2. ssim_terms: vertical blur, then the SSIM map s and its partials ∂s/∂μx, ∂s/∂E[x²], ∂s/∂E[xy];
//   3. blur_rows_partials: horizontal blur of the three partials (the window's adjoint is itself);
//   4. gradient: vertical blur, then ∂L/∂x = (1 − λ)·sign(x − y)/N − λ/N·(Gᵀ∂μ + 2x·Gᵀ∂xx + y·Gᵀ∂xy);
//   5. finish: sums the per-workgroup partial sums into the loss.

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
@group(0) @binding(6) var<storage, read_write> s1_xy: array<vec4<f32>>;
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
    var bxy = vec3<f32>(0.0);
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
            bxy += g * x * y;
        }
    }
    s1_x[p] = vec4<f32>(bx, 0.0);
    s1_y[p] = vec4<f32>(by, 0.0);
    s1_xx[p] = vec4<f32>(bxx, 0.0);
    s1_yy[p] = vec4<f32>(byy, 0.0);
    s1_xy[p] = vec4<f32>(bxy, 0.0);
}

// ---- 2. vertical blur, SSIM map and its partials ----
@group(0) @binding(0) var<storage, read> s2_x: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s2_y: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s2_xx: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> s2_yy: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> s2_xy: array<vec4<f32>>;
// .xyz: ∂s/∂μx per channel; .w: Σ over channels of s (reduced in pass 3).
@group(0) @binding(5) var<storage, read_write> s2_d_mean: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> s2_d_xx: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> s2_d_xy: array<vec4<f32>>;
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
    var exy = vec3<f32>(0.0);
    for (var k = -RADIUS; k <= RADIUS; k++) {
        let r = row + k;
        if r >= 0 && r < h {
            let q = u32(i32(p) + k * i32(params.width));
            let g = tap(k);
            mx += g * s2_x[q].xyz;
            my += g * s2_y[q].xyz;
            exx += g * s2_xx[q].xyz;
            eyy += g * s2_yy[q].xyz;
            exy += g * s2_xy[q].xyz;
        }
    }
    let var_x = exx - mx * mx;
    let var_y = eyy - my * my;
    let cov = exy - mx * my;
    let n1 = 2.0 * mx * my + C1;
    let n2 = 2.0 * cov + C2;
    let d1 = mx * mx + my * my + C1;
    let d2 = var_x + var_y + C2;
    let inv_d = 1.0 / (d1 * d2);
    let s = n1 * n2 * inv_d;
    let d_mean = (2.0 * my * (n2 - n1) - 2.0 * mx * s * (d2 - d1)) * inv_d;
    let d_xx = -s / d2;
    let d_xy = 2.0 * n1 * inv_d;
    s2_d_mean[p] = vec4<f32>(d_mean, s.x + s.y + s.z);
    s2_d_xx[p] = vec4<f32>(d_xx, 0.0);
    s2_d_xy[p] = vec4<f32>(d_xy, 0.0);
}

// ---- 3. horizontal blur of the partials (and the SSIM sum per workgroup) ----
@group(0) @binding(0) var<storage, read> s3_d_mean: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s3_d_xx: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s3_d_xy: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> s3_h_mean: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> s3_h_xx: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> s3_h_xy: array<vec4<f32>>;
// [0, num_groups): SSIM sums of pass 3; [num_groups, 2·num_groups): L1 and squared-error sums of pass 4.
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
    var ssim_sum = 0.0;
    if p < params.width * params.height {
        let w = i32(params.width);
        let col = i32(p % params.width);
        let row_start = p - u32(col);
        var a = vec3<f32>(0.0);
        var b = vec3<f32>(0.0);
        var c = vec3<f32>(0.0);
        for (var k = -RADIUS; k <= RADIUS; k++) {
            let cc = col + k;
            if cc >= 0 && cc < w {
                let q = row_start + u32(cc);
                let g = tap(k);
                a += g * s3_d_mean[q].xyz;
                b += g * s3_d_xx[q].xyz;
                c += g * s3_d_xy[q].xyz;
            }
        }
        s3_h_mean[p] = vec4<f32>(a, 0.0);
        s3_h_xx[p] = vec4<f32>(b, 0.0);
        s3_h_xy[p] = vec4<f32>(c, 0.0);
        ssim_sum = s3_d_mean[p].w;
    }
    let total = workgroup_sum(t, vec4<f32>(ssim_sum, 0.0, 0.0, 0.0));
    if t == 0u {
        s3_partials[group] = total;
    }
}

// ---- 4. vertical blur and the gradient ----
@group(0) @binding(0) var<storage, read> s4_h_mean: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s4_h_xx: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s4_h_xy: array<vec4<f32>>;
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
        var b = vec3<f32>(0.0);
        var c = vec3<f32>(0.0);
        for (var k = -RADIUS; k <= RADIUS; k++) {
            let r = row + k;
            if r >= 0 && r < h {
                let q = u32(i32(p) + k * i32(params.width));
                let g = tap(k);
                a += g * s4_h_mean[q].xyz;
                b += g * s4_h_xx[q].xyz;
                c += g * s4_h_xy[q].xyz;
            }
        }
        let x = s4_rendered[p].xyz;
        let y = vec3<f32>(s4_target[3u * p], s4_target[3u * p + 1u], s4_target[3u * p + 2u]);
        let diff = x - y;
        let d_ssim = a + 2.0 * x * b + y * c;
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
        let ssim = total.x * params.inv_count;
        let l1 = total.y * params.inv_count;
        s5_loss[0] = (1.0 - params.ssim_weight) * l1 + params.ssim_weight * (1.0 - ssim);
        if arrayLength(&s5_loss) >= 4u {
            s5_loss[1] = l1;
            s5_loss[2] = ssim;
            s5_loss[3] = total.z * params.inv_count;
        }
    }
}
