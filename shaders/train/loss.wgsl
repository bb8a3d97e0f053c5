// The training loss L = (1 − λ)·mean|x − y| + λ·(1 − mean SSIM(x, y)) and its exact gradient ∂L/∂x
// (driver and the maths: src/train/loss.rs). x: the rendered RGBA [H][W] (alpha ignored), y: the target
// RGB [H][W][3], both zero where a mask does not count the pixel. SSIM per channel with the separable
// 11-tap Gaussian window, zero-padded 'same'.
// Five passes, each kernel at most 8 storage buffers besides its parameters:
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
//
// Speed: every blur pass walks a segment of SEGMENT pixels along its row or column with the 11 taps in
// registers (a sliding window), so each input value is loaded about once instead of 11 times; on a CPU
// adapter (lavapipe) memory accesses, not arithmetic, are what costs.

const WG: u32 = 64u;
const SEGMENT: i32 = 32;
const RADIUS: i32 = 5;
const C1: f32 = 0.0001;
const C2: f32 = 0.0009;

struct LossParams {
    width: u32,
    height: u32,
    // Workgroups of the horizontal passes (H·ceil(W/SEGMENT) invocations) and the vertical ones.
    groups_rows: u32,
    groups_columns: u32,
    ssim_weight: f32,
    // 1 / (3·W·H)
    inv_count: f32,
    // 1: the mask buffer holds one bit per pixel (row-major, bit p % 32 of word p / 32), and x and y are
    // zero where it is 0; 0: every pixel counts.
    masked: u32,
    _pad1: u32,
}

// 1 where pixel `p` counts, else 0.
fn mask_weight(mask: u32, p: u32) -> f32 {
    return f32((mask >> (p & 31u)) & 1u);
}

// `WINDOW: array<f32, 11>`, the normalised 1-D Gaussian (σ 1.5) for taps −5..5, is prepended by the
// driver from the same f64 values its CPU reference uses.
alias Taps = array<vec3<f32>, 11>;

fn slide(w: ptr<function, Taps>, v: vec3<f32>) {
    (*w)[0] = (*w)[1];
    (*w)[1] = (*w)[2];
    (*w)[2] = (*w)[3];
    (*w)[3] = (*w)[4];
    (*w)[4] = (*w)[5];
    (*w)[5] = (*w)[6];
    (*w)[6] = (*w)[7];
    (*w)[7] = (*w)[8];
    (*w)[8] = (*w)[9];
    (*w)[9] = (*w)[10];
    (*w)[10] = v;
}

fn blur(w: ptr<function, Taps>) -> vec3<f32> {
    return WINDOW[0] * (*w)[0] + WINDOW[1] * (*w)[1] + WINDOW[2] * (*w)[2] + WINDOW[3] * (*w)[3]
        + WINDOW[4] * (*w)[4] + WINDOW[5] * (*w)[5] + WINDOW[6] * (*w)[6] + WINDOW[7] * (*w)[7]
        + WINDOW[8] * (*w)[8] + WINDOW[9] * (*w)[9] + WINDOW[10] * (*w)[10];
}

fn blur_product(a: ptr<function, Taps>, b: ptr<function, Taps>) -> vec3<f32> {
    var sum = vec3<f32>(0.0);
    sum += WINDOW[0] * (*a)[0] * (*b)[0];
    sum += WINDOW[1] * (*a)[1] * (*b)[1];
    sum += WINDOW[2] * (*a)[2] * (*b)[2];
    sum += WINDOW[3] * (*a)[3] * (*b)[3];
    sum += WINDOW[4] * (*a)[4] * (*b)[4];
    sum += WINDOW[5] * (*a)[5] * (*b)[5];
    sum += WINDOW[6] * (*a)[6] * (*b)[6];
    sum += WINDOW[7] * (*a)[7] * (*b)[7];
    sum += WINDOW[8] * (*a)[8] * (*b)[8];
    sum += WINDOW[9] * (*a)[9] * (*b)[9];
    sum += WINDOW[10] * (*a)[10] * (*b)[10];
    return sum;
}

fn blur_difference_squared(a: ptr<function, Taps>, b: ptr<function, Taps>) -> vec3<f32> {
    var sum = vec3<f32>(0.0);
    let d0 = (*a)[0] - (*b)[0];
    sum += WINDOW[0] * d0 * d0;
    let d1 = (*a)[1] - (*b)[1];
    sum += WINDOW[1] * d1 * d1;
    let d2 = (*a)[2] - (*b)[2];
    sum += WINDOW[2] * d2 * d2;
    let d3 = (*a)[3] - (*b)[3];
    sum += WINDOW[3] * d3 * d3;
    let d4 = (*a)[4] - (*b)[4];
    sum += WINDOW[4] * d4 * d4;
    let d5 = (*a)[5] - (*b)[5];
    sum += WINDOW[5] * d5 * d5;
    let d6 = (*a)[6] - (*b)[6];
    sum += WINDOW[6] * d6 * d6;
    let d7 = (*a)[7] - (*b)[7];
    sum += WINDOW[7] * d7 * d7;
    let d8 = (*a)[8] - (*b)[8];
    sum += WINDOW[8] * d8 * d8;
    let d9 = (*a)[9] - (*b)[9];
    sum += WINDOW[9] * d9 * d9;
    let d10 = (*a)[10] - (*b)[10];
    sum += WINDOW[10] * d10 * d10;
    return sum;
}

