// SH coefficient access shared by the project kernels (composed in src/render/rasterizer/kernels.rs;
// prepended after `project_common.wgsl` to kernels that bind `sh`). Constant indices only, so the arrays
// stay in registers on CPU adapters.

fn sh_coeff(g: u32, k: u32) -> vec3<f32> {
    let i = 3u * (u.stored_sh_coeffs * g + k);
    return vec3<f32>(sh[i], sh[i + 1u], sh[i + 2u]);
}

// The active coefficients of Gaussian g, zero above the active degree.
fn load_sh(g: u32) -> array<vec3<f32>, 16> {
    let k_active = u.active_sh_coeffs;
    var c: array<vec3<f32>, 16>;
    c[0] = sh_coeff(g, 0u);
    if k_active > 1u {
        c[1] = sh_coeff(g, 1u);
        c[2] = sh_coeff(g, 2u);
        c[3] = sh_coeff(g, 3u);
    }
    if k_active > 4u {
        c[4] = sh_coeff(g, 4u);
        c[5] = sh_coeff(g, 5u);
        c[6] = sh_coeff(g, 6u);
        c[7] = sh_coeff(g, 7u);
        c[8] = sh_coeff(g, 8u);
    }
    if k_active > 9u {
        c[9] = sh_coeff(g, 9u);
        c[10] = sh_coeff(g, 10u);
        c[11] = sh_coeff(g, 11u);
        c[12] = sh_coeff(g, 12u);
        c[13] = sh_coeff(g, 13u);
        c[14] = sh_coeff(g, 14u);
        c[15] = sh_coeff(g, 15u);
    }
    return c;
}

// Σ_k basis_k · c_k + 0.5, before the clamp at 0.
fn sh_colour(basis: array<f32, 16>, c: array<vec3<f32>, 16>) -> vec3<f32> {
    var colour = vec3<f32>(0.5);
    colour += basis[0] * c[0] + basis[1] * c[1] + basis[2] * c[2] + basis[3] * c[3];
    colour += basis[4] * c[4] + basis[5] * c[5] + basis[6] * c[6] + basis[7] * c[7];
    colour += basis[8] * c[8] + basis[9] * c[9] + basis[10] * c[10] + basis[11] * c[11];
    colour += basis[12] * c[12] + basis[13] * c[13] + basis[14] * c[14] + basis[15] * c[15];
    return colour;
}

// ∂L/∂d of the colour given ∂L/∂colour: Σ_k (c_k · v_colour) ∇basis_k.
fn sh_direction_grad(c: array<vec3<f32>, 16>, grad: array<vec3<f32>, 16>, v_colour: vec3<f32>) -> vec3<f32> {
    var v = dot(c[1], v_colour) * grad[1] + dot(c[2], v_colour) * grad[2] + dot(c[3], v_colour) * grad[3];
    v += dot(c[4], v_colour) * grad[4] + dot(c[5], v_colour) * grad[5] + dot(c[6], v_colour) * grad[6];
    v += dot(c[7], v_colour) * grad[7] + dot(c[8], v_colour) * grad[8] + dot(c[9], v_colour) * grad[9];
    v += dot(c[10], v_colour) * grad[10] + dot(c[11], v_colour) * grad[11] + dot(c[12], v_colour) * grad[12];
    v += dot(c[13], v_colour) * grad[13] + dot(c[14], v_colour) * grad[14] + dot(c[15], v_colour) * grad[15];
    return v;
}
