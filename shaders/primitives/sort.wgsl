// One pass of a stable least-significant-digit radix sort of (u32 key, u32 value) pairs, 4 bits per pass
// (driver: src/render/sort.rs). Blocks of 4096 pairs, one per 256-invocation workgroup, 16 consecutive
// pairs per invocation. `count_digits` writes each invocation's digit counts and each block's digit
// histogram digit-major, `histogram[digit · num_blocks + block]`, so one exclusive scan of the whole
// histogram gives every (digit, block) its first output slot; `scatter` scans the invocations' counts to
// rank each pair stably inside its block and writes it to that slot plus its rank. Shared memory only, no subgroup operations, so any adapter runs it.
//
// On a CPU adapter (lavapipe) every shared or global access costs a per-lane loop, while register
// arithmetic is vectorised, so each invocation keeps its 16 digit counters in registers, packed as 16-bit
// fields (digits 2w and 2w + 1 in word w) of two vec4<u32>. A field never overflows: a block has 4096 pairs.

const WG: u32 = 256u;
const PER_THREAD: u32 = 16u;
const BLOCK: u32 = 4096u;
const BINS: u32 = 16u;

struct SortParams {
    count: u32,
    shift: u32,
    // (1 << bits of this pass) − 1: the last pass of a key_bits that is not a multiple of 4 takes fewer.
    mask: u32,
    num_blocks: u32,
}

// Packed counters of digits 0..7 (`low`) and 8..15 (`high`).
struct Packed {
    low: vec4<u32>,
    high: vec4<u32>,
}

fn packed_increment(counts: Packed, digit: u32) -> Packed {
    let word = vec4<u32>(digit >> 1u);
    let one = vec4<u32>(1u << (16u * (digit & 1u)));
    let zero = vec4<u32>(0u);
    return Packed(
        counts.low + select(zero, one, word == vec4<u32>(0u, 1u, 2u, 3u)),
        counts.high + select(zero, one, word == vec4<u32>(4u, 5u, 6u, 7u)),
    );
}

fn pick(v: vec4<u32>, i: u32) -> u32 {
    return select(select(v.x, v.y, i == 1u), select(v.z, v.w, i == 3u), i >= 2u);
}

fn packed_field(counts: Packed, digit: u32) -> u32 {
    let word = digit >> 1u;
    let w = pick(select(counts.low, counts.high, word >= 4u), word & 3u);
    return (w >> (16u * (digit & 1u))) & 0xFFFFu;
}

@group(0) @binding(0) var<storage, read> count_keys: array<u32>;
@group(0) @binding(1) var<storage, read_write> histogram: array<u32>;
// [block · 256 + invocation]: the counts of the invocation's 16 pairs, reused by `scatter`.
@group(0) @binding(2) var<storage, read_write> count_per_invocation: array<Packed>;
@group(0) @binding(3) var<storage, read> count_params: SortParams;

var<workgroup> block_counts: array<atomic<u32>, 8>;

@compute @workgroup_size(256)
fn count_digits(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = count_params;
    let block = wid.x + wid.y * nwg.x;
    if block >= params.num_blocks {
        return;
    }
    if t < 8u {
        atomicStore(&block_counts[t], 0u);
    }
    var counts = Packed(vec4<u32>(0u), vec4<u32>(0u));
    let base = block * BLOCK + t * PER_THREAD;
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = base + j;
        if i < params.count {
            counts = packed_increment(counts, (count_keys[i] >> params.shift) & params.mask);
        }
    }
    count_per_invocation[block * WG + t] = counts;
    workgroupBarrier();
    // Packed adds are exact: no field of the block total exceeds 4096.
    atomicAdd(&block_counts[0], counts.low.x);
    atomicAdd(&block_counts[1], counts.low.y);
    atomicAdd(&block_counts[2], counts.low.z);
    atomicAdd(&block_counts[3], counts.low.w);
    atomicAdd(&block_counts[4], counts.high.x);
    atomicAdd(&block_counts[5], counts.high.y);
    atomicAdd(&block_counts[6], counts.high.z);
    atomicAdd(&block_counts[7], counts.high.w);
    workgroupBarrier();
    if t < BINS {
        let word = atomicLoad(&block_counts[t >> 1u]);
        histogram[t * params.num_blocks + block] = (word >> (16u * (t & 1u))) & 0xFFFFu;
    }
}

@group(0) @binding(0) var<storage, read> keys_in: array<u32>;
@group(0) @binding(1) var<storage, read> values_in: array<u32>;
@group(0) @binding(2) var<storage, read> digit_offsets: array<u32>;
@group(0) @binding(3) var<storage, read> scatter_counts: array<Packed>;
@group(0) @binding(4) var<storage, read_write> keys_out: array<u32>;
@group(0) @binding(5) var<storage, read_write> values_out: array<u32>;
@group(0) @binding(6) var<storage, read> scatter_params: SortParams;

// Per invocation packed counts, then (scanned in place) the packed count of the same digits among
// all earlier invocations of the block.
var<workgroup> invocation_counts: array<Packed, 256>;
// Totals of the 16 runs of 16 invocations, then their exclusive scan.
var<workgroup> run_counts: array<Packed, 16>;
// First output slot of each digit of this block.
var<workgroup> digit_base: array<u32, 16>;

@compute @workgroup_size(256)
fn scatter(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) t: u32,
) {
    let params = scatter_params;
    let block = wid.x + wid.y * nwg.x;
    if block >= params.num_blocks {
        return;
    }
    if t < BINS {
        digit_base[t] = digit_offsets[t * params.num_blocks + block];
    }
    let base = block * BLOCK + t * PER_THREAD;
    invocation_counts[t] = scatter_counts[block * WG + t];
    workgroupBarrier();

    // Exclusive scan over invocations: 16 runs of 16 serially, then the 16 run totals.
    if t < 16u {
        var running = Packed(vec4<u32>(0u), vec4<u32>(0u));
        for (var k = 0u; k < 16u; k++) {
            let c = invocation_counts[t * 16u + k];
            invocation_counts[t * 16u + k] = running;
            running = Packed(running.low + c.low, running.high + c.high);
        }
        run_counts[t] = running;
    }
    workgroupBarrier();
    if t == 0u {
        var running = Packed(vec4<u32>(0u), vec4<u32>(0u));
        for (var k = 0u; k < 16u; k++) {
            let c = run_counts[k];
            run_counts[k] = running;
            running = Packed(running.low + c.low, running.high + c.high);
        }
    }
    workgroupBarrier();

    let before = invocation_counts[t];
    let run_before = run_counts[t / 16u];
    // Per digit: pairs of this block with that digit before this invocation's next one.
    var seen = Packed(before.low + run_before.low, before.high + run_before.high);
    for (var j = 0u; j < PER_THREAD; j++) {
        let i = base + j;
        if i < params.count {
            let key = keys_in[i];
            let digit = (key >> params.shift) & params.mask;
            let dest = digit_base[digit] + packed_field(seen, digit);
            keys_out[dest] = key;
            values_out[dest] = values_in[i];
            seen = packed_increment(seen, digit);
        }
    }
}
