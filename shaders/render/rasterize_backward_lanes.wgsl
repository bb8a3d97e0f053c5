// Backward rasterization through subgroup broadcasts, for adapters whose subgroup is exactly the tile's
// `THREADS` invocations (lavapipe: 8 lanes, 8 quads each at 16×16, 2 at 8×8) (composed in src/render/rasterizer/kernels.rs;
// `project_common.wgsl`, `grad_atomic.wgsl` and `rasterize_backward_common.wgsl` are prepended; `@q` lines are repeated per
// quad and the `//@lanes{` block per lane). Each lane reads one splat of the next `THREADS` into
// registers; the subgroup takes them in turn by broadcast, sums each one's gradient over the tile with a
// subgroup sum, and the lane that read a splat keeps its sum and adds it to `grad_out`: no workgroup
// memory and no barriers.

@compute @workgroup_size(@THREADS)
fn rasterize_backward(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let width = u.width;
    let height = u.height;
    let range = tile_ranges[wid.y * u.tiles_x + wid.x];
    var quad_@q = backward_quad(wid.xy, @qu * THREADS + lid, width, height);
    var my_end = range.x;
    my_end = max(my_end, quad_end(quad_@q));
    let end = subgroupMax(my_end);
    for (var batch_start = range.x; batch_start < end; batch_start += THREADS) {
        var mine = no_splat();
        var my_compact = 0u;
        let reads = batch_start + lane < end;
        if reads {
            my_compact = isect_splats[batch_start + lane];
            mine = stage_splat(splats[my_compact]);
        }
        var my_grads = no_grads();
//@lanes{
        {
            let s = StagedSplat(subgroupBroadcast(mine.xyo, @ku), subgroupBroadcast(mine.conic, @ku),
                subgroupBroadcast(mine.cz, @ku));
            var grads = no_grads();
            backprop(&quad_@q, s, batch_start + @ku, &grads);
            if subgroupAny(grads.contributes) {
                let sum = SplatGrads(subgroupAdd(grads.g0), subgroupAdd(grads.g1), subgroupAdd(grads.g2), true);
                if lane == @ku {
                    my_grads = sum;
                }
            }
        }
//@}
        if reads && my_grads.contributes {
            add_splat_grads(my_compact, my_grads);
        }
    }
}
