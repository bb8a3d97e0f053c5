// Backward of the projection, one invocation per visible splat (composed in
// src/render/rasterizer/kernels.rs; `project_common.wgsl` and `sh.wgsl` are prepended). Chains the splat
// gradients of `rasterize_backward` through colour (SH and view direction), opacity, the conic, the EWA
// covariance, the Jacobian and the projection into the Gaussian's parameters (dense writes at its global
// index, every Gaussian appears once) and the camera's R and t (12 values per splat, summed by
// `reduce_camera_grads.wgsl`). No workgroup barrier here: on lavapipe a barrier turns the kernel into
// coroutines whose frames, with this kernel's SH arrays, stay allocated per dispatch until exit.

@group(0) @binding(0) var<storage, read> u: RenderUniforms;
@group(0) @binding(1) var<storage, read> means: array<f32>;
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;
@group(0) @binding(3) var<storage, read> quats: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> raw_opacities: array<f32>;
@group(0) @binding(5) var<storage, read> sh: array<f32>;
@group(0) @binding(6) var<storage, read> compact_to_global: array<u32>;
@group(0) @binding(7) var<storage, read> v_splat_grads: array<f32>;
@group(0) @binding(8) var<storage, read_write> v_means: array<f32>;
@group(0) @binding(9) var<storage, read_write> v_log_scales: array<f32>;
@group(0) @binding(10) var<storage, read_write> v_quats: array<vec4<f32>>;
@group(0) @binding(11) var<storage, read_write> v_raw_opacities: array<f32>;
@group(0) @binding(12) var<storage, read_write> v_sh: array<f32>;
@group(0) @binding(13) var<storage, read_write> camera_partials: array<f32>;
@group(0) @binding(14) var<storage, read_write> visible: array<u32>;

const CAMERA_GRADS: u32 = 12u;

fn load_vec3(buffer_is_mean: bool, i: u32) -> vec3<f32> {
    if buffer_is_mean {
        return vec3<f32>(means[3u * i], means[3u * i + 1u], means[3u * i + 2u]);
    }
    return vec3<f32>(log_scales[3u * i], log_scales[3u * i + 1u], log_scales[3u * i + 2u]);
}

fn store_v_sh(g: u32, k: u32, v: vec3<f32>) {
    let i = 3u * (u.stored_sh_coeffs * g + k);
    v_sh[i] = v.x;
    v_sh[i + 1u] = v.y;
    v_sh[i + 2u] = v.z;
}

fn all_finite(m: mat3x3<f32>) -> bool {
    return is_finite3(m[0]) && is_finite3(m[1]) && is_finite3(m[2]);
}

// ∂L/∂q̂ of the rotation matrix of q̂ = (w, x, y, z), given ∂L/∂R (columns of a WGSL matrix).
fn quat_to_rotation_vjp(q: vec4<f32>, v: mat3x3<f32>) -> vec4<f32> {
    let w = q.x;
    let x = q.y;
    let y = q.z;
    let z = q.w;
    // v[col][row]: the contract's R_rc gradient is v[c][r].
    let v00 = v[0][0];
    let v01 = v[1][0];
    let v02 = v[2][0];
    let v10 = v[0][1];
    let v11 = v[1][1];
    let v12 = v[2][1];
    let v20 = v[0][2];
    let v21 = v[1][2];
    let v22 = v[2][2];
    return 2.0 * vec4<f32>(
        -z * v01 + y * v02 + z * v10 - x * v12 - y * v20 + x * v21,
        y * v01 + z * v02 + y * v10 - 2.0 * x * v11 - w * v12 + z * v20 + w * v21 - 2.0 * x * v22,
        -2.0 * y * v00 + x * v01 + w * v02 + x * v10 + z * v12 - w * v20 + z * v21 - 2.0 * y * v22,
        -2.0 * z * v00 - w * v01 + x * v02 + w * v10 - 2.0 * z * v11 + y * v12 + x * v20 + y * v21,
    );
}

