// Project pass, one invocation per Gaussian (composed in src/render/rasterizer/kernels.rs;
// `project_common.wgsl` is prepended). Culls, computes the splat and its tile rectangle, and appends
// each visible Gaussian to the compact arrays with a global atomic. The intersection total is a 64-bit
// counter (low word, high word) so that the host can refuse an overflowing scene instead of wrapping. No
// workgroup barrier: on lavapipe a barrier turns the kernel into coroutines whose frames, with the SH
// arrays, were held until exit.

@group(0) @binding(0) var<storage, read> u: RenderUniforms;
@group(0) @binding(1) var<storage, read> means: array<f32>;
@group(0) @binding(2) var<storage, read> log_scales: array<f32>;
@group(0) @binding(3) var<storage, read> quats: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> raw_opacities: array<f32>;
@group(0) @binding(5) var<storage, read> sh: array<f32>;
// [num_visible, intersections low word, intersections high word, largest screen radius, intersections
// of splats whose radius passes `u.oversized_radius` (at most the total, so it wraps only if that does)].
@group(0) @binding(6) var<storage, read_write> counters: array<atomic<u32>>;
@group(0) @binding(7) var<storage, read_write> compact_to_global: array<u32>;
@group(0) @binding(8) var<storage, read_write> depth_keys: array<u32>;
// Initialised to the identity; the depth sort permutes it.
@group(0) @binding(9) var<storage, read_write> depth_order: array<u32>;
@group(0) @binding(10) var<storage, read_write> tile_counts: array<u32>;
// Tile rectangle packed as (x0 | y0 << 16, x1 | y1 << 16).
@group(0) @binding(11) var<storage, read_write> rects: array<vec2<u32>>;
@group(0) @binding(12) var<storage, read_write> splats: array<Splat>;
// Per Gaussian (global index): the largest screen radius over the renders since the caller cleared it.
// One invocation per Gaussian, so a plain read-modify-write.
@group(0) @binding(13) var<storage, read_write> screen_radii: array<u32>;

fn load3(buf_index: u32, which: u32) -> vec3<f32> {
    if which == 0u {
        return vec3<f32>(means[3u * buf_index], means[3u * buf_index + 1u], means[3u * buf_index + 2u]);
    }
    return vec3<f32>(log_scales[3u * buf_index], log_scales[3u * buf_index + 1u], log_scales[3u * buf_index + 2u]);
}

@compute @workgroup_size(256)
fn project_forward(
    @builtin(global_invocation_id) gid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let g = gid.x + gid.y * nwg.x * 256u;
    let n = u.gaussian_count;
    var visible = false;
    var proj: Projection;
    var count = 0u;
    var colour = vec3<f32>(0.5);
    if g < n {
        let mean = load3(g, 0u);
        proj = project_gaussian(u, mean, load3(g, 1u), quats[g], raw_opacities[g]);
        visible = proj.visible;
        if visible {
            // Colour from SH at the view direction, plus 0.5; non-finite active coefficients or colour cull.
            let dir = normalize(mean - camera_centre(u));
            colour = sh_colour(sh_basis16(dir), load_sh(g));
            visible = is_finite3(colour);
            count = (proj.rect.y - proj.rect.x) * (proj.rect.w - proj.rect.z);
        }
    }
    if !visible {
        return;
    }
    let radius = screen_radius(proj.cov2d, proj.opacity);
    atomicMax(&counters[3], radius);
    if radius > u.oversized_radius {
        atomicAdd(&counters[4], count);
    }
    screen_radii[g] = max(screen_radii[g], radius);
    let k = atomicAdd(&counters[0], 1u);
    let low = atomicAdd(&counters[1], count);
    if low + count < low {
        atomicAdd(&counters[2], 1u);
    }
    compact_to_global[k] = g;
    depth_keys[k] = bitcast<u32>(proj.p.z);
    depth_order[k] = k;
    tile_counts[k] = count;
    rects[k] = vec2<u32>(proj.rect.x | (proj.rect.z << 16u), proj.rect.y | (proj.rect.w << 16u));

    colour = max(colour, vec3<f32>(0.0));
    var s: Splat;
    s.x = proj.mean2d.x;
    s.y = proj.mean2d.y;
    s.conic_a = proj.conic.x;
    s.conic_b = proj.conic.y;
    s.conic_c = proj.conic.z;
    s.opacity = proj.opacity;
    s.r = colour.x;
    s.g = colour.y;
    s.b = colour.z;
    s.z = proj.p.z;
    splats[k] = s;
}
