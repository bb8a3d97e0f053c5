// Forward rasterization through workgroup memory, for any adapter (composed in
// src/render/rasterizer/kernels.rs; `project_common.wgsl` and `rasterize_common.wgsl` are prepended;
// `@q` lines are repeated per quad). The tile's splats, already in depth order, are staged through
// workgroup memory 64 at a time, composited front to back, and the tile stops as soon as every pixel is
// done.

const BATCH: u32 = 64u;

var<workgroup> batch: array<StagedSplat, BATCH>;
var<workgroup> done_count: atomic<u32>;
var<workgroup> all_done: u32;

@compute @workgroup_size(@THREADS)
fn rasterize(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let width = u.width;
    let height = u.height;
    let range = tile_ranges[wid.y * u.tiles_x + wid.x];
    var quad_@q = forward_quad(wid.xy, @qu * THREADS + lid, width, height);
    var counted = false;
    if lid == 0u {
        atomicStore(&done_count, 0u);
    }
    for (var batch_start = range.x; batch_start < range.y; batch_start += BATCH) {
        workgroupBarrier();
        if lid == 0u {
            all_done = select(0u, 1u, atomicLoad(&done_count) >= THREADS);
        }
        for (var i = lid; i < BATCH; i += THREADS) {
            if batch_start + i < range.y {
                batch[i] = stage_splat(splats[isect_splats[batch_start + i]]);
            }
        }
        if workgroupUniformLoad(&all_done) != 0u {
            break;
        }
        let n = min(BATCH, range.y - batch_start);
        var any_left = true;
        for (var j = 0u; j < n && any_left; j++) {
            let s = batch[j];
            composite(&quad_@q, s, batch_start + j);
            any_left = false
            || !all(quad_@q.done)
            ;
        }
        if !any_left && !counted {
            counted = true;
            atomicAdd(&done_count, 1u);
        }
    }
    write_quad(quad_@q, width);
}
