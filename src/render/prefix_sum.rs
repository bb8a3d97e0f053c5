//! GPU prefix sums (scans) of `u32`, recorded into a caller's command encoder.
//!
//! Hierarchical reduce-then-scan: each workgroup sums a block of [`SCAN_BLOCK`] values; the block totals
//! are scanned the same way (recursively, until one block remains) into per-block offsets; then each
//! block is scanned and its offset added (three reads or writes per value in all).
//! Workgroup scans use shared memory only (`shaders/primitives/prefix_sum_workgroup.wgsl`), so no subgroup feature
//! is needed. Sums wrap modulo 2³² like `u32::wrapping_add`.

use std::sync::Mutex;

use anyhow::{Result, ensure};

use crate::gpu::wgsl::Defs;
use crate::gpu::{GpuContext, Kernel, KernelSource, Workgroups};

/// Values scanned by one workgroup (256 invocations × 16 consecutive values).
pub const SCAN_BLOCK: u32 = 4096;

/// The shared-memory workgroup scan prepended to the scan shader.
const WORKGROUP_SCAN_WGSL: &str = include_str!("../../shaders/primitives/prefix_sum_workgroup.wgsl");
const PREFIX_SUM_WGSL: &str = include_str!("../../shaders/primitives/prefix_sum.wgsl");

/// Whether element `i` of the output includes input `i` (inclusive) or only inputs `0..i` (exclusive).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScanKind {
    Exclusive,
    Inclusive,
}

crate::wgsl_struct! {
    /// One level's parameters (`ScanParams` in `prefix_sum.wgsl`).
    pub(crate) struct ScanParams {
        count: u32,
        /// 1: inclusive, 0: exclusive.
        inclusive: u32,
        num_blocks: u32,
        /// 1: the level has more than one block, so block offsets are added.
        has_offsets: u32,
    }
}

/// The scan's kernels: reduce_blocks, scan_blocks.
pub(crate) fn kernel_sources() -> [KernelSource; 2] {
    let parts = [WORKGROUP_SCAN_WGSL, PREFIX_SUM_WGSL];
    [
        KernelSource::new("prefix_sum_reduce_blocks", &parts, "reduce_blocks", Defs::PLAIN),
        KernelSource::new("prefix_sum_scan_blocks", &parts, "scan_blocks", Defs::PLAIN),
    ]
}

/// Scratch of one level of the hierarchy: the block totals and their exclusive scan (the block offsets).
struct Level {
    capacity: u32,
    block_sums: wgpu::Buffer,
    scanned_sums: wgpu::Buffer,
}

/// The scan pipelines (built once per [`GpuContext`]) and a growing cache of scratch buffers.
pub struct PrefixSum {
    reduce_blocks: Kernel,
    scan_blocks: Kernel,
    levels: Mutex<Vec<Level>>,
}

impl PrefixSum {
    pub fn new(ctx: &GpuContext) -> PrefixSum {
        let [reduce_blocks, scan_blocks] = kernel_sources().map(|k| Kernel::new(ctx, &k));
        PrefixSum {
            reduce_blocks,
            scan_blocks,
            levels: Mutex::new(Vec::new()),
        }
    }

    /// Records `output[i] = input[0] + … + input[i − 1]` for `i < count`.
    pub fn exclusive(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        count: u32,
    ) -> Result<()> {
        self.record(ctx, encoder, input, output, count, ScanKind::Exclusive)
    }

    /// Records `output[i] = input[0] + … + input[i]` for `i < count`.
    pub fn inclusive(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        count: u32,
    ) -> Result<()> {
        self.record(ctx, encoder, input, output, count, ScanKind::Inclusive)
    }