// One segment of one line: `line` is the row (horizontal passes) or the column (vertical passes).
struct Segment {
    valid: bool,
    line: i32,
    start: i32,
    // Pixels along the line.
    length: i32,
}

fn segment_of(invocation: u32, lines: u32, length: u32) -> Segment {
    let segments = (length + u32(SEGMENT) - 1u) / u32(SEGMENT);
    let valid = invocation < lines * segments;
    return Segment(valid, i32(invocation % lines), i32(invocation / lines) * SEGMENT, i32(length));
}

fn invocation_index(wid: vec3<u32>, nwg: vec3<u32>, t: u32) -> u32 {
    return (wid.x + wid.y * nwg.x) * WG + t;
}

// Workgroup sum of a vec4 in shared memory (call from uniform control flow).
var<workgroup> reduce_values: array<vec4<f32>, 64>;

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
@group(0) @binding(2) var<storage, read> s1_mask: array<u32>;
@group(0) @binding(3) var<storage, read_write> s1_x: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> s1_y: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> s1_xx: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read_write> s1_yy: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> s1_dd: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> s1_params: LossParams;

@compute @workgroup_size(64)
fn blur_rows_stats(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s1_params;
    let seg = segment_of(invocation_index(wid, nwg, t), params.height, params.width);
    if !seg.valid {
        return;
    }
    let row_start = seg.line * seg.length;
    var wx: Taps;
    var wy: Taps;
    let end = min(seg.start + SEGMENT, seg.length) + RADIUS;
    for (var i = seg.start - RADIUS; i < end; i++) {
        var x = vec3<f32>(0.0);
        var y = vec3<f32>(0.0);
        if i >= 0 && i < seg.length {
            let q = u32(row_start + i);
            x = s1_rendered[q].xyz;
            y = vec3<f32>(s1_target[3u * q], s1_target[3u * q + 1u], s1_target[3u * q + 2u]);
            if params.masked != 0u {
                let m = mask_weight(s1_mask[q / 32u], q);
                x *= m;
                y *= m;
            }
        }
        slide(&wx, x);
        slide(&wy, y);
        let o = i - RADIUS;
        if o >= seg.start {
            let p = u32(row_start + o);
            s1_x[p] = vec4<f32>(blur(&wx), 0.0);
            s1_y[p] = vec4<f32>(blur(&wy), 0.0);
            s1_xx[p] = vec4<f32>(blur_product(&wx, &wx), 0.0);
            s1_yy[p] = vec4<f32>(blur_product(&wy, &wy), 0.0);
            s1_dd[p] = vec4<f32>(blur_difference_squared(&wx, &wy), 0.0);
        }
    }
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
@group(0) @binding(8) var<storage, read> s2_params: LossParams;

@compute @workgroup_size(64)
fn ssim_terms(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s2_params;
    let seg = segment_of(invocation_index(wid, nwg, t), params.width, params.height);
    if !seg.valid {
        return;
    }
    let w = i32(params.width);
    var wmx: Taps;
    var wmy: Taps;
    var wxx: Taps;
    var wyy: Taps;
    var wdd: Taps;
    let end = min(seg.start + SEGMENT, seg.length) + RADIUS;
    for (var i = seg.start - RADIUS; i < end; i++) {
        var vx = vec3<f32>(0.0);
        var vy = vec3<f32>(0.0);
        var vxx = vec3<f32>(0.0);
        var vyy = vec3<f32>(0.0);
        var vdd = vec3<f32>(0.0);
        if i >= 0 && i < seg.length {
            let q = u32(i * w + seg.line);
            vx = s2_x[q].xyz;
            vy = s2_y[q].xyz;
            vxx = s2_xx[q].xyz;
            vyy = s2_yy[q].xyz;
            vdd = s2_dd[q].xyz;
        }
        slide(&wmx, vx);
        slide(&wmy, vy);
        slide(&wxx, vxx);
        slide(&wyy, vyy);
        slide(&wdd, vdd);
        let o = i - RADIUS;
        if o < seg.start {
            continue;
        }
        let p = u32(o * w + seg.line);
        let mx = blur(&wmx);
        let my = blur(&wmy);
        let exx = blur(&wxx);
        let eyy = blur(&wyy);
        let edd = blur(&wdd);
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
}

// ---- 3. horizontal blur of the partials (and the 1 − s sum per workgroup) ----
@group(0) @binding(0) var<storage, read> s3_a: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> s3_e: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> s3_c: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> s3_h_a: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> s3_h_e: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> s3_h_c: array<vec4<f32>>;
// [0, groups_rows): Σ(1 − s) of pass 3; then groups_columns L1 and squared-error sums of pass 4.
@group(0) @binding(6) var<storage, read_write> s3_partials: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> s3_params: LossParams;

@compute @workgroup_size(64)
fn blur_rows_partials(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s3_params;
    let group = wid.x + wid.y * nwg.x;
    // Surplus workgroups of a 2-D dispatch return as a whole, so the barriers stay in uniform flow.
    if group >= params.groups_rows {
        return;
    }
    let seg = segment_of(group * WG + t, params.height, params.width);
    var dssim_sum = 0.0;
    if seg.valid {
        let row_start = seg.line * seg.length;
        var wa: Taps;
        var we: Taps;
        var wc: Taps;
        let end = min(seg.start + SEGMENT, seg.length) + RADIUS;
        for (var i = seg.start - RADIUS; i < end; i++) {
            var va = vec3<f32>(0.0);
            var ve = vec3<f32>(0.0);
            var vc = vec3<f32>(0.0);
            if i >= 0 && i < seg.length {
                let q = u32(row_start + i);
                let a = s3_a[q];
                va = a.xyz;
                ve = s3_e[q].xyz;
                vc = s3_c[q].xyz;
                if i >= seg.start && i < seg.start + SEGMENT {
                    dssim_sum += a.w;
                }
            }
            slide(&wa, va);
            slide(&we, ve);
            slide(&wc, vc);
            let o = i - RADIUS;
            if o >= seg.start {
                let p = u32(row_start + o);
                s3_h_a[p] = vec4<f32>(blur(&wa), 0.0);
                s3_h_e[p] = vec4<f32>(blur(&we), 0.0);
                s3_h_c[p] = vec4<f32>(blur(&wc), 0.0);
            }
        }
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
@group(0) @binding(5) var<storage, read> s4_mask: array<u32>;
@group(0) @binding(6) var<storage, read_write> s4_v_rendered: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> s4_partials: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read> s4_params: LossParams;

@compute @workgroup_size(64)
fn gradient(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = s4_params;
    let group = wid.x + wid.y * nwg.x;
    if group >= params.groups_columns {
        return;
    }
    let seg = segment_of(group * WG + t, params.width, params.height);
    var sums = vec4<f32>(0.0);
    if seg.valid {
        let w = i32(params.width);
        var wa: Taps;
        var we: Taps;
        var wc: Taps;
        let end = min(seg.start + SEGMENT, seg.length) + RADIUS;
        for (var i = seg.start - RADIUS; i < end; i++) {
            var va = vec3<f32>(0.0);
            var ve = vec3<f32>(0.0);
            var vc = vec3<f32>(0.0);
            if i >= 0 && i < seg.length {
                let q = u32(i * w + seg.line);
                va = s4_h_a[q].xyz;
                ve = s4_h_e[q].xyz;
                vc = s4_h_c[q].xyz;
            }
            slide(&wa, va);
            slide(&we, ve);
            slide(&wc, vc);
            let o = i - RADIUS;
            if o >= seg.start {
                let p = u32(o * w + seg.line);
                var m = 1.0;
                if params.masked != 0u {
                    m = mask_weight(s4_mask[p / 32u], p);
                }
                let x = m * s4_rendered[p].xyz;
                let y = m * vec3<f32>(s4_target[3u * p], s4_target[3u * p + 1u], s4_target[3u * p + 2u]);
                let diff = x - y;
                let d_ssim = blur(&wa) + x * blur(&we) - diff * blur(&wc);
                let grad = m * ((1.0 - params.ssim_weight) * sign(diff) - params.ssim_weight * d_ssim)
                    * params.inv_count;
                s4_v_rendered[p] = vec4<f32>(grad, 0.0);
                let abs_diff = abs(diff);
                sums += vec4<f32>(0.0, abs_diff.x + abs_diff.y + abs_diff.z, dot(diff, diff), 0.0);
            }
        }
    }
    let total = workgroup_sum(t, sums);
    if t == 0u {
        s4_partials[params.groups_rows + group] = total;
    }
}

// ---- 5. the scalar loss ----
@group(0) @binding(0) var<storage, read> s5_partials: array<vec4<f32>>;
// [0]: the loss; when the buffer holds 4 values also [1]: mean L1, [2]: mean SSIM, [3]: mean squared error.
@group(0) @binding(1) var<storage, read_write> s5_loss: array<f32>;
@group(0) @binding(2) var<storage, read> s5_params: LossParams;

@compute @workgroup_size(64)
fn finish(@builtin(local_invocation_index) t: u32) {
    let params = s5_params;
    var sums = vec4<f32>(0.0);
    for (var i = t; i < params.groups_rows + params.groups_columns; i += WG) {
        sums += s5_partials[i];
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
