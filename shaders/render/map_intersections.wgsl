// Binning of visible splats into the render's tiles (composed in src/render/rasterizer/kernels.rs;
// `project_common.wgsl` is prepended). After the depth sort: `gather_counts` puts the tile counts in
// depth order for the prefix sum; `emit_intersections` writes one (tile id, compact splat) pair per
// touched tile in depth order from the rectangles the count pass stored, never past the recorded count
// and padding any shortfall with the sentinel tile id `num_tiles`; after the stable sort by tile,
// `tile_ranges` marks where each tile's run starts and ends.

@group(0) @binding(0) var<storage, read> gather_u: RenderUniforms;
@group(0) @binding(1) var<storage, read> gather_order: array<u32>;
@group(0) @binding(2) var<storage, read> gather_tile_counts: array<u32>;
@group(0) @binding(3) var<storage, read_write> gathered_counts: array<u32>;

@compute @workgroup_size(256)
fn gather_counts(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i < gather_u.visible_count {
        gathered_counts[i] = gather_tile_counts[gather_order[i]];
    }
}

@group(0) @binding(0) var<storage, read> emit_u: RenderUniforms;
@group(0) @binding(1) var<storage, read> emit_order: array<u32>;
@group(0) @binding(2) var<storage, read> emit_offsets: array<u32>;
@group(0) @binding(3) var<storage, read> emit_counts: array<u32>;
@group(0) @binding(4) var<storage, read> emit_rects: array<vec2<u32>>;
@group(0) @binding(5) var<storage, read_write> isect_tiles: array<u32>;
@group(0) @binding(6) var<storage, read_write> isect_splats: array<u32>;

@compute @workgroup_size(256)
fn emit_intersections(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i >= emit_u.visible_count {
        return;
    }
    let total = emit_u.intersection_count;
    let tiles_x = emit_u.tiles_x;
    let compact = emit_order[i];
    let count = emit_counts[compact];
    let start = emit_offsets[i];
    let end = min(start + count, total);
    let packed = emit_rects[compact];
    let x0 = packed.x & 0xffffu;
    let y0 = packed.x >> 16u;
    let x1 = packed.y & 0xffffu;
    let y1 = packed.y >> 16u;
    var slot = start;
    for (var ty = y0; ty < y1; ty++) {
        for (var tx = x0; tx < x1; tx++) {
            if slot < end {
                isect_tiles[slot] = ty * tiles_x + tx;
                isect_splats[slot] = compact;
                slot++;
            }
        }
    }
    for (; slot < end; slot++) {
        isect_tiles[slot] = emit_u.tile_count;
        isect_splats[slot] = compact;
    }
}

@group(0) @binding(0) var<storage, read> ranges_u: RenderUniforms;
@group(0) @binding(1) var<storage, read> sorted_tiles: array<u32>;
@group(0) @binding(2) var<storage, read_write> tile_ranges: array<vec2<u32>>;

@compute @workgroup_size(256)
fn tile_ranges_from_sorted(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    let total = ranges_u.intersection_count;
    if i >= total {
        return;
    }
    let tile = sorted_tiles[i];
    if i == 0u || sorted_tiles[i - 1u] != tile {
        tile_ranges[tile].x = i;
    }
    if i + 1u == total || sorted_tiles[i + 1u] != tile {
        tile_ranges[tile].y = i + 1u;
    }
}
