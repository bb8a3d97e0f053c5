// Workgroup-wide exclusive scan of one u32 per invocation for 256-invocation workgroups, in shared memory
// only (no subgroup operations, so it runs on any adapter, lavapipe's subgroup size 8 included).
// Prepended to the shaders that need it. Two levels of short serial scans (16 runs of 16, then one of 16)
// keep it to four barriers, which is what costs most on a CPU adapter.

const SCAN_WG: u32 = 256u;

var<workgroup> scan_values: array<u32, 256>;
var<workgroup> scan_run_sums: array<u32, 16>;
var<workgroup> scan_total: u32;

struct WorkgroupScan {
    // Sum of the values of invocations 0..local_index.
    exclusive: u32,
    // Sum over the whole workgroup.
    total: u32,
}

// Must be called from uniform control flow by all 256 invocations.
fn workgroup_exclusive_scan(local_index: u32, value: u32) -> WorkgroupScan {
    scan_values[local_index] = value;
    workgroupBarrier();
    if local_index < 16u {
        let start = local_index * 16u;
        var running = 0u;
        for (var i = 0u; i < 16u; i++) {
            let v = scan_values[start + i];
            scan_values[start + i] = running;
            running += v;
        }
        scan_run_sums[local_index] = running;
    }
    workgroupBarrier();
    if local_index == 0u {
        var running = 0u;
        for (var i = 0u; i < 16u; i++) {
            let v = scan_run_sums[i];
            scan_run_sums[i] = running;
            running += v;
        }
        scan_total = running;
    }
    workgroupBarrier();
    let result = WorkgroupScan(scan_values[local_index] + scan_run_sums[local_index / 16u], scan_total);
    // The shared arrays may be reused by the caller's next scan.
    workgroupBarrier();
    return result;
}
