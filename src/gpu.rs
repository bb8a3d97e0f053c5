//! The wgpu device every GPU stage shares, the few buffer helpers they all use, and [`Kernel`], the one
//! way a compute kernel is built and dispatched ([`wgsl`] composes its source).
//!
//! Adapter selection honours `WGPU_BACKEND` / `WGPU_ADAPTER_NAME`. On a machine without a GPU, Mesa's
//! software Vulkan driver (lavapipe) is the adapter; without any adapter the error says how to get one.

pub mod wgsl;

use std::sync::{Arc, Mutex};

use anyhow::{Context, Result, bail};
use wgpu::util::DeviceExt;

/// What to ask of the adapter.
#[derive(Clone, Copy, Debug)]
pub struct GpuOptions {
    /// Use native `atomic<f32>` adds when the adapter has SHADER_FLOAT32_ATOMIC. When false (or when the
    /// adapter lacks it) kernels fall back to a compare-exchange loop on `atomic<u32>`.
    pub float_atomics: bool,
}

impl Default for GpuOptions {
    fn default() -> Self {
        GpuOptions { float_atomics: true }
    }
}

/// A device and queue with the facts about them that kernels need.
#[derive(Clone)]
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub adapter_info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    /// Native `atomic<f32>` add is enabled on the device and chosen.
    pub float_atomics: bool,
    /// Subgroup operations are enabled on the device.
    pub subgroups: bool,
    /// Timestamp queries are enabled on the device.
    pub timestamps: bool,
    /// Where the time goes, when profiling is on (`nvs bench train --profile`).
    profile: Arc<Mutex<Option<Profile>>>,
    _instance: Arc<wgpu::Instance>,
}

/// Wall time per named phase, summed over the profiled work. While profiling, every phase boundary
/// waits for the GPU, so phases no longer overlap.
#[derive(Clone, Debug, Default)]
pub struct Profile {
    pub phases: Vec<(&'static str, f64)>,
    mark: Option<std::time::Instant>,
}

/// How to get the Vulkan driver nvs is tested on: said when no adapter opens, and when wgpu took OpenGL.
const VULKAN_DRIVER_HELP: &str = "install a Vulkan driver (on Debian/Ubuntu without a GPU: \
     `apt-get install mesa-vulkan-drivers libvulkan1`, Mesa's software renderer lavapipe)";

/// The most bytes a readback stages at once.
const READBACK_CHUNK: u64 = 16 << 20;

impl GpuContext {
    /// Opens the default adapter with the default options.
    pub fn new() -> Result<GpuContext> {
        Self::with_options(GpuOptions::default())
    }

