//! The one GPU context: instance, adapter, device and queue, created once and shared by
//! every kernel, test and bench; plus a cache of compiled pipelines keyed by their
//! composed source (one per formation shape).

use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// How to pick an adapter.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct AdapterChoice {
    /// A case-insensitive substring of the adapter name (default: none, pick the best).
    pub name: Option<String>,
    /// Accept a software adapter such as lavapipe (default: false).
    pub allow_software: bool,
}

/// How to get an adapter, for error messages.
pub const NO_ADAPTER_HELP: &str =
    "no usable GPU adapter was found. On Linux without a GPU, install the software \
     Vulkan adapter (`apt-get install mesa-vulkan-drivers`, which provides lavapipe); check with \
     `ensemble adapters`. WGPU_BACKEND (e.g. vulkan, metal, dx12) restricts the backends searched";

/// Instance, adapter, device and queue.
pub struct GpuContext {
    /// The adapter in use.
    pub adapter: wgpu::Adapter,
    /// Its device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// What the adapter says about itself.
    pub info: wgpu::AdapterInfo,
    /// The limits the device was created with (the adapter's own).
    pub limits: wgpu::Limits,
    /// True when the device was created with `SHADER_INT64` (the adapter offers it).
    pub int64: bool,
    /// The Philox multiply chosen for this adapter (by [`GpuContext::set_philox_mul`],
    /// else measured on first use by the engine).
    philox_mul: Mutex<Option<crate::gpu::shaders::PhiloxMul>>,
    /// The probe's seconds per multiply, where the choice was measured.
    philox_timings: Mutex<Vec<(crate::gpu::shaders::PhiloxMul, f64)>>,
    pipelines: Mutex<HashMap<String, Arc<wgpu::ComputePipeline>>>,
}

/// Turns off Mesa's Vulkan device-selection layer (`VK_LAYER_MESA_device_select`, which
/// `mesa-vulkan-drivers` installs as an implicit layer) where there is no desktop session,
/// unless the user configured it. Without `XDG_RUNTIME_DIR` the layer's attempt to ask the
/// Wayland compositor for its GPU prints `error: XDG_RUNTIME_DIR is invalid or not set in
/// the environment.` twice on every run that looks for an adapter (in containers, over
/// ssh, under Slurm), lines that read as this program's errors; without a session the
/// layer has nothing to learn, and the adapter is chosen here by type and `--adapter`.
/// It sets `NODEVICE_SELECT=1`, so call it first thing in `main`, before any thread exists
/// (the environment is not safe to change while other threads read it).
pub fn quiet_device_select_without_session() {
    let session =
        std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| d.to_string_lossy().starts_with('/'));
    let configured = ["NODEVICE_SELECT", "MESA_VK_DEVICE_SELECT", "DRI_PRIME"]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
    if !session && !configured {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    wgpu::Instance::new(desc)
}

fn is_software(info: &wgpu::AdapterInfo) -> bool {
    info.device_type == wgpu::DeviceType::Cpu
}

fn rank(info: &wgpu::AdapterInfo) -> u32 {
    match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Every adapter the instance can see (honouring `WGPU_BACKEND`).
pub fn list_adapters() -> Vec<wgpu::AdapterInfo> {
    let inst = instance();
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    pollster::block_on(inst.enumerate_adapters(backends)).iter().map(|a| a.get_info()).collect()
}

/// A one-line description of an adapter.
pub fn describe_adapter(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} ({:?}, {:?}, driver {} {})",
        info.name, info.device_type, info.backend, info.driver, info.driver_info
    )
}

