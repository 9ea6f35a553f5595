//! The device: adapter choice, limits, and the errors a model that does not fit gets.

use std::fmt;

/// Why the wgpu backend could not start.
#[derive(Debug, Clone)]
pub struct GpuError(pub String);

impl fmt::Display for GpuError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "wgpu backend: {}", self.0)
    }
}

impl std::error::Error for GpuError {}

/// What adapters to accept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AdapterPolicy {
    /// Any Vulkan adapter, a CPU one (lavapipe) included.
    Any,
    /// Only a discrete or integrated GPU.
    Hardware,
}

pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
}

fn instance() -> wgpu::Instance {
    wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends: wgpu::Backends::VULKAN,
        flags: wgpu::InstanceFlags::empty(),
        ..wgpu::InstanceDescriptor::new_without_display_handle()
    })
}

fn is_hardware(info: &wgpu::AdapterInfo) -> bool {
    matches!(
        info.device_type,
        wgpu::DeviceType::DiscreteGpu | wgpu::DeviceType::IntegratedGpu
    )
}

/// The adapter to use: a discrete GPU first, then an integrated one, then (for `Any`) the rest.
fn pick(policy: AdapterPolicy) -> Option<wgpu::Adapter> {
    let adapters = pollster::block_on(instance().enumerate_adapters(wgpu::Backends::VULKAN));
    let rank = |a: &wgpu::Adapter| match a.get_info().device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    adapters
        .into_iter()
        .filter(|a| policy == AdapterPolicy::Any || is_hardware(&a.get_info()))
        .min_by_key(rank)
}

/// The adapter a backend of this policy would use, if any (no device is created).
pub fn probe(policy: AdapterPolicy) -> Option<wgpu::AdapterInfo> {
    pick(policy).map(|a| a.get_info())
}

/// A one-line description for logs and metric labels, e.g. `NVIDIA H100 (DiscreteGpu, Vulkan)`.
pub fn describe(info: &wgpu::AdapterInfo) -> String {
    format!("{} ({:?}, {:?})", info.name, info.device_type, info.backend)
}

impl Gpu {
    /// A device with the adapter's own limits (not wgpu's conservative defaults), so large
    /// buffers and workgroup memory are available where the hardware has them.
    pub fn new(policy: AdapterPolicy) -> Result<Gpu, GpuError> {
        let adapter = pick(policy).ok_or_else(|| {
            GpuError(match policy {
                AdapterPolicy::Any => {
                    "no Vulkan adapter (install mesa-vulkan-drivers for lavapipe)".into()
                }
                AdapterPolicy::Hardware => "no hardware Vulkan adapter".into(),
            })
        })?;
        let info = adapter.get_info();
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("evadrive"),
            required_features: wgpu::Features::empty(),
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(|e| GpuError(format!("{}: request_device: {e}", describe(&info))))?;
        Ok(Gpu {
            device,
            queue,
            info,
            limits,
        })
    }

    /// Largest buffer a single storage binding may cover, in bytes.
    pub fn max_binding(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }
}
