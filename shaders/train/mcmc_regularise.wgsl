// Gradients of 3DGS-MCMC's regularisers, added to the rasterizer's gradients:
// opacity_weight·mean σ(raw_opacity) over n Gaussians and scale_weight·mean exp(log_scale) over the 3n
// scale values. opacity_coeff = opacity_weight / n, scale_coeff = scale_weight / (3n).

struct RegulariseUniforms {
    count: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    opacity_coeff: f32,
    scale_coeff: f32,
    _pad3: f32,
    _pad4: f32,
}

@group(0) @binding(0) var<storage, read> u: RegulariseUniforms;
@group(0) @binding(1) var<storage, read> raw_opacities: array<f32>;
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad_raw_opacities: array<f32>;
@group(0) @binding(4) var<storage, read_write> grad_log_scales: array<f32>;

const WG_SIZE: u32 = 256u;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * (nwg.x * WG_SIZE);
    if i >= u.count {
        return;
    }
    let o = 1.0 / (1.0 + exp(-raw_opacities[i]));
    grad_raw_opacities[i] += u.opacity_coeff * o * (1.0 - o);
    for (var c = 0u; c < 3u; c++) {
        grad_log_scales[3u * i + c] += u.scale_coeff * exp(log_scales[3u * i + c]);
    }
}