impl GpuContext {
    /// Picks an adapter and creates its device. With a name, the first adapter whose name
    /// contains it; otherwise the best by type (discrete, integrated, virtual, other, and
    /// software only when allowed). A program that may run without a desktop session
    /// calls [`quiet_device_select_without_session`] first thing in `main`, as the
    /// `ensemble` binary and the bench do, or Mesa's device-select layer prints its own
    /// error lines here.
    pub fn new(choice: &AdapterChoice) -> Result<Self> {
        let inst = instance();
        let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
        let mut adapters = pollster::block_on(inst.enumerate_adapters(backends));
        adapters.sort_by_key(|a| rank(&a.get_info()));
        let seen: Vec<String> = adapters.iter().map(|a| a.get_info().name).collect();
        let adapter = match &choice.name {
            Some(name) => {
                let want = name.to_lowercase();
                let pos =
                    adapters.iter().position(|a| a.get_info().name.to_lowercase().contains(&want));
                match pos {
                    Some(p) => adapters.swap_remove(p),
                    None => {
                        return Err(Error::invalid(
                            "--adapter",
                            format!("no adapter name contains '{name}'"),
                            if seen.is_empty() {
                                "(no adapters found)".to_string()
                            } else {
                                seen.join(", ")
                            },
                        ))
                    }
                }
            }
            None => {
                let pos = adapters
                    .iter()
                    .position(|a| choice.allow_software || !is_software(&a.get_info()));
                match pos {
                    Some(p) => adapters.swap_remove(p),
                    None => {
                        let extra = if seen.is_empty() {
                            String::new()
                        } else {
                            format!(" (software adapters seen: {})", seen.join(", "))
                        };
                        return Err(Error::Gpu(format!("{NO_ADAPTER_HELP}{extra}")));
                    }
                }
            }
        };
        let info = adapter.get_info();
        let limits = adapter.limits();
        let int64 = adapter.features().contains(wgpu::Features::SHADER_INT64);
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("formation-ensemble"),
            required_features: if int64 {
                wgpu::Features::SHADER_INT64
            } else {
                wgpu::Features::empty()
            },
            required_limits: limits.clone(),
            experimental_features: wgpu::ExperimentalFeatures::disabled(),
            memory_hints: wgpu::MemoryHints::Performance,
            trace: wgpu::Trace::Off,
        }))
        .map_err(|e| Error::Gpu(format!("cannot create a device on {}: {e}", info.name)))?;
        Ok(GpuContext {
            adapter,
            device,
            queue,
            info,
            limits,
            int64,
            philox_mul: Mutex::new(None),
            philox_timings: Mutex::new(Vec::new()),
            pipelines: Mutex::new(HashMap::new()),
        })
    }

    /// A one-line description of the adapter in use.
    pub fn describe(&self) -> String {
        describe_adapter(&self.info)
    }

    /// True when the adapter is a software rasterizer (e.g. lavapipe).
    pub fn is_software(&self) -> bool {
        is_software(&self.info)
    }

    /// The Philox multiplies this adapter can run.
    pub fn philox_muls(&self) -> Vec<crate::gpu::shaders::PhiloxMul> {
        use crate::gpu::shaders::PhiloxMul;
        if self.int64 {
            vec![PhiloxMul::Halves, PhiloxMul::Int64]
        } else {
            vec![PhiloxMul::Halves]
        }
    }

    /// The Philox multiply chosen for this adapter, if one was.
    pub fn philox_mul(&self) -> Option<crate::gpu::shaders::PhiloxMul> {
        *self.philox_mul.lock().expect("philox choice")
    }

    /// Fixes the Philox multiply for every later kernel of this context; refuses one the
    /// adapter cannot run.
    pub fn set_philox_mul(&self, mul: crate::gpu::shaders::PhiloxMul) -> Result<()> {
        if !self.philox_muls().contains(&mul) {
            return Err(Error::invalid(
                "philox multiply",
                format!("{} on {}", mul.name(), self.info.name),
                "an adapter with SHADER_INT64 for int64",
            ));
        }
        *self.philox_mul.lock().expect("philox choice") = Some(mul);
        Ok(())
    }

    /// The seconds the probe took with each multiply, where [`crate::gpu::engine::choose_philox_mul`]
    /// measured them (empty where the choice was set, or the adapter has one multiply).
    pub fn philox_timings(&self) -> Vec<(crate::gpu::shaders::PhiloxMul, f64)> {
        self.philox_timings.lock().expect("philox timings").clone()
    }

    /// Records the probe's timings (see [`GpuContext::philox_timings`]).
    pub fn set_philox_timings(&self, timings: Vec<(crate::gpu::shaders::PhiloxMul, f64)>) {
        *self.philox_timings.lock().expect("philox timings") = timings;
    }

    /// Pipelines compiled so far (each distinct source once).
    pub fn cached_pipelines(&self) -> usize {
        self.pipelines.lock().expect("pipeline cache").len()
    }

    /// The compute pipeline of a composed WGSL source, compiled once and cached.
    pub fn pipeline(
        &self,
        label: &str,
        source: &str,
        entry: &str,
    ) -> Result<Arc<wgpu::ComputePipeline>> {
        let key = format!("{entry}\n{source}");
        if let Some(p) = self.pipelines.lock().expect("pipeline cache").get(&key) {
            return Ok(p.clone());
        }
        // Validate with naga first: its messages are clearer than a device error.
        let caps = if self.int64 {
            crate::gpu::shaders::PhiloxMul::Int64.capabilities()
        } else {
            naga::valid::Capabilities::default()
        };
        crate::gpu::shaders::validate_with(source, caps)?;
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = self.device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let pipeline = self.device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(label),
            layout: None,
            module: &module,
            entry_point: Some(entry),
            compilation_options: wgpu::PipelineCompilationOptions::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(Error::Gpu(format!("creating pipeline {label}: {e}")));
        }
        let pipeline = Arc::new(pipeline);
        self.pipelines.lock().expect("pipeline cache").insert(key, pipeline.clone());
        Ok(pipeline)
    }

    /// Blocks until the queue is idle.
    pub fn wait(&self) -> Result<()> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }

    /// Blocks until the submission `index` (and every one before it) has completed and
    /// its callbacks have run; later submissions may still be running.
    pub fn wait_for(&self, index: wgpu::SubmissionIndex) -> Result<()> {
        self.device
            .poll(wgpu::PollType::Wait { submission_index: Some(index), timeout: None })
            .map(|_| ())
            .map_err(|e| Error::Gpu(format!("waiting for the device: {e}")))
    }

    /// Encodes a copy of the first `len` values of `src` into a new host-readable buffer;
    /// after the submit, [`Staged::map`] it.
    pub fn encode_copy_out<T: bytemuck::Pod>(
        &self,
        enc: &mut wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        len: usize,
    ) -> Staged {
        self.encode_copy_ranges_out::<T>(enc, src, &[(0, len)])
    }

    /// Encodes a copy of the ranges `(first value, values)` of `src`, back to back, into a
    /// new host-readable buffer; after the submit, [`Staged::map`] it.
    pub fn encode_copy_ranges_out<T: bytemuck::Pod>(
        &self,
        enc: &mut wgpu::CommandEncoder,
        src: &wgpu::Buffer,
        ranges: &[(usize, usize)],
    ) -> Staged {
        let size = std::mem::size_of::<T>() as u64;
        let bytes = ranges.iter().map(|r| r.1 as u64 * size).sum::<u64>();
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: bytes.max(4),
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let mut at = 0;
        for &(first, len) in ranges.iter().filter(|r| r.1 > 0) {
            enc.copy_buffer_to_buffer(src, first as u64 * size, &buffer, at, len as u64 * size);
            at += len as u64 * size;
        }
        Staged { buffer, bytes, mapped: None }
    }

    /// Copies a storage buffer back to the host.
    pub fn read_buffer<T: bytemuck::Pod>(
        &self,
        buffer: &wgpu::Buffer,
        len: usize,
    ) -> Result<Vec<T>> {
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
        let mut staged = self.encode_copy_out::<T>(&mut enc, buffer, len);
        let index = self.queue.submit([enc.finish()]);
        staged.map();
        self.wait_for(index)?;
        staged.read()
    }

    /// A storage buffer holding `data`.
    pub fn storage_buffer<T: bytemuck::Pod>(
        &self,
        label: &str,
        data: &[T],
        read_back: bool,
    ) -> wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let size = (bytes.len() as u64).max(4).next_multiple_of(4);
        let mut usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        if read_back {
            usage |= wgpu::BufferUsages::COPY_SRC;
        }
        let buffer = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(label),
            size,
            usage,
            mapped_at_creation: false,
        });
        if !bytes.is_empty() {
            self.queue.write_buffer(&buffer, 0, bytes);
        }
        buffer
    }
}