    pub fn with_options(options: GpuOptions) -> Result<GpuContext> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| anyhow::anyhow!("no GPU adapter found: {VULKAN_DRIVER_HELP} ({e})"))?;
        let available = adapter.features();
        let wanted = wgpu::Features::SHADER_FLOAT32_ATOMIC
            | wgpu::Features::SUBGROUP
            | wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS;
        let required_features = available & wanted;
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("nvs"),
            required_features,
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .context("the GPU adapter refused to open a device")?;
        Ok(GpuContext {
            adapter_info: adapter.get_info(),
            float_atomics: options.float_atomics
                && required_features.contains(wgpu::Features::SHADER_FLOAT32_ATOMIC),
            subgroups: required_features.contains(wgpu::Features::SUBGROUP),
            timestamps: required_features.contains(wgpu::Features::TIMESTAMP_QUERY),
            limits,
            device,
            queue,
            profile: Arc::new(Mutex::new(None)),
            _instance: Arc::new(instance),
        })
    }

    /// Turns profiling on (an empty profile) or off, returning what was gathered so far.
    pub fn set_profiling(&self, on: bool) -> Option<Profile> {
        let mut p = self.profile.lock().unwrap_or_else(|e| e.into_inner());
        std::mem::replace(&mut *p, on.then(Profile::default))
    }

    fn with_profile(&self, f: impl FnOnce(&mut Profile)) {
        let mut p = self.profile.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(p) = p.as_mut() {
            f(p);
        }
    }

    /// When profiling: waits for the GPU and starts timing the next phase.
    pub fn profile_start(&self) {
        self.with_profile(|p| {
            self.wait();
            p.mark = Some(std::time::Instant::now());
        });
    }

    /// When profiling: waits for the GPU and books the time since the last mark to `phase`.
    pub fn profile_lap(&self, phase: &'static str) {
        self.with_profile(|p| {
            self.wait();
            let now = std::time::Instant::now();
            let seconds = p.mark.map_or(0.0, |m| (now - m).as_secs_f64());
            p.mark = Some(now);
            match p.phases.iter_mut().find(|e| e.0 == phase) {
                Some(e) => e.1 += seconds,
                None => p.phases.push((phase, seconds)),
            }
        });
    }

    /// When profiling: submits `encoder`'s work, books it to `phase` and leaves a fresh encoder.
    pub fn profile_flush(&self, encoder: &mut wgpu::CommandEncoder, phase: &'static str) {
        if self.profile.lock().map(|p| p.is_some()).unwrap_or(false) {
            let done = std::mem::replace(encoder, self.device.create_command_encoder(&Default::default()));
            self.queue.submit([done.finish()]);
            self.profile_lap(phase);
        }
    }

    /// One line naming the adapter, for benches and logs.
    pub fn describe(&self) -> String {
        let i = &self.adapter_info;
        format!(
            "{} ({:?}, {:?}, driver {} {}){}{}",
            i.name,
            i.backend,
            i.device_type,
            i.driver,
            i.driver_info,
            if self.float_atomics {
                ", native f32 atomics"
            } else {
                ", CAS float atomics"
            },
            // wgpu falls back to OpenGL when no Vulkan driver is installed; nvs is tested on Vulkan.
            if i.backend == wgpu::Backend::Gl {
                format!(
                    "; OpenGL, which wgpu picks when no Vulkan driver is installed (nvs is tested on \
                     Vulkan: {VULKAN_DRIVER_HELP})"
                )
            } else {
                String::new()
            }
        )
    }

    /// Fails with a clear message when a buffer of `bytes` cannot be bound as storage on this adapter.
    pub fn check_storage_size(&self, bytes: u64, what: &str) -> Result<()> {
        let max_binding = self.limits.max_storage_buffer_binding_size;
        let max_buffer = self.limits.max_buffer_size;
        if bytes > max_binding || bytes > max_buffer {
            bail!(
                "{what} needs a {bytes}-byte storage buffer, above this adapter's limit \
                 (max_storage_buffer_binding_size = {max_binding}, max_buffer_size = {max_buffer}); \
                 use fewer Gaussians or a smaller image"
            );
        }
        Ok(())
    }

    /// A storage buffer holding `data`, zero-padded to a whole number of vec4s (at least one, so empty
    /// inputs still bind and every buffer can be read as `array<vec4<f32>>`).
    pub fn storage_from<T: bytemuck::Pod>(&self, label: &str, data: &[T]) -> wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let padded_len = bytes.len().max(16).next_multiple_of(16);
        let padded: Vec<u8>;
        let contents = if bytes.len() == padded_len {
            bytes
        } else {
            padded = bytes
                .iter()
                .copied()
                .chain(std::iter::repeat(0))
                .take(padded_len)
                .collect();
            &padded[..]
        };
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        })
    }

    /// A zero-filled storage buffer of `bytes`, rounded up to a whole number of vec4s (at least one).
    pub fn storage_zeroed(&self, label: &str, bytes: u64) -> wgpu::Buffer {
        self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size: bytes.max(16).next_multiple_of(16),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        })
    }

    /// A kernel's parameters (`value`), bound as a read-only storage buffer (`var<storage, read>`).
    ///
    /// Never a uniform buffer: lavapipe specialises a kernel on the values in its uniform buffers and
    /// keeps every specialisation until the device is dropped, so a training step grew the process by
    /// about a megabyte. The test `kernels_bind_no_uniform_buffers` keeps `var<uniform>` out of `shaders/`.
    pub fn params_from<T: bytemuck::Pod>(&self, label: &str, value: &T) -> wgpu::Buffer {
        self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some(label),
            contents: bytemuck::bytes_of(value),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
        })
    }

    /// Copies the first `count` elements of `buffer` back to the CPU (waits for the GPU).
    pub fn read_buffer<T: bytemuck::Pod>(&self, buffer: &wgpu::Buffer, count: usize) -> Vec<T> {
        self.read_buffer_in_chunks(buffer, count, READBACK_CHUNK)
    }

    /// [`GpuContext::read_buffer`] through one staging buffer of at most `chunk` bytes: a staging
    /// buffer of the whole size would stand beside the result, twice a large tensor's bytes at once
    /// (on a CPU adapter both are the process's memory).
    fn read_buffer_in_chunks<T: bytemuck::Pod>(
        &self,
        buffer: &wgpu::Buffer,
        count: usize,
        chunk: u64,
    ) -> Vec<T> {
        let bytes = (count * std::mem::size_of::<T>()) as u64;
        let mut out = vec![T::zeroed(); count];
        if bytes == 0 {
            return out;
        }
        let chunk = chunk.max(1).next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
        let staging = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT).min(chunk),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let target: &mut [u8] = bytemuck::cast_slice_mut(&mut out);
        let mut offset = 0u64;
        while offset < bytes {
            let len = (bytes - offset).min(chunk);
            let copied = len.next_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
            let mut encoder = self.device.create_command_encoder(&Default::default());
            encoder.copy_buffer_to_buffer(buffer, offset, &staging, 0, copied);
            self.queue.submit([encoder.finish()]);
            let slice = staging.slice(..copied);
            slice.map_async(wgpu::MapMode::Read, |r| {
                r.expect("mapping a readback buffer failed")
            });
            self.device
                .poll(wgpu::PollType::wait_indefinitely())
                .expect("the GPU device was lost while waiting for a readback");
            let data = slice
                .get_mapped_range()
                .expect("a mapped readback buffer has a readable range");
            target[offset as usize..(offset + len) as usize].copy_from_slice(&data[..len as usize]);
            drop(data);
            staging.unmap();
            offset += len;
        }
        out
    }

    /// Blocks until all submitted work is done.
    pub fn wait(&self) {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .expect("the GPU device was lost");
    }
}

