//! GPU radix sort and prefix sum against plain CPU references, on lavapipe or any adapter.

use std::sync::OnceLock;

use nvs::gpu::GpuContext;
use nvs::render::prefix_sum::{PrefixSum, ScanKind};
use nvs::render::sort::RadixSort;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

struct Kernels {
    ctx: GpuContext,
    sort: RadixSort,
    prefix_sum: PrefixSum,
}

fn kernels() -> &'static Kernels {
    static KERNELS: OnceLock<Kernels> = OnceLock::new();
    KERNELS.get_or_init(|| {
        let ctx = GpuContext::new().expect("a GPU adapter (lavapipe in CI)");
        Kernels {
            sort: RadixSort::new(&ctx),
            prefix_sum: PrefixSum::new(&ctx),
            ctx,
        }
    })
}

/// Sizes named by the issue: empty, tiny, one block, not a multiple of the block, above 2²⁰.
const SIZES: [u32; 6] = [0, 1, 255, 1024, 1_000_003, 1_500_000];

#[derive(Clone, Copy, Debug)]
enum Pattern {
    Random,
    /// Only 3 distinct values: long runs of equal keys, where stability matters most.
    FewDistinct,
    Sorted,
    ReverseSorted,
}

fn make_keys(pattern: Pattern, n: u32, key_bits: u32, rng: &mut StdRng) -> Vec<u32> {
    let mask = mask(key_bits);
    match pattern {
        // Full 32-bit keys: bits above key_bits must be ignored by the sort.
        Pattern::Random => (0..n).map(|_| rng.random::<u32>()).collect(),
        Pattern::FewDistinct => (0..n)
            .map(|_| [0, mask / 2, mask][rng.random_range(0..3usize)])
            .collect(),
        Pattern::Sorted => (0..n)
            .map(|i| ((u64::from(i) * u64::from(mask)) / u64::from(n.max(1))) as u32)
            .collect(),
        Pattern::ReverseSorted => (0..n)
            .map(|i| ((u64::from(n - i) * u64::from(mask)) / u64::from(n.max(1))) as u32)
            .collect(),
    }
}

fn mask(key_bits: u32) -> u32 {
    if key_bits >= 32 {
        u32::MAX
    } else {
        (1u32 << key_bits) - 1
    }
}

/// The oracle: a stable CPU argsort by the low `key_bits` bits.
fn cpu_sort(keys: &[u32], values: &[u32], key_bits: u32) -> (Vec<u32>, Vec<u32>) {
    let mask = mask(key_bits);
    let mut order: Vec<usize> = (0..keys.len()).collect();
    order.sort_by_key(|&i| (keys[i] & mask, i));
    (
        order.iter().map(|&i| keys[i]).collect(),
        order.iter().map(|&i| values[i]).collect(),
    )
}

/// Sorts on the GPU and returns the first `n` keys and values; the buffers hold `padding` extra
/// sentinel elements that must come back untouched.
fn gpu_sort(keys: &[u32], values: &[u32], key_bits: u32, padding: usize) -> (Vec<u32>, Vec<u32>) {
    let k = kernels();
    let n = keys.len();
    let mut padded_keys = keys.to_vec();
    let mut padded_values = values.to_vec();
    padded_keys.extend(std::iter::repeat_n(0xDEAD_BEEF, padding));
    padded_values.extend(std::iter::repeat_n(0xFEED_F00D, padding));
    let key_buffer = k.ctx.storage_from("keys", &padded_keys);
    let value_buffer = k.ctx.storage_from("values", &padded_values);
    let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
    k.sort
        .sort(
            &k.ctx,
            &mut encoder,
            &key_buffer,
            &value_buffer,
            n as u32,
            key_bits,
        )
        .unwrap();
    k.ctx.queue.submit([encoder.finish()]);
    let out_keys: Vec<u32> = k.ctx.read_buffer(&key_buffer, n + padding);
    let out_values: Vec<u32> = k.ctx.read_buffer(&value_buffer, n + padding);
    assert!(
        out_keys[n..].iter().all(|&x| x == 0xDEAD_BEEF),
        "keys past count were written"
    );
    assert!(
        out_values[n..].iter().all(|&x| x == 0xFEED_F00D),
        "values past count were written"
    );
    (out_keys[..n].to_vec(), out_values[..n].to_vec())
}

