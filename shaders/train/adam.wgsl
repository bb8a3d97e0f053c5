// Adam (PyTorch's formulation, bias-corrected) over one f32 parameter group, four vec4s per invocation.
// The group is `rows` rows of `row_vec4s` vec4s; only the first `active_vec4s` of each row are updated
// (SH coefficients above the active degree have zero gradient and zero moments, so Adam would leave them
// as they are). Value j of a row (0-based, j = 4·column + lane) uses lr_head when j < head, else lr_tail:
// this is how the SH group gives the DC coefficients their own learning rate. A flat group is one row.
// Buffers are bound as vec4 arrays because a software adapter pays per load, not per byte.

struct AdamUniforms {
    rows: u32,
    row_vec4s: u32,
    active_vec4s: u32,
    head: u32,
    lr_head: f32,
    lr_tail: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bias_correction1: f32,
    bias_correction2_sqrt: f32,
    _pad0: f32,
}

@group(0) @binding(0) var<storage, read> u: AdamUniforms;
@group(0) @binding(1) var<storage, read_write> param: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> grad: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> exp_avg: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> exp_avg_sq: array<vec4<f32>>;

const WG_SIZE: u32 = 256u;
// vec4s per invocation, so that the parameters in `u` are read once for all of them: a software
// adapter pays per storage read (see the header).
const PER_INVOCATION: u32 = 4u;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let p = u;
    let total = p.rows * p.active_vec4s;
    let first = (gid.x + gid.y * (nwg.x * WG_SIZE)) * PER_INVOCATION;
    if first >= total {
        return;
    }
    var row = first / p.active_vec4s;
    var column = first - row * p.active_vec4s;
    for (var e = first; e < min(first + PER_INVOCATION, total); e++) {
        let i = row * p.row_vec4s + column;
        let g = grad[i];
        let m = p.beta1 * exp_avg[i] + (1.0 - p.beta1) * g;
        let v = p.beta2 * exp_avg_sq[i] + (1.0 - p.beta2) * g * g;
        exp_avg[i] = m;
        exp_avg_sq[i] = v;
        let j = vec4<u32>(4u * column) + vec4<u32>(0u, 1u, 2u, 3u);
        let lr = select(vec4<f32>(p.lr_tail), vec4<f32>(p.lr_head), j < vec4<u32>(p.head));
        let denom = sqrt(v) / p.bias_correction2_sqrt + p.eps;
        param[i] = param[i] - (lr / p.bias_correction1) * m / denom;
        column += 1u;
        if column == p.active_vec4s {
            column = 0u;
            row += 1u;
        }
    }
}
