//! GPU radix sort: a stable ascending sort of `u32` keys carrying `u32` values, recorded into a caller's
//! command encoder (so the rasterizer can chain it with its own passes in one submit).
//!
//! Least-significant digit first, [`RADIX_BITS`] bits per pass, only as many passes as the caller's
//! `key_bits` need (8 for f32 depth bits, 4 for 13-bit tile ids). Each pass: a per-block digit histogram
//! (`count_digits`), one exclusive [`PrefixSum`] over all histograms, and a stable in-block scatter
//! (`shaders/primitives/sort.wgsl`). Shared memory only, no subgroup operations, so it runs on any adapter
//! (lavapipe's subgroup size of 8 included). Scratch buffers are cached and grow with the largest count.

use std::sync::Mutex;

use anyhow::{Result, ensure};

use crate::gpu::wgsl::Defs;
use crate::gpu::{GpuContext, Kernel, KernelSource, Workgroups};
use crate::render::prefix_sum::{PrefixSum, ScanHandle};

/// Key bits consumed per pass.
pub const RADIX_BITS: u32 = 4;
/// Pairs handled by one workgroup (256 invocations × 16 consecutive pairs).
pub const SORT_BLOCK: u32 = 4096;
const BINS: u32 = 1 << RADIX_BITS;

const SORT_WGSL: &str = include_str!("../../shaders/primitives/sort.wgsl");

crate::wgsl_struct! {
    /// One pass's parameters (`SortParams` in `sort.wgsl`).
    pub(crate) struct SortParams {
        count: u32,
        shift: u32,
        mask: u32,
        num_blocks: u32,
    }
}

/// The sort's kernels: count_digits, scatter.
pub(crate) fn kernel_sources() -> [KernelSource; 2] {
    [
        KernelSource::new(
            "radix_sort_count_digits",
            &[SORT_WGSL],
            "count_digits",
            Defs::PLAIN,
        ),
        KernelSource::new("radix_sort_scatter", &[SORT_WGSL], "scatter", Defs::PLAIN),
    ]
}

/// Ping-pong partners of the caller's buffers and the histogram, sized for `capacity` pairs.
struct Scratch {
    capacity: u32,
    keys: wgpu::Buffer,
    values: wgpu::Buffer,
    histogram: wgpu::Buffer,
    digit_offsets: wgpu::Buffer,
    /// Digit counts of each invocation's 16 pairs, packed into 32 bytes.
    invocation_counts: wgpu::Buffer,
}

/// The sort pipelines, built once per [`GpuContext`], and a growing cache of scratch buffers.
pub struct RadixSort {
    count_digits: Kernel,
    scatter: Kernel,
    prefix_sum: PrefixSum,
    scratch: Mutex<Option<Scratch>>,
}

impl RadixSort {
    pub fn new(ctx: &GpuContext) -> RadixSort {
        let [count_digits, scatter] = kernel_sources().map(|k| Kernel::new(ctx, &k));
        RadixSort {
            count_digits,
            scatter,
            prefix_sum: PrefixSum::new(ctx),
            scratch: Mutex::new(None),
        }
    }

    /// Number of passes (each a full read and write of keys and values) for keys of `key_bits` bits.
    pub fn passes(key_bits: u32) -> u32 {
        key_bits.min(32).div_ceil(RADIX_BITS)
    }

