// Forward rasterization through subgroup broadcasts, for adapters whose subgroup is exactly the tile's
// `THREADS` invocations (lavapipe: 8 lanes, 8 quads each at 16×16, 2 at 8×8) (composed in src/render/rasterizer/kernels.rs;
// `project_common.wgsl` and `rasterize_common.wgsl` are prepended; `@q` lines are repeated per quad and
// the `//@lanes{` block per lane). Each lane reads one splat of the next `THREADS` into registers and
// the subgroup takes them in turn by broadcast: on a CPU adapter a workgroup-memory read costs a loop
// over the lanes, a broadcast from a constant lane one register move.

@compute @workgroup_size(@THREADS)
fn rasterize(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(subgroup_invocation_id) lane: u32,
) {
    let width = u.width;
    let height = u.height;
    let range = tile_ranges[wid.y * u.tiles_x + wid.x];
    var quad_@q = forward_quad(wid.xy, @qu * THREADS + lid, width, height);
    for (var batch_start = range.x; batch_start < range.y; batch_start += THREADS) {
        let all_mine_done = true
            && all(quad_@q.done)
            ;
        if subgroupAll(all_mine_done) {
            break;
        }
        var mine = no_splat();
        if batch_start + lane < range.y {
            mine = stage_splat(splats[isect_splats[batch_start + lane]]);
        }
//@lanes{
        {
            let s = StagedSplat(subgroupBroadcast(mine.xyo, @ku), subgroupBroadcast(mine.conic, @ku),
                subgroupBroadcast(mine.cz, @ku));
            composite(&quad_@q, s, batch_start + @ku);
        }
//@}
    }
    write_quad(quad_@q, width);
}
