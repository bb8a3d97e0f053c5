// Hierarchical scan of u32, one level at a time (driver: src/render/prefix_sum.rs).
// `scan_blocks`: each workgroup scans one block of 1024 values (256 invocations × 4 consecutive values),
// writes the block-local scan and the block's total. `add_block_offsets`: adds the exclusive scan of the
// block totals back onto every value of each block. Workgroups past 65 535 fold into the y dimension.

const PER_THREAD: u32 = 4u;
const BLOCK: u32 = 1024u;

struct ScanParams {
    count: u32,
    // 1: inclusive, 0: exclusive (only level 0 of a scan may be inclusive).
    inclusive: u32,
    num_blocks: u32,
    _pad: u32,
}

@group(0) @binding(0) var<storage, read> scan_input: array<u32>;
@group(0) @binding(1) var<storage, read_write> scan_output: array<u32>;
@group(0) @binding(2) var<storage, read_write> block_sums: array<u32>;
@group(0) @binding(3) var<uniform> params: ScanParams;

@compute @workgroup_size(256)
fn scan_blocks(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let block = wid.x + wid.y * nwg.x;
    if block >= params.num_blocks {
        return;
    }
    let base = block * BLOCK + t * PER_THREAD;
    var values: array<u32, 4>;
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
    let scan = workgroup_exclusive_scan(t, thread_sum);
    var running = scan.exclusive;
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = base + j;
        let v = values[j];
        if i < params.count {
            scan_output[i] = select(running, running + v, params.inclusive != 0u);
        }
        running += v;
    }
    if t == 0u {
        block_sums[block] = scan.total;
    }
}

@group(0) @binding(0) var<storage, read_write> add_output: array<u32>;
@group(0) @binding(1) var<storage, read> block_offsets: array<u32>;
@group(0) @binding(2) var<uniform> add_params: ScanParams;

@compute @workgroup_size(256)
fn add_block_offsets(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let block = wid.x + wid.y * nwg.x;
    if block >= add_params.num_blocks {
        return;
    }
    let offset = block_offsets[block];
    let base = block * BLOCK + t * PER_THREAD;
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = base + j;
        if i < add_params.count {
            add_output[i] += offset;
        }
    }
}
