// Hierarchical scan of u32, reduce-then-scan, one level at a time (driver: src/render/prefix_sum.rs).
// Blocks of 4096 values, one per 256-invocation workgroup. `reduce_blocks` writes each block's total;
// the driver scans the totals (recursively) into per-block offsets; `scan_blocks` scans each block with
// 16 consecutive values per invocation and adds the block's offset. Workgroups past 65 535 fold into y.

const PER_THREAD: u32 = 16u;
const BLOCK: u32 = 4096u;

struct ScanParams {
    count: u32,
    // 1: inclusive, 0: exclusive.
    inclusive: u32,
    num_blocks: u32,
    // 1: add `block_offsets[block]` (levels with more than one block).
    has_offsets: u32,
}

@group(0) @binding(0) var<storage, read> reduce_input: array<u32>;
@group(0) @binding(1) var<storage, read_write> block_sums: array<u32>;
@group(0) @binding(2) var<storage, read> reduce_params: ScanParams;

var<workgroup> block_total: atomic<u32>;

@compute @workgroup_size(256)
fn reduce_blocks(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = reduce_params;
    let block = wid.x + wid.y * nwg.x;
    if block >= params.num_blocks {
        return;
    }
    if t == 0u {
        atomicStore(&block_total, 0u);
    }
    var sum = 0u;
    // Order does not matter for a sum: stride by the workgroup size.
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = block * BLOCK + j * SCAN_WG + t;
        if i < params.count {
            sum += reduce_input[i];
        }
    }
    workgroupBarrier();
    atomicAdd(&block_total, sum);
    workgroupBarrier();
    if t == 0u {
        block_sums[block] = atomicLoad(&block_total);
    }
}

@group(0) @binding(0) var<storage, read> scan_input: array<u32>;
@group(0) @binding(1) var<storage, read> block_offsets: array<u32>;
@group(0) @binding(2) var<storage, read_write> scan_output: array<u32>;
@group(0) @binding(3) var<storage, read> scan_params: ScanParams;

@compute @workgroup_size(256)
fn scan_blocks(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = scan_params;
    let block = wid.x + wid.y * nwg.x;
    if block >= params.num_blocks {
        return;
    }
    let base = block * BLOCK + t * PER_THREAD;
    var values: array<u32, 16>;
    var thread_sum = 0u;
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = base + j;
        var v = 0u;
        if i < params.count {
            v = scan_input[i];
        }
        values[j] = v;
        thread_sum += v;
    }
    var running = workgroup_exclusive_scan(t, thread_sum).exclusive;
    if params.has_offsets != 0u {
        running += block_offsets[block];
    }
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = base + j;
        let v = values[j];
        if i < params.count {
            scan_output[i] = select(running, running + v, params.inclusive != 0u);
        }
        running += v;
    }
}