    /// Records a scan of the first `count` values of `input` into the first `count` values of `output`.
    /// `input` and `output` must be different storage buffers of at least `4·count` bytes; elements past
    /// `count` are neither read nor written. Nothing is recorded when `count` is 0.
    pub fn record(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        count: u32,
        kind: ScanKind,
    ) -> Result<()> {
        if count == 0 {
            return Ok(());
        }
        let bytes = u64::from(count) * 4;
        ctx.check_storage_size(bytes, "prefix sum")?;
        ensure!(
            input != output,
            "prefix sum: input and output must be different buffers"
        );
        ensure!(
            input.size() >= bytes && output.size() >= bytes,
            "prefix sum of {count} values needs {bytes}-byte buffers; got input {} and output {} bytes",
            input.size(),
            output.size()
        );
        let mut levels = self.levels.lock().unwrap_or_else(|e| e.into_inner());
        self.ensure_levels(ctx, &mut levels, count);
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some("prefix_sum"),
            timestamp_writes: None,
        });
        self.record_in_pass(ctx, &mut pass, &levels, input, output, count, kind);
        Ok(())
    }

    /// Grows the scratch cache so that scans of up to `count` values fit.
    fn ensure_levels(&self, ctx: &GpuContext, levels: &mut Vec<Level>, count: u32) {
        let mut n = count;
        let mut depth = 0;
        loop {
            let blocks = n.div_ceil(SCAN_BLOCK);
            if depth == levels.len() || levels[depth].capacity < blocks {
                let level = Level {
                    capacity: blocks,
                    block_sums: ctx.storage_zeroed("prefix_sum_block_sums", u64::from(blocks) * 4),
                    scanned_sums: ctx.storage_zeroed("prefix_sum_scanned_sums", u64::from(blocks) * 4),
                };
                if depth == levels.len() {
                    levels.push(level);
                } else {
                    levels[depth] = level;
                }
            }
            if blocks <= 1 {
                break;
            }
            n = blocks;
            depth += 1;
        }
    }

    /// Records every level of a scan into an open compute pass (used by the radix sort too).
    #[allow(clippy::too_many_arguments)]
    fn record_in_pass(
        &self,
        ctx: &GpuContext,
        pass: &mut wgpu::ComputePass,
        levels: &[Level],
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        count: u32,
        kind: ScanKind,
    ) {
        let blocks = count.div_ceil(SCAN_BLOCK);
        let params = ctx.params_from(
            "prefix_sum_params",
            &ScanParams {
                count,
                inclusive: u32::from(kind == ScanKind::Inclusive),
                num_blocks: blocks,
                has_offsets: u32::from(blocks > 1),
            },
        );
        let level = &levels[0];
        let groups = Workgroups::covering(blocks, 1);
        if blocks > 1 {
            self.reduce_blocks
                .record(ctx, pass, &[input, &level.block_sums, &params], groups);
            self.record_in_pass(
                ctx,
                pass,
                &levels[1..],
                &level.block_sums,
                &level.scanned_sums,
                blocks,
                ScanKind::Exclusive,
            );
        }
        // With one block the offsets are not read; the binding only has to be valid.
        self.scan_blocks
            .record(ctx, pass, &[input, &level.scanned_sums, output, &params], groups);
    }
}

/// The scan scratch for `count` values as the radix sort needs it: grown, locked, and recorded by it.
pub(crate) struct ScanHandle<'a> {
    prefix_sum: &'a PrefixSum,
    levels: std::sync::MutexGuard<'a, Vec<Level>>,
}

impl<'a> ScanHandle<'a> {
    pub(crate) fn new(ctx: &GpuContext, prefix_sum: &'a PrefixSum, count: u32) -> ScanHandle<'a> {
        let mut levels = prefix_sum.levels.lock().unwrap_or_else(|e| e.into_inner());
        prefix_sum.ensure_levels(ctx, &mut levels, count);
        ScanHandle { prefix_sum, levels }
    }

    /// Records an exclusive scan of `count ≥ 1` values (at most the count given to `new`).
    pub(crate) fn exclusive_in_pass(
        &self,
        ctx: &GpuContext,
        pass: &mut wgpu::ComputePass,
        input: &wgpu::Buffer,
        output: &wgpu::Buffer,
        count: u32,
    ) {
        self.prefix_sum
            .record_in_pass(ctx, pass, &self.levels, input, output, count, ScanKind::Exclusive);
    }
}
