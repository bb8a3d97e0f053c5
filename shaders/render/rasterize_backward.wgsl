// Backward rasterization through workgroup memory, for any adapter (composed in
// src/render/rasterizer/kernels.rs; `project_common.wgsl`, `grad_atomic.wgsl` and
// `rasterize_backward_common.wgsl` are prepended; `@q` lines are repeated per quad, `//@if` lines kept per flag; the rules: src/gpu/wgsl.rs).
// The tile's splats are staged 64 at a time; an invocation sums its own pixels' gradients of a splat,
// the tile's invocations then sum in workgroup memory (over a subgroup first where subgroups exist, see
// `accumulate`), and one global atomic add per component per splat and batch goes to `grad_out`.

const BATCH: u32 = 64u;

var<workgroup> batch: array<StagedSplat, BATCH>;
var<workgroup> batch_compact: array<u32, BATCH>;
// Bit patterns of f32 sums, added with a compare-exchange loop (portable to every adapter).
var<workgroup> batch_grads: array<atomic<u32>, 640>;
var<workgroup> tile_end: atomic<u32>;
var<workgroup> tile_end_uniform: u32;

fn shared_add(i: u32, v: f32) {
    if v == 0.0 {
        return;
    }
    var old = atomicLoad(&batch_grads[i]);
    loop {
        let r = atomicCompareExchangeWeak(&batch_grads[i], old, bitcast<u32>(bitcast<f32>(old) + v));
        if r.exchanged {
            break;
        }
        old = r.old_value;
    }
}

fn shared_add_all(j: u32, g: SplatGrads) {
    var values = grad_values(g);
    for (var k = 0u; k < GRADS; k++) {
        shared_add(j * GRADS + k, values[k]);
    }
}

// Adds one splat's gradient of this invocation's pixels to the tile's sum in workgroup memory: summed
// over the subgroup first where subgroups exist, so one lane per subgroup adds.
//@if subgroups
fn accumulate(j: u32, g: SplatGrads, lane: u32) {
    if subgroupAny(g.contributes) {
        let sum = SplatGrads(subgroupAdd(g.g0), subgroupAdd(g.g1), subgroupAdd(g.g2), true);
        if lane == 0u {
            shared_add_all(j, sum);
        }
    }
}
//@else
fn accumulate(j: u32, g: SplatGrads) {
    if g.contributes {
        shared_add_all(j, g);
    }
}
//@end

@compute @workgroup_size(@THREADS)
fn rasterize_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
//@if subgroups
    @builtin(subgroup_invocation_id) lane: u32,
//@end
) {
    let width = u.width;
    let height = u.height;
    let range = tile_ranges[wid.y * u.tiles_x + wid.x];
    var quad_@q = backward_quad(wid.xy, @qu * THREADS + lid, width, height);
    var my_end = range.x;
    my_end = max(my_end, quad_end(quad_@q));
    if lid == 0u {
        atomicStore(&tile_end, range.x);
    }
    workgroupBarrier();
    atomicMax(&tile_end, my_end);
    workgroupBarrier();
    if lid == 0u {
        tile_end_uniform = atomicLoad(&tile_end);
    }
    let end = workgroupUniformLoad(&tile_end_uniform);

    for (var batch_start = range.x; batch_start < end; batch_start += BATCH) {
        workgroupBarrier();
        for (var i = lid; i < BATCH; i += THREADS) {
            if batch_start + i < end {
                let compact = isect_splats[batch_start + i];
                batch_compact[i] = compact;
                batch[i] = stage_splat(splats[compact]);
            }
            for (var k = 0u; k < GRADS; k++) {
                atomicStore(&batch_grads[i * GRADS + k], 0u);
            }
        }
        workgroupBarrier();
        let n = min(BATCH, end - batch_start);
        for (var j = 0u; j < n; j++) {
            let s = batch[j];
            var grads = no_grads();
            backprop(&quad_@q, s, batch_start + j, &grads);
//@if subgroups
            accumulate(j, grads, lane);
//@else
            accumulate(j, grads);
//@end
        }
        workgroupBarrier();
        for (var i = lid; i < n; i += THREADS) {
            let base = batch_compact[i] * GRADS;
            for (var k = 0u; k < GRADS; k++) {
                let v = bitcast<f32>(atomicLoad(&batch_grads[i * GRADS + k]));
                if v != 0.0 {
                    grad_add(base + k, v);
                }
            }
        }
    }
}