/// A compute kernel before it is built: its composed WGSL, the entry point, and the [`wgsl::Defs`] it
/// was composed with (which say what the device must support). Each kernel module lists every one it
/// builds, so the tests can validate them all.
#[derive(Clone, Debug)]
pub struct KernelSource {
    pub label: &'static str,
    pub wgsl: String,
    pub entry: &'static str,
    pub defs: wgsl::Defs,
}

impl KernelSource {
    /// `entry` of the WGSL composed from `parts` with `defs`.
    pub fn new(label: &'static str, parts: &[&str], entry: &'static str, defs: wgsl::Defs) -> KernelSource {
        KernelSource {
            label,
            wgsl: wgsl::compose(parts, &defs),
            entry,
            defs,
        }
    }
}

/// A compiled compute kernel. Its buffers are bound to group 0 at bindings 0, 1, 2, … in the order given.
pub struct Kernel {
    label: &'static str,
    pipeline: wgpu::ComputePipeline,
    /// The pipeline's bind group layout, taken once: every dispatch binds against it.
    layout: wgpu::BindGroupLayout,
}

/// How many workgroups a dispatch runs, in x and y.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Workgroups {
    pub x: u32,
    pub y: u32,
}

impl Workgroups {
    /// Enough workgroups of `group_size` invocations for `invocations` (at least one), folded into 2-D past
    /// the 65 535 per-dimension limit; kernels recover their index as `gid.x + gid.y · nwg.x · group_size`.
    pub fn covering(invocations: u32, group_size: u32) -> Workgroups {
        let groups = invocations.div_ceil(group_size).max(1);
        if groups <= 65_535 {
            Workgroups { x: groups, y: 1 }
        } else {
            let y = groups.div_ceil(65_535);
            Workgroups {
                x: groups.div_ceil(y),
                y,
            }
        }
    }

    /// Exactly `x × y` workgroups (one per image tile, say).
    pub fn grid(x: u32, y: u32) -> Workgroups {
        Workgroups { x, y }
    }
}

impl Kernel {
    /// Builds the pipeline of `source` with an automatic layout.
    pub fn new(ctx: &GpuContext, source: &KernelSource) -> Kernel {
        let module = ctx.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(source.label),
            source: wgpu::ShaderSource::Wgsl(source.wgsl.as_str().into()),
        });
        let pipeline = ctx
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(source.label),
                layout: None,
                module: &module,
                entry_point: Some(source.entry),
                compilation_options: Default::default(),
                cache: None,
            });
        Kernel {
            label: source.label,
            layout: pipeline.get_bind_group_layout(0),
            pipeline,
        }
    }

    /// Records one dispatch into an open compute pass, with `buffers` bound in order.
    pub fn record(
        &self,
        ctx: &GpuContext,
        pass: &mut wgpu::ComputePass,
        buffers: &[&wgpu::Buffer],
        groups: Workgroups,
    ) {
        let entries: Vec<wgpu::BindGroupEntry> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.as_entire_binding(),
            })
            .collect();
        let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(self.label),
            layout: &self.layout,
            entries: &entries,
        });
        pass.set_pipeline(&self.pipeline);
        pass.set_bind_group(0, &bind_group, &[]);
        pass.dispatch_workgroups(groups.x, groups.y, 1);
    }

    /// Records one dispatch in a compute pass of its own on `encoder`.
    pub fn dispatch(
        &self,
        ctx: &GpuContext,
        encoder: &mut wgpu::CommandEncoder,
        buffers: &[&wgpu::Buffer],
        groups: Workgroups,
    ) {
        let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
            label: Some(self.label),
            timestamp_writes: None,
        });
        self.record(ctx, &mut pass, buffers, groups);
    }
}

