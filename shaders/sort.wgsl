// One pass of a stable least-significant-digit radix sort of (u32 key, u32 value) pairs, 4 bits per pass
// (driver: src/render/sort.rs). Blocks of 1024 pairs, one per 256-invocation workgroup (4 per invocation).
// `count_digits` writes each block's digit histogram digit-major, `histogram[digit · num_blocks + block]`,
// so one exclusive scan of the whole histogram gives every (digit, block) its first output slot.
// `scatter` ranks each pair stably inside its block and writes it to that slot plus its rank.
// Shared memory only (the workgroup scan is prepended), so any adapter runs it.

const PER_THREAD: u32 = 4u;
const BLOCK: u32 = 1024u;
const BINS: u32 = 16u;

struct SortParams {
    count: u32,
    shift: u32,
    // (1 << bits of this pass) − 1: the last pass of a key_bits that is not a multiple of 4 takes fewer.
    mask: u32,
    num_blocks: u32,
}

@group(0) @binding(0) var<storage, read> count_keys: array<u32>;
@group(0) @binding(1) var<storage, read_write> histogram: array<u32>;
@group(0) @binding(2) var<uniform> count_params: SortParams;

var<workgroup> block_histogram: array<atomic<u32>, 16>;

@compute @workgroup_size(256)
fn count_digits(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let block = wid.x + wid.y * nwg.x;
    if block >= count_params.num_blocks {
        return;
    }
    if t < BINS {
        atomicStore(&block_histogram[t], 0u);
    }
    workgroupBarrier();
    // Order does not matter for counting: stride by the workgroup size so neighbours read neighbours.
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = block * BLOCK + j * SCAN_WG + t;
        if i < count_params.count {
            let digit = (count_keys[i] >> count_params.shift) & count_params.mask;
            atomicAdd(&block_histogram[digit], 1u);
        }
    }
    workgroupBarrier();
    if t < BINS {
        histogram[t * count_params.num_blocks + block] = atomicLoad(&block_histogram[t]);
    }
}

@group(0) @binding(0) var<storage, read> keys_in: array<u32>;
@group(0) @binding(1) var<storage, read> values_in: array<u32>;
@group(0) @binding(2) var<storage, read> digit_offsets: array<u32>;
@group(0) @binding(3) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(4) var<storage, read_write> values_out: array<u32>;
@group(0) @binding(5) var<uniform> params: SortParams;

// Per (digit, invocation) counts, digit-major: after the scan, entry [d][t] is the block-local output
// slot of invocation t's first pair with digit d.
var<workgroup> digit_counts: array<u32, 4096>;
// The block's keys and values, staged so that global reads are contiguous across invocations while each
// invocation still owns 4 consecutive pairs (which is what makes the ranking stable).
var<workgroup> staged_keys: array<u32, 1024>;
var<workgroup> staged_values: array<u32, 1024>;

@compute @workgroup_size(256)
fn scatter(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let block = wid.x + wid.y * nwg.x;
    if block >= params.num_blocks {
        return;
    }
    let block_start = block * BLOCK;
    for (var j = 0u; j < PER_THREAD; j++) {
        let local = j * SCAN_WG + t;
        let i = block_start + local;
        if i < params.count {
            staged_keys[local] = keys_in[i];
            staged_values[local] = values_in[i];
        }
    }
    for (var d = 0u; d < BINS; d++) {
        digit_counts[d * SCAN_WG + t] = 0u;
    }
    workgroupBarrier();

    var digits: array<u32, 4>;
    var ranks: array<u32, 4>;
    for (var j = 0u; j < PER_THREAD; j++) {
        let local = t * PER_THREAD + j;
        if block_start + local < params.count {
            let digit = (staged_keys[local] >> params.shift) & params.mask;
            let slot = digit * SCAN_WG + t;
            digits[j] = digit;
            ranks[j] = digit_counts[slot];
            digit_counts[slot] = ranks[j] + 1u;
        }
    }
    workgroupBarrier();

    // Exclusive scan of the 4096 counts in their digit-major order: 16 consecutive entries per invocation.
    let run_start = t * BINS;
    var run: array<u32, 16>;
    var run_sum = 0u;
    for (var k = 0u; k < BINS; k++) {
        run[k] = digit_counts[run_start + k];
        run_sum += run[k];
    }
    // Every invocation has read its run before the scan's first barrier; writes come after it.
    var running = workgroup_exclusive_scan(t, run_sum).exclusive;
    for (var k = 0u; k < BINS; k++) {
        digit_counts[run_start + k] = running;
        running += run[k];
    }
    workgroupBarrier();

    for (var j = 0u; j < PER_THREAD; j++) {
        let local = t * PER_THREAD + j;
        if block_start + local < params.count {
            let digit = digits[j];
            let within_digit = digit_counts[digit * SCAN_WG + t] - digit_counts[digit * SCAN_WG] + ranks[j];
            let dest = digit_offsets[digit * params.num_blocks + block] + within_digit;
            keys_out[dest] = staged_keys[local];
            values_out[dest] = staged_values[local];
        }
    }
}