@compute @workgroup_size(256)
fn project_backward(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let c = gid.x + gid.y * nwg.x * 256u;
    var v_rot = mat3x3<f32>(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
    var v_trans = vec3<f32>(0.0);
    if c < u.visible_count {
        let g = compact_to_global[c];
        visible[g] = 1u;
        let base = c * 10u;
        let v_mean2d = vec2<f32>(v_splat_grads[base], v_splat_grads[base + 1u]);
        let v_conic = vec3<f32>(v_splat_grads[base + 2u], v_splat_grads[base + 3u], v_splat_grads[base + 4u]);
        let v_opacity = v_splat_grads[base + 5u];
        let v_rgb = vec3<f32>(v_splat_grads[base + 6u], v_splat_grads[base + 7u], v_splat_grads[base + 8u]);
        let v_depth = v_splat_grads[base + 9u];
        let any_grad = any(v_mean2d != vec2<f32>(0.0)) || any(v_conic != vec3<f32>(0.0)) || v_opacity != 0.0
            || any(v_rgb != vec3<f32>(0.0)) || v_depth != 0.0;
        if any_grad {
            let mean = load_vec3(true, g);
            let quat = quats[g];
            let raw_opacity = raw_opacities[g];
            let proj = project_gaussian(u, mean, load_vec3(false, g), quat, raw_opacity);
            let rot = camera_rotation(u);
            let trans = u.translation;

            // Colour: SH at the view direction d = (μ − C)/|μ − C|.
            let centre = camera_centre(u);
            let dir_raw = mean - centre;
            let dir_len = length(dir_raw);
            let dir = dir_raw / dir_len;
            let k_stored = u.stored_sh_coeffs;
            let k_active = u.active_sh_coeffs;
            let coeffs = load_sh(g);
            let basis = sh_basis16(dir);
            let basis_grad = sh_basis_grad16(dir);
            let colour = sh_colour(basis, coeffs);
            let v_colour = select(vec3<f32>(0.0), v_rgb, colour >= vec3<f32>(0.0));
            let v_dir = sh_direction_grad(coeffs, basis_grad, v_colour);
            store_v_sh(g, 0u, basis[0] * v_colour);
            if k_active > 1u {
                store_v_sh(g, 1u, basis[1] * v_colour);
                store_v_sh(g, 2u, basis[2] * v_colour);
                store_v_sh(g, 3u, basis[3] * v_colour);
            }
            if k_active > 4u {
                store_v_sh(g, 4u, basis[4] * v_colour);
                store_v_sh(g, 5u, basis[5] * v_colour);
                store_v_sh(g, 6u, basis[6] * v_colour);
                store_v_sh(g, 7u, basis[7] * v_colour);
                store_v_sh(g, 8u, basis[8] * v_colour);
            }
            if k_active > 9u {
                store_v_sh(g, 9u, basis[9] * v_colour);
                store_v_sh(g, 10u, basis[10] * v_colour);
                store_v_sh(g, 11u, basis[11] * v_colour);
                store_v_sh(g, 12u, basis[12] * v_colour);
                store_v_sh(g, 13u, basis[13] * v_colour);
                store_v_sh(g, 14u, basis[14] * v_colour);
                store_v_sh(g, 15u, basis[15] * v_colour);
            }
            let v_dir_raw = (v_dir - dir * dot(dir, v_dir)) / dir_len;
            var v_mean = v_dir_raw;
            // C = −Rᵀ·t: ∂C_i/∂R_ji = −t_j, ∂C/∂t = −Rᵀ.
            let v_centre = -v_dir_raw;
            v_rot -= mat3x3<f32>(trans * v_centre.x, trans * v_centre.y, trans * v_centre.z);
            v_trans -= rot * v_centre;

            // Opacity through the sigmoid.
            let o = proj.opacity;
            v_raw_opacities[g] = v_opacity * o * (1.0 - o);

            // Conic = inverse of the blurred 2D covariance (a, b; b, c).
            let a = proj.cov2d.x;
            let b = proj.cov2d.y;
            let cc = proj.cov2d.z;
            let det = proj.det;
            let inv_det2 = 1.0 / (det * det);
            let v_a = (-cc * cc * v_conic.x + b * cc * v_conic.y - b * b * v_conic.z) * inv_det2;
            let v_b = (2.0 * b * cc * v_conic.x - (det + 2.0 * b * b) * v_conic.y + 2.0 * a * b * v_conic.z)
                * inv_det2;
            let v_c = (-b * b * v_conic.x + a * b * v_conic.y - a * a * v_conic.z) * inv_det2;
            let v_cov2 = mat2x2<f32>(vec2<f32>(v_a, 0.5 * v_b), vec2<f32>(0.5 * v_b, v_c));

            // Σ₂ = T·Σ·Tᵀ with T = J·R.
            let tm = proj.jr;
            let v_tm = 2.0 * v_cov2 * tm * proj.cov3d;
            let v_cov3 = transpose(tm) * v_cov2 * tm;

            // Σ = M·Mᵀ with M = Rq·diag(s).
            let s = proj.scale;
            let m = mat3x3<f32>(proj.rq[0] * s.x, proj.rq[1] * s.y, proj.rq[2] * s.z);
            let v_m = 2.0 * v_cov3 * m;
            let v_rq = mat3x3<f32>(v_m[0] * s.x, v_m[1] * s.y, v_m[2] * s.z);
            let v_scale = vec3<f32>(dot(proj.rq[0], v_m[0]), dot(proj.rq[1], v_m[1]), dot(proj.rq[2], v_m[2]));
            let v_log_scale = v_scale * s;
            let v_qn = quat_to_rotation_vjp(proj.qn, v_rq);
            let v_quat = (v_qn - proj.qn * dot(proj.qn, v_qn)) / proj.q_norm;

            // T = J·R.
            let fx = u.fx;
            let fy = u.fy;
            let p = proj.p;
            let z = p.z;
            let tx = proj.txy.x;
            let ty = proj.txy.y;
            let jac = mat3x2<f32>(
                vec2<f32>(fx / z, 0.0),
                vec2<f32>(0.0, fy / z),
                vec2<f32>(-fx * tx / (z * z), -fy * ty / (z * z)),
            );
            let v_jac = v_tm * transpose(rot);
            v_rot += transpose(jac) * v_tm;
            var v_p = vec3<f32>(0.0, 0.0, -fx / (z * z) * v_jac[0][0] - fy / (z * z) * v_jac[1][1]);
            let z3 = z * z * z;
            if proj.x_inside {
                v_p.x += -fx / (z * z) * v_jac[2][0];
                v_p.z += 2.0 * fx * tx / z3 * v_jac[2][0];
            } else {
                v_p.z += fx * tx / z3 * v_jac[2][0];
            }
            if proj.y_inside {
                v_p.y += -fy / (z * z) * v_jac[2][1];
                v_p.z += 2.0 * fy * ty / z3 * v_jac[2][1];
            } else {
                v_p.z += fy * ty / z3 * v_jac[2][1];
            }
            // Pixel centre m = (fx·x/z + cx, fy·y/z + cy) and the composited depth z.
            v_p.x += fx / z * v_mean2d.x;
            v_p.y += fy / z * v_mean2d.y;
            v_p.z += -fx * p.x / (z * z) * v_mean2d.x - fy * p.y / (z * z) * v_mean2d.y + v_depth;

            // p = R·μ + t.
            v_mean += transpose(rot) * v_p;
            v_rot += mat3x3<f32>(v_p * mean.x, v_p * mean.y, v_p * mean.z);
            v_trans += v_p;

            if is_finite3(v_mean) && is_finite3(v_log_scale) && is_finite(v_quat.x) && is_finite3(v_quat.yzw)
                && all_finite(v_rot) && is_finite3(v_trans) {
                v_means[3u * g] = v_mean.x;
                v_means[3u * g + 1u] = v_mean.y;
                v_means[3u * g + 2u] = v_mean.z;
                v_log_scales[3u * g] = v_log_scale.x;
                v_log_scales[3u * g + 1u] = v_log_scale.y;
                v_log_scales[3u * g + 2u] = v_log_scale.z;
                v_quats[g] = v_quat;
            } else {
                // An overflow in this Gaussian's chain (extreme parameters): it gets no gradient.
                v_raw_opacities[g] = 0.0;
                for (var k = 0u; k < k_active; k++) {
                    let i = 3u * (k_stored * g + k);
                    v_sh[i] = 0.0;
                    v_sh[i + 1u] = 0.0;
                    v_sh[i + 2u] = 0.0;
                }
                v_rot = mat3x3<f32>(vec3<f32>(0.0), vec3<f32>(0.0), vec3<f32>(0.0));
                v_trans = vec3<f32>(0.0);
            }
        }
    }
    if c < u.visible_count {
        let slot = c * CAMERA_GRADS;
        for (var r = 0u; r < 3u; r++) {
            for (var col = 0u; col < 3u; col++) {
                camera_partials[slot + 3u * r + col] = v_rot[col][r];
            }
            camera_partials[slot + 9u + r] = v_trans[r];
        }
    }
}