/// Storage buffers kept from one use to the next, so that work repeated every training step (a render's
/// scratch and outputs) does not allocate and free tens of megabytes each time. A request gets the
/// smallest free buffer that fits; when none fits, the largest free one that is too small (most likely the
/// same role's buffer, outgrown) is dropped and a new one made with headroom. Reused buffers keep their
/// old contents: callers clear what they need zeroed.
#[derive(Default)]
pub struct BufferPool {
    free: Mutex<Vec<wgpu::Buffer>>,
}

impl BufferPool {
    /// A storage buffer (STORAGE | COPY_SRC | COPY_DST) of at least `bytes` bytes, not zeroed.
    pub fn take(&self, ctx: &GpuContext, bytes: u64) -> wgpu::Buffer {
        let bytes = bytes.max(16).next_multiple_of(16);
        let mut free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        let fit = (0..free.len())
            .filter(|&i| free[i].size() >= bytes)
            .min_by_key(|&i| free[i].size());
        if let Some(i) = fit {
            return free.swap_remove(i);
        }
        if let Some(i) = (0..free.len()).max_by_key(|&i| free[i].size()) {
            free.swap_remove(i);
        }
        drop(free);
        // A quarter more than asked, so a count that creeps up does not reallocate every time.
        let size = (bytes + bytes / 4)
            .next_multiple_of(256)
            .min(ctx.limits.max_buffer_size.max(bytes));
        ctx.storage_zeroed("pooled", size)
    }

    /// Returns buffers for later requests. Work already queued on them still runs first (queue order).
    pub fn give_back(&self, buffers: impl IntoIterator<Item = wgpu::Buffer>) {
        self.free
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .extend(buffers);
    }

    /// Bytes held by free buffers.
    pub fn free_bytes(&self) -> u64 {
        let free = self.free.lock().unwrap_or_else(|e| e.into_inner());
        free.iter().map(|b| b.size()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn readback_in_chunks_is_the_buffer() {
        let ctx = GpuContext::new().unwrap();
        let values: Vec<u32> = (0..10_003u32).map(|i| i.wrapping_mul(2_654_435_761)).collect();
        let buffer = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("pattern"),
            contents: bytemuck::cast_slice(&values),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
        });
        // Chunks that divide the size, that do not, that are not a multiple of 4, and one of it all.
        for chunk in [4096, 1000, 4 * 10_003, 1 << 20, 998] {
            for count in [10_003, 9_999, 1] {
                let read: Vec<u32> = ctx.read_buffer_in_chunks(&buffer, count, chunk);
                assert_eq!(read, values[..count], "chunk {chunk}, count {count}");
            }
        }
        assert!(ctx.read_buffer::<u32>(&buffer, 0).is_empty());
        let bytes: Vec<u8> = ctx.read_buffer_in_chunks(&buffer, 4 * 10_003 - 2, 1000);
        assert_eq!(bytes, bytemuck::cast_slice::<u32, u8>(&values)[..4 * 10_003 - 2]);
    }

    #[test]
    fn kernels_bind_no_uniform_buffers() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
        let mut checked = 0;
        // shaders/ holds one folder per owner (primitives, render, train).
        let mut folders = vec![dir.clone()];
        while let Some(folder) = folders.pop() {
            for entry in std::fs::read_dir(&folder).expect("shaders/ is readable") {
                let path = entry.expect("a directory entry").path();
                if path.is_dir() {
                    folders.push(path);
                } else if path.extension().is_some_and(|e| e == "wgsl") {
                    let source = std::fs::read_to_string(&path).expect("a WGSL file is readable");
                    assert!(
                        !source.contains("var<uniform>"),
                        "{} binds a uniform buffer; bind parameters as var<storage, read> (see GpuContext::params_from)",
                        path.display()
                    );
                    checked += 1;
                }
            }
        }
        assert!(
            checked > 10,
            "only {checked} WGSL files found in {}",
            dir.display()
        );
    }

    #[test]
    fn dispatch_folds_past_limit() {
        assert_eq!(Workgroups::covering(0, 256), Workgroups::grid(1, 1));
        assert_eq!(
            Workgroups::covering(256 * 65_535, 256),
            Workgroups::grid(65_535, 1)
        );
        let Workgroups { x, y } = Workgroups::covering(256 * 65_536, 256);
        assert!(x <= 65_535 && x * y >= 65_536);
    }
}
