// Adam (PyTorch's formulation, bias-corrected) over one flat f32 parameter group.
// Element i of a row of `stride` values uses lr_head when (i mod stride) < head, else lr_tail: this is how
// the SH group gives the DC coefficients (the first 3 values of a row) their own learning rate.

struct AdamUniforms {
    count: u32,
    stride: u32,
    head: u32,
    _pad0: u32,
    lr_head: f32,
    lr_tail: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bias_correction1: f32,
    bias_correction2_sqrt: f32,
    _pad1: f32,
}

@group(0) @binding(0) var<uniform> u: AdamUniforms;
@group(0) @binding(1) var<storage, read_write> param: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> exp_avg: array<f32>;
@group(0) @binding(4) var<storage, read_write> exp_avg_sq: array<f32>;

const WG_SIZE: u32 = 256u;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * (nwg.x * WG_SIZE);
    if i >= u.count {
        return;
    }
    let g = grad[i];
    let m = u.beta1 * exp_avg[i] + (1.0 - u.beta1) * g;
    let v = u.beta2 * exp_avg_sq[i] + (1.0 - u.beta2) * g * g;
    exp_avg[i] = m;
    exp_avg_sq[i] = v;
    var lr = u.lr_tail;
    if i % u.stride < u.head {
        lr = u.lr_head;
    }
    let step_size = lr / u.bias_correction1;
    let denom = sqrt(v) / u.bias_correction2_sqrt + u.eps;
    param[i] = param[i] - step_size * m / denom;
}