fn check_sort(pattern: Pattern, n: u32, key_bits: u32, seed: u64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let keys = make_keys(pattern, n, key_bits, &mut rng);
    // Values are the input indices, so stability is visible directly in them.
    let values: Vec<u32> = (0..n).collect();
    let (gpu_keys, gpu_values) = gpu_sort(&keys, &values, key_bits, 7);
    let (cpu_keys, cpu_values) = cpu_sort(&keys, &values, key_bits);
    let what = format!("{pattern:?}, n = {n}, key_bits = {key_bits}");
    let mask = mask(key_bits);
    // Explicit stability: equal compared keys carry ascending input indices.
    for i in 1..gpu_keys.len() {
        let (a, b) = (gpu_keys[i - 1] & mask, gpu_keys[i] & mask);
        assert!(a <= b, "{what}: not ascending at {i}: {a} then {b}");
        assert!(
            a < b || gpu_values[i - 1] < gpu_values[i],
            "{what}: not stable at {i}"
        );
    }
    if let Some(i) =
        (0..cpu_keys.len()).find(|&i| gpu_keys[i] != cpu_keys[i] || gpu_values[i] != cpu_values[i])
    {
        panic!(
            "{what}: first mismatch at {i}: GPU ({}, {}) vs CPU ({}, {})",
            gpu_keys[i], gpu_values[i], cpu_keys[i], cpu_values[i]
        );
    }
}

#[test]
fn sort_small_sizes_every_pattern_and_width() {
    for (s, &n) in SIZES[..4].iter().enumerate() {
        for pattern in [
            Pattern::Random,
            Pattern::FewDistinct,
            Pattern::Sorted,
            Pattern::ReverseSorted,
        ] {
            for key_bits in [4, 13, 32] {
                check_sort(pattern, n, key_bits, s as u64 * 100 + u64::from(key_bits));
            }
        }
    }
}

#[test]
fn sort_large_sizes() {
    // Above 2²⁰ keys and not a multiple of the block; each pattern and each width at least once.
    check_sort(Pattern::Random, 1_000_003, 32, 1);
    check_sort(Pattern::FewDistinct, 1_000_003, 13, 2);
    check_sort(Pattern::ReverseSorted, 1_000_003, 4, 3);
    check_sort(Pattern::Random, 1_500_000, 13, 4);
    check_sort(Pattern::Sorted, 1_500_000, 32, 5);
    check_sort(Pattern::FewDistinct, 1_500_000, 4, 6);
}

#[test]
fn sort_carries_arbitrary_values_and_odd_widths() {
    let mut rng = StdRng::seed_from_u64(7);
    for (n, key_bits) in [(5000u32, 1u32), (5000, 5), (70_000, 17), (70_000, 31), (3000, 32)] {
        let keys: Vec<u32> = (0..n).map(|_| rng.random::<u32>()).collect();
        let values: Vec<u32> = (0..n).map(|_| rng.random::<u32>()).collect();
        let gpu = gpu_sort(&keys, &values, key_bits, 0);
        assert!(
            gpu == cpu_sort(&keys, &values, key_bits),
            "n = {n}, key_bits = {key_bits}"
        );
    }
}

/// The rasterizer's use: a depth sort then a stable tile sort of the same pairs, recorded into one
/// encoder (the scratch is shared between them), on a size smaller than earlier calls (cached scratch).
#[test]
fn two_sorts_chained_in_one_encoder() {
    let k = kernels();
    let mut rng = StdRng::seed_from_u64(11);
    let n = 20_000u32;
    let depth_keys: Vec<u32> = (0..n)
        .map(|_| rng.random_range(0.0f32..100.0).to_bits())
        .collect();
    let tile_of: Vec<u32> = (0..n).map(|_| rng.random_range(0..300u32)).collect();
    let indices: Vec<u32> = (0..n).collect();

    let depth_buffer = k.ctx.storage_from("depth", &depth_keys);
    let index_buffer = k.ctx.storage_from("index", &indices);
    let other_keys = k.ctx.storage_from("other keys", &tile_of);
    let other_values = k.ctx.storage_from("other values", &indices);
    let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
    k.sort
        .sort(&k.ctx, &mut encoder, &depth_buffer, &index_buffer, n, 32)
        .unwrap();
    k.sort
        .sort(&k.ctx, &mut encoder, &other_keys, &other_values, n, 9)
        .unwrap();
    k.ctx.queue.submit([encoder.finish()]);
    let by_depth: Vec<u32> = k.ctx.read_buffer(&index_buffer, n as usize);
    let by_tile: Vec<u32> = k.ctx.read_buffer(&other_values, n as usize);
    assert_eq!(by_depth, cpu_sort(&depth_keys, &indices, 32).1);
    assert_eq!(by_tile, cpu_sort(&tile_of, &indices, 9).1);
}

#[test]
fn sort_rejects_bad_arguments() {
    let k = kernels();
    let small = k.ctx.storage_zeroed("small", 16);
    let other = k.ctx.storage_zeroed("other", 16);
    let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
    let too_wide = k
        .sort
        .sort(&k.ctx, &mut encoder, &small, &other, 4, 33)
        .unwrap_err();
    assert!(too_wide.to_string().contains("key_bits"), "{too_wide}");
    let too_short = k
        .sort
        .sort(&k.ctx, &mut encoder, &small, &other, 5, 8)
        .unwrap_err();
    assert!(too_short.to_string().contains("bytes"), "{too_short}");
    let same = k
        .sort
        .sort(&k.ctx, &mut encoder, &small, &small, 4, 8)
        .unwrap_err();
    assert!(same.to_string().contains("different"), "{same}");
    let huge = k
        .sort
        .sort(&k.ctx, &mut encoder, &small, &other, u32::MAX, 8)
        .unwrap_err();
    assert!(huge.to_string().contains("limit"), "{huge}");
}

