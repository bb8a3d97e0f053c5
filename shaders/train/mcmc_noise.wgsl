// 3DGS-MCMC position noise, every step after the optimiser step:
// μ ← μ + Σ·(ε·σ(−k·(o − t))·scale), Σ = R·S·Sᵀ·Rᵀ the full world covariance, ε ~ N(0, I) from a PCG hash
// of (seed, index) and Box–Muller, scale = noise_lr × the current position learning rate.

struct NoiseUniforms {
    count: u32,
    seed: u32,
    _pad0: u32,
    _pad1: u32,
    scale: f32,
    gate_k: f32,
    gate_t: f32,
    _pad2: f32,
}

@group(0) @binding(0) var<storage, read> u: NoiseUniforms;
@group(0) @binding(1) var<storage, read_write> means: array<f32>;
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;
@group(0) @binding(3) var<storage, read> quats: array<f32>;
@group(0) @binding(4) var<storage, read> raw_opacities: array<f32>;

const WG_SIZE: u32 = 256u;
const TWO_PI: f32 = 6.283185307179586;

fn pcg(v: u32) -> u32 {
    let state = v * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

// Uniform in (0, 1]: never 0, so the logarithm of Box–Muller stays finite.
fn uniform01(h: u32) -> f32 {
    return (f32(h >> 8u) + 1.0) / 16777216.0;
}

fn standard_normals(seed: u32, index: u32) -> vec3<f32> {
    let base = pcg(seed ^ pcg(index));
    let h0 = pcg(base);
    let h1 = pcg(h0);
    let h2 = pcg(h1);
    let h3 = pcg(h2);
    let r0 = sqrt(-2.0 * log(uniform01(h0)));
    let r1 = sqrt(-2.0 * log(uniform01(h2)));
    let a0 = TWO_PI * uniform01(h1);
    let a1 = TWO_PI * uniform01(h3);
    return vec3<f32>(r0 * cos(a0), r0 * sin(a0), r1 * cos(a1));
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * (nwg.x * WG_SIZE);
    if i >= u.count {
        return;
    }
    var q = vec4<f32>(quats[4u * i], quats[4u * i + 1u], quats[4u * i + 2u], quats[4u * i + 3u]);
    let qn = dot(q, q);
    if !(qn > 1e-24) {
        return;
    }
    q = q / sqrt(qn);
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    // Columns of the rotation matrix (WGSL matrices are column-major).
    let r = mat3x3<f32>(
        vec3<f32>(1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z), 2.0 * (x * z - w * y)),
        vec3<f32>(2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)),
        vec3<f32>(2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)),
    );
    let s = exp(vec3<f32>(log_scales[3u * i], log_scales[3u * i + 1u], log_scales[3u * i + 2u]));
    let o = 1.0 / (1.0 + exp(-raw_opacities[i]));
    let gate = 1.0 / (1.0 + exp(u.gate_k * (o - u.gate_t)));
    let e = standard_normals(u.seed, i) * (gate * u.scale);
    // Σ·e = R·S²·Rᵀ·e.
    let delta = r * ((s * s) * (transpose(r) * e));
    if all(delta == delta) {
        means[3u * i] += delta.x;
        means[3u * i + 1u] += delta.y;
        means[3u * i + 2u] += delta.z;
    }
}