/// A host-readable copy of a device buffer, filled by a submitted copy
/// ([`GpuContext::encode_copy_out`]): mapped with [`Staged::map`] after that submit, read
/// with [`Staged::read`] once it has completed ([`GpuContext::wait_for`]).
pub struct Staged {
    buffer: wgpu::Buffer,
    bytes: u64,
    mapped: Option<std::sync::mpsc::Receiver<std::result::Result<(), wgpu::BufferAsyncError>>>,
}

impl Staged {
    /// Asks for the mapping, which happens when the submission that fills the buffer
    /// completes (a buffer may not be mapped before the submit that uses it).
    pub fn map(&mut self) {
        let (tx, rx) = std::sync::mpsc::channel();
        self.buffer.slice(..).map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.mapped = Some(rx);
    }

    /// The copied values; the filling submission must have completed and been waited for.
    pub fn read<T: bytemuck::Pod>(self) -> Result<Vec<T>> {
        let rx = self
            .mapped
            .as_ref()
            .ok_or_else(|| Error::Gpu("a readback buffer was read before it was mapped".into()))?;
        rx.try_recv()
            .map_err(|_| {
                Error::Gpu("a readback buffer was read before its submission completed".into())
            })?
            .map_err(|e| Error::Gpu(format!("mapping a readback buffer: {e}")))?;
        let view = self
            .buffer
            .slice(..)
            .get_mapped_range()
            .map_err(|e| Error::Gpu(format!("reading a readback buffer: {e}")))?;
        let out = bytemuck::cast_slice::<u8, T>(&view[..self.bytes as usize]).to_vec();
        drop(view);
        self.buffer.unmap();
        Ok(out)
    }
}