fn check_prefix_sum(values: &[u32], kind: ScanKind) {
    let k = kernels();
    let n = values.len();
    let input = k.ctx.storage_from("scan input", values);
    let mut sentinel = vec![0u32; n];
    sentinel.push(0xABCD_EF01);
    let output = k.ctx.storage_from("scan output", &sentinel);
    let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
    k.prefix_sum
        .record(&k.ctx, &mut encoder, &input, &output, n as u32, kind)
        .unwrap();
    k.ctx.queue.submit([encoder.finish()]);
    let gpu: Vec<u32> = k.ctx.read_buffer(&output, n + 1);
    assert_eq!(
        gpu[n], 0xABCD_EF01,
        "{kind:?} n = {n}: element past count was written"
    );
    let mut running = 0u32;
    for (i, &v) in values.iter().enumerate() {
        let expected = match kind {
            ScanKind::Exclusive => running,
            ScanKind::Inclusive => running.wrapping_add(v),
        };
        assert_eq!(gpu[i], expected, "{kind:?} n = {n}: mismatch at {i}");
        running = running.wrapping_add(v);
    }
}

#[test]
fn prefix_sums_against_cpu() {
    let mut rng = StdRng::seed_from_u64(3);
    // With 4096-value blocks, 4096² + 5 values need three levels of blocks.
    for &n in SIZES.iter().chain(&[4096 * 4096 + 5]) {
        let values: Vec<u32> = (0..n).map(|_| rng.random_range(0..1000u32)).collect();
        check_prefix_sum(&values, ScanKind::Exclusive);
        check_prefix_sum(&values, ScanKind::Inclusive);
    }
    // Sums past 2³² wrap like u32::wrapping_add.
    let large: Vec<u32> = (0..5000).map(|_| rng.random::<u32>()).collect();
    check_prefix_sum(&large, ScanKind::Inclusive);
}

#[test]
fn prefix_sum_rejects_aliasing_and_short_buffers() {
    let k = kernels();
    let a = k.ctx.storage_zeroed("a", 16);
    let b = k.ctx.storage_zeroed("b", 16);
    let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
    assert!(k.prefix_sum.exclusive(&k.ctx, &mut encoder, &a, &a, 4).is_err());
    assert!(k.prefix_sum.inclusive(&k.ctx, &mut encoder, &a, &b, 5).is_err());
}

/// Throughput figures, not a check: `cargo test --release --test sort -- --ignored --nocapture`.
#[test]
#[ignore = "benchmark; prints keys per second"]
fn bench_sort_and_prefix_sum() {
    let k = kernels();
    println!("adapter: {}", k.ctx.describe());
    let mut rng = StdRng::seed_from_u64(5);
    for n in [1u32 << 20, 4 << 20] {
        let keys: Vec<u32> = (0..n).map(|_| rng.random::<u32>()).collect();
        let values: Vec<u32> = (0..n).collect();
        let key_buffer = k.ctx.storage_from("keys", &keys);
        let value_buffer = k.ctx.storage_from("values", &values);
        for key_bits in [32, 16, 13] {
            let mut times = Vec::new();
            for _ in 0..5 {
                let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
                encoder.clear_buffer(&key_buffer, 0, None);
                k.ctx.queue.submit([encoder.finish()]);
                k.ctx
                    .queue
                    .write_buffer(&key_buffer, 0, bytemuck::cast_slice(&keys));
                k.ctx.wait();
                let start = std::time::Instant::now();
                let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
                k.sort
                    .sort(&k.ctx, &mut encoder, &key_buffer, &value_buffer, n, key_bits)
                    .unwrap();
                k.ctx.queue.submit([encoder.finish()]);
                k.ctx.wait();
                times.push(start.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            let median = times[times.len() / 2];
            println!(
                "radix sort  n = {n:>8}  key_bits = {key_bits:>2}: {:8.2} ms  {:6.1} M keys/s (median of 5)",
                median * 1e3,
                f64::from(n) / median / 1e6
            );
        }
        let output = k.ctx.storage_zeroed("scan output", u64::from(n) * 4);
        let mut times = Vec::new();
        for _ in 0..5 {
            let start = std::time::Instant::now();
            let mut encoder = k.ctx.device.create_command_encoder(&Default::default());
            k.prefix_sum
                .exclusive(&k.ctx, &mut encoder, &value_buffer, &output, n)
                .unwrap();
            k.ctx.queue.submit([encoder.finish()]);
            k.ctx.wait();
            times.push(start.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        println!(
            "prefix sum  n = {n:>8}:                {:8.2} ms  {:6.1} M values/s (median of 5)",
            median * 1e3,
            f64::from(n) / median / 1e6
        );
    }
}
