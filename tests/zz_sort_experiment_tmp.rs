//! Temporary experiment (not part of the repo): lavapipe costs of barriers and shared memory.
use nvs::gpu::GpuContext;
use nvs::render::prefix_sum::PrefixSum;
use nvs::render::sort::RadixSort;

fn time(ctx: &GpuContext, mut f: impl FnMut(&mut wgpu::CommandEncoder)) -> f64 {
    let mut times = Vec::new();
    for _ in 0..5 {
        let start = std::time::Instant::now();
        let mut encoder = ctx.device.create_command_encoder(&Default::default());
        f(&mut encoder);
        ctx.queue.submit([encoder.finish()]);
        ctx.wait();
        times.push(start.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    times[2]
}

#[test]
fn experiments() {
    let ctx = GpuContext::new().unwrap();
    let n = 1u32 << 20;
    let data: Vec<u32> = (0..n).map(|i| i.wrapping_mul(2654435761)).collect();
    let a = ctx.storage_from("a", &data);
    let b = ctx.storage_zeroed("b", n as u64 * 4);
    let header = "@group(0) @binding(0) var<storage, read> src: array<u32>;\n@group(0) @binding(1) var<storage, read_write> dst: array<u32>;\n";
    let kernels = [
        ("copy wg256", "@compute @workgroup_size(256) fn main(@builtin(global_invocation_id) g: vec3<u32>) { dst[g.x] = src[g.x] + 1u; }", 256),
        ("copy wg256 + barrier", "@compute @workgroup_size(256) fn main(@builtin(global_invocation_id) g: vec3<u32>) { let v = src[g.x]; workgroupBarrier(); dst[g.x] = v + 1u; }", 256),
        ("shared 256 + 2 barriers", "var<workgroup> s: array<u32, 256>;\n@compute @workgroup_size(256) fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) t: u32) { s[t] = src[g.x]; workgroupBarrier(); let v = s[255u - t]; workgroupBarrier(); dst[g.x] = v; }", 256),
        ("shared 4096 + 2 barriers", "var<workgroup> s: array<u32, 4096>;\n@compute @workgroup_size(256) fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) t: u32) { s[t * 16u] = src[g.x]; workgroupBarrier(); let v = s[(255u - t) * 16u]; workgroupBarrier(); dst[g.x] = v; }", 256),
        ("shared 64 wg64 + 2 barriers", "var<workgroup> s: array<u32, 64>;\n@compute @workgroup_size(64) fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) t: u32) { s[t] = src[g.x]; workgroupBarrier(); let v = s[63u - t]; workgroupBarrier(); dst[g.x] = v; }", 64),
        ("8 barriers wg256", "var<workgroup> s: array<u32, 256>;\n@compute @workgroup_size(256) fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) t: u32) { s[t] = src[g.x]; for (var k = 0u; k < 4u; k++) { workgroupBarrier(); let v = s[(t + 1u) % 256u]; workgroupBarrier(); s[t] = v; } workgroupBarrier(); dst[g.x] = s[t]; }", 256),
        ("shared atomics 16 bins", "var<workgroup> h: array<atomic<u32>, 16>;\n@compute @workgroup_size(256) fn main(@builtin(global_invocation_id) g: vec3<u32>, @builtin(local_invocation_index) t: u32) { atomicAdd(&h[src[g.x] & 15u], 1u); workgroupBarrier(); if t < 16u { dst[g.x] = atomicLoad(&h[t]); } }", 256),
    ];
    for (name, body, wg) in kernels {
        let source = format!("{header}{body}");
        let pipeline = ctx.compute_pipeline(name, &source, "main");
        let bind = ctx.bind_group(&pipeline, &[&a, &b]);
        let ms = time(&ctx, |e| {
            let mut pass = e.begin_compute_pass(&Default::default());
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &bind, &[]);
            pass.dispatch_workgroups(n / wg, 1, 1);
        });
        println!("{name:32} {ms:8.2} ms");
    }
    let ps = PrefixSum::new(&ctx);
    println!("{:32} {:8.2} ms", "prefix sum 1M", time(&ctx, |e| ps.exclusive(&ctx, e, &a, &b, n).unwrap()));
    let sort = RadixSort::new(&ctx);
    let keys = ctx.storage_from("k", &data);
    println!("{:32} {:8.2} ms", "sort 1M 4 bits", time(&ctx, |e| sort.sort(&ctx, e, &keys, &a, n, 4).unwrap()));
    println!("{:32} {:8.2} ms", "sort 1M 32 bits", time(&ctx, |e| sort.sort(&ctx, e, &keys, &a, n, 32).unwrap()));
}