    /// Records a stable ascending sort of the first `count` (key, value) pairs, **in place**: when the
    /// recorded commands have run, `keys[..count]` and `values[..count]` hold the sorted pairs.
    ///
    /// Keys are compared by their low `key_bits` bits only (`key & (2^key_bits − 1)`, `key_bits ≤ 32`);
    /// pairs with equal compared bits keep their input order. Both buffers need STORAGE | COPY_DST usage
    /// and at least `4·count` bytes; elements past `count` are untouched. An odd number of passes ends with
    /// a buffer copy back into the caller's buffers. Nothing is recorded when `count ≤ 1` or
    /// `key_bits = 0`. The scratch is shared by all calls on this `RadixSort`; calls run in submission
    /// order, so several sorts may be recorded into one encoder.
    #[allow(clippy::too_many_arguments)]
    pub fn sort(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        keys: &wgpu::Buffer,
        values: &wgpu::Buffer,
        count: u32,
        key_bits: u32,
    ) -> Result<()> {
        ensure!(
            key_bits <= 32,
            "radix sort: key_bits is {key_bits}, at most 32 are possible"
        );
        if count <= 1 || key_bits == 0 {
            return Ok(());
        }
        let bytes = u64::from(count) * 4;
        ctx.check_storage_size(bytes, "radix sort")?;
        ensure!(
            keys != values,
            "radix sort: keys and values must be different buffers"
        );
        ensure!(
            keys.size() >= bytes && values.size() >= bytes,
            "radix sort of {count} pairs needs {bytes}-byte buffers; got keys {} and values {} bytes",
            keys.size(),
            values.size()
        );
        let num_blocks = count.div_ceil(SORT_BLOCK);
        let histogram_len = num_blocks * BINS;

        let mut cache = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        if cache.as_ref().is_none_or(|s| s.capacity < count) {
            // Grow by at least half again so slowly growing counts do not reallocate every call.
            let capacity = match cache.as_ref() {
                Some(s) => count.max(s.capacity.saturating_add(s.capacity / 2)),
                None => count,
            }
            .min(u32::try_from(ctx.limits.max_storage_buffer_binding_size / 4).unwrap_or(u32::MAX))
            .max(count);
            let pair_bytes = u64::from(capacity) * 4;
            let histogram_bytes = u64::from(capacity.div_ceil(SORT_BLOCK) * BINS) * 4;
            *cache = Some(Scratch {
                capacity,
                keys: ctx.storage_zeroed("radix_sort_keys", pair_bytes),
                values: ctx.storage_zeroed("radix_sort_values", pair_bytes),
                histogram: ctx.storage_zeroed("radix_sort_histogram", histogram_bytes),
                digit_offsets: ctx.storage_zeroed("radix_sort_digit_offsets", histogram_bytes),
                invocation_counts: ctx.storage_zeroed(
                    "radix_sort_invocation_counts",
                    u64::from(capacity.div_ceil(SORT_BLOCK)) * u64::from(SORT_BLOCK / 16) * 32,
                ),
            });
        }
        let scratch = cache.as_ref().expect("scratch was just created");
        let scan = ScanHandle::new(ctx, &self.prefix_sum, histogram_len);

        let passes = Self::passes(key_bits);
        let groups = Workgroups::covering(num_blocks, 1);
        {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("radix_sort"),
                timestamp_writes: None,
            });
            for p in 0..passes {
                let shift = p * RADIX_BITS;
                let bits = (key_bits - shift).min(RADIX_BITS);
                let params = ctx.params_from(
                    "radix_sort_params",
                    &SortParams {
                        count,
                        shift,
                        mask: (1 << bits) - 1,
                        num_blocks,
                    },
                );
                let (src_keys, src_values, dst_keys, dst_values) = if p % 2 == 0 {
                    (keys, values, &scratch.keys, &scratch.values)
                } else {
                    (&scratch.keys, &scratch.values, keys, values)
                };
                self.count_digits.record(
                    ctx,
                    &mut pass,
                    &[src_keys, &scratch.histogram, &scratch.invocation_counts, &params],
                    groups,
                );
                scan.exclusive_in_pass(
                    ctx,
                    &mut pass,
                    &scratch.histogram,
                    &scratch.digit_offsets,
                    histogram_len,
                );
                self.scatter.record(
                    ctx,
                    &mut pass,
                    &[
                        src_keys,
                        src_values,
                        &scratch.digit_offsets,
                        &scratch.invocation_counts,
                        dst_keys,
                        dst_values,
                        &params,
                    ],
                    groups,
                );
            }
        }
        if passes % 2 == 1 {
            encoder.copy_buffer_to_buffer(&scratch.keys, 0, keys, 0, bytes);
            encoder.copy_buffer_to_buffer(&scratch.values, 0, values, 0, bytes);
        }
        Ok(())
    }
}
