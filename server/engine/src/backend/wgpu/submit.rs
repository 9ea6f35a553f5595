//! One submission of a recording with its readback, for the host loop and the kernel lab
//! (the device loop keeps its own staging buffers).

use super::context::Gpu;
use super::pipelines::{OpRecorder, Pipelines};
use crate::error::DeviceFault;

/// What one `submit_and_read` spent and sent: the wait for the device, parameter bytes.
#[derive(Debug, Clone, Copy, Default)]
pub struct SubmitInfo {
    pub wait_started: Option<std::time::Instant>,
    pub wait: std::time::Duration,
    pub param_bytes: u64,
    pub read_bytes: u64,
}

/// Submits what `rec` holds and reads `reads` (buffer, byte offset, bytes) back, in one
/// staging buffer and one wait (bounded by the device timeout). A device fault, before or
/// during the call, is returned (see `context`).
pub fn submit_and_read(
    gpu: &Gpu,
    pipes: &Pipelines,
    rec: OpRecorder,
    reads: &[(&wgpu::Buffer, u64, u64)],
) -> Result<Vec<Vec<u8>>, DeviceFault> {
    submit_and_read_info(gpu, pipes, rec, reads, &mut SubmitInfo::default())
}

/// `submit_and_read`, telling how long it waited and what it uploaded and read.
pub fn submit_and_read_info(
    gpu: &Gpu,
    pipes: &Pipelines,
    mut rec: OpRecorder,
    reads: &[(&wgpu::Buffer, u64, u64)],
    info: &mut SubmitInfo,
) -> Result<Vec<Vec<u8>>, DeviceFault> {
    gpu.check()?;
    let total: u64 = reads.iter().map(|r| r.2.div_ceil(4) * 4).sum();
    let staging = gpu.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("readback"),
        size: total.max(4),
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let mut at = 0;
    let mut spans = Vec::new();
    for &(buf, off, size) in reads {
        rec.copy(buf, off, &staging, at, size.div_ceil(4) * 4);
        spans.push((at as usize, size as usize));
        at += size.div_ceil(4) * 4;
    }
    let mut encoder = gpu
        .device
        .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
    info.param_bytes = rec.encode(gpu, pipes, &mut encoder);
    info.read_bytes = total;
    let index = gpu.queue.submit([encoder.finish()]);
    let slice = staging.slice(..);
    let (mapped_tx, mapped) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = mapped_tx.send(r);
    });
    let waited = std::time::Instant::now();
    info.wait_started = Some(waited);
    let done = gpu.wait(index);
    info.wait = waited.elapsed();
    done?;
    match mapped.try_recv() {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return Err(gpu.fail(format!("mapping the readback buffer: {e}"))),
        Err(_) => {
            return Err(gpu.fail("the readback buffer was not mapped after its submission finished"))
        }
    }
    let view = slice
        .get_mapped_range()
        .map_err(|e| gpu.fail(format!("reading the mapped readback buffer: {e}")))?;
    let out = spans
        .iter()
        .map(|&(a, n)| view[a..a + n].to_vec())
        .collect();
    drop(view);
    staging.unmap();
    gpu.check()?;
    Ok(out)
}

pub fn f32s(bytes: &[u8]) -> Vec<f32> {
    bytemuck::pod_collect_to_vec(bytes)
}

pub fn u32s(bytes: &[u8]) -> Vec<u32> {
    bytemuck::pod_collect_to_vec(bytes)
}
