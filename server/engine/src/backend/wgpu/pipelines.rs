//! Compute pipelines (built once at start) and the recorder that turns a list of dispatches
//! into one command encoder: parameters go into one uniform buffer per submission.

use super::context::Gpu;
use super::kernel_params::{GateParams, KernelParams};
pub use super::submit::{f32s, submit_and_read, u32s};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    Gemm,
    Gemm128,
    GemmSmall,
    LayerNorm,
    Attention,
    AttentionBlock,
    NormPose,
    NoiseMix,
    Decode,
    MaxPool,
    Pareto,
    Splice,
    Gather,
    Rows,
    RowsWithin,
    Gate,
}

const ALL: [Kernel; 16] = [
    Kernel::Gemm,
    Kernel::Gemm128,
    Kernel::GemmSmall,
    Kernel::LayerNorm,
    Kernel::Attention,
    Kernel::AttentionBlock,
    Kernel::NormPose,
    Kernel::NoiseMix,
    Kernel::Decode,
    Kernel::MaxPool,
    Kernel::Pareto,
    Kernel::Splice,
    Kernel::Gather,
    Kernel::Rows,
    Kernel::RowsWithin,
    Kernel::Gate,
];

/// A kernel's module source: `kernels/prelude.wgsl` (binding 0 and `load_params`, which every
/// kernel repeated word for word) followed by the kernel's own files, since WGSL has no
/// #include. The two GEMM tiles share `gemm_common.wgsl` (all but the tile constants and `main`).
macro_rules! shader {
    ($($file:literal),+) => {
        concat!(
            include_str!("kernels/prelude.wgsl"),
            $(include_str!(concat!("kernels/", $file))),+
        )
    };
}

/// Bounds checks always; naga's loop bounding off unless `EVADRIVE_WGPU_LOOP_BOUNDING=1` (an
/// A/B switch for a GPU run: both give the same bits).
fn runtime_checks() -> wgpu::ShaderRuntimeChecks {
    let mut checks = wgpu::ShaderRuntimeChecks::checked();
    checks.force_loop_bounding = std::env::var("EVADRIVE_WGPU_LOOP_BOUNDING").as_deref() == Ok("1");
    checks
}

impl Kernel {
    fn source(self) -> (&'static str, &'static str) {
        match self {
            Kernel::Gemm => (shader!("gemm.wgsl", "gemm_common.wgsl"), "main"),
            Kernel::Gemm128 => (shader!("gemm128.wgsl", "gemm_common.wgsl"), "main"),
            Kernel::GemmSmall => (shader!("gemm_small.wgsl", "gemm_common.wgsl"), "main"),
            Kernel::LayerNorm => (shader!("layernorm.wgsl"), "main"),
            Kernel::Attention => (shader!("attention.wgsl"), "main"),
            Kernel::AttentionBlock => (shader!("attention.wgsl"), "by_block"),
            Kernel::NormPose => (shader!("pointwise.wgsl"), "norm_pose"),
            Kernel::NoiseMix => (shader!("pointwise.wgsl"), "noise_mix"),
            Kernel::Decode => (shader!("pointwise.wgsl"), "decode"),
            Kernel::MaxPool => (shader!("pointwise.wgsl"), "maxpool"),
            Kernel::Pareto => (shader!("pareto.wgsl"), "main"),
            Kernel::Splice => (shader!("splice.wgsl"), "main"),
            Kernel::Gather => (shader!("gather.wgsl"), "main"),
            Kernel::Rows => (shader!("rows.wgsl"), "between"),
            Kernel::RowsWithin => (shader!("rows.wgsl"), "within"),
            Kernel::Gate => (shader!("gate.wgsl"), "main"),
        }
    }
}

pub struct Pipelines {
    pipes: Vec<wgpu::ComputePipeline>,
}

impl Pipelines {
    /// `head_dim`: the model's attention head width, compiled into `by_block` as a constant
    /// (`DH` in kernels/attention.wgsl); `None` (the kernel lab) leaves it to the parameters.
    pub fn new(gpu: &Gpu, head_dim: Option<u32>) -> Pipelines {
        let dh_constant: Vec<(&str, f64)> =
            head_dim.map(|d| ("DH", d as f64)).into_iter().collect();
        let pipes = ALL
            .iter()
            .map(|&k| {
                let (src, entry) = k.source();
                let desc = wgpu::ShaderModuleDescriptor {
                    label: Some(entry),
                    source: wgpu::ShaderSource::Wgsl(src.into()),
                };
                // SAFETY: the checks kept are the bounds checks (every index stays clamped to
                // its binding); the one dropped is naga's loop bounding, which only guards
                // against loops that never end. Every loop in kernels/ is a `for` whose bound
                // is a constant or a parameter of a validated shape (all far below 2^31) and
                // whose step is a positive constant (or layernorm.wgsl's `s >>= 1` down to 0),
                // so each ends; no kernel has `loop` or `while`. The bounding's extra counter
                // and branch per loop can spill the GEMM's accumulators on some drivers.
                let module = unsafe {
                    gpu.device
                        .create_shader_module_trusted(desc, runtime_checks())
                };
                gpu.device
                    .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                        label: Some(entry),
                        layout: None,
                        module: &module,
                        entry_point: Some(entry),
                        // Every kernel writes its workgroup memory before reading it.
                        compilation_options: wgpu::PipelineCompilationOptions {
                            constants: if k == Kernel::AttentionBlock {
                                &dh_constant
                            } else {
                                &[]
                            },
                            zero_initialize_workgroup_memory: false,
                        },
                        cache: None,
                    })
            })
            .collect();
        Pipelines { pipes }
    }

    fn get(&self, k: Kernel) -> &wgpu::ComputePipeline {
        &self.pipes[ALL.iter().position(|&x| x == k).expect("kernel")]
    }
}

enum Op {
    Dispatch {
        kernel: Kernel,
        params: Vec<u32>,
        bufs: Vec<wgpu::Buffer>,
        groups: u32,
        /// Gated: its workgroup counts are indirect arguments `gated` of the graph's `args`.
        gated: Option<u32>,
        /// A gate: the graph's `args` binds after `bufs`.
        gate: bool,
    },
    Copy {
        src: wgpu::Buffer,
        src_off: u64,
        dst: wgpu::Buffer,
        dst_off: u64,
        size: u64,
    },
}

/// Dispatches and copies in submission order.
#[derive(Default)]
pub struct OpRecorder {
    ops: Vec<Op>,
    /// Nominal workgroup counts of each gated dispatch, in order.
    nominal: Vec<[u32; 3]>,
    /// The open gate: its operation and first gated dispatch.
    open: Option<(usize, u32)>,
    /// Encode every dispatch with zero workgroups (the benchmark's host-only mode: all the
    /// host work of a call, none of the device's arithmetic).
    pub skip_compute: bool,
}

/// Dispatches, compute passes (runs of consecutive dispatches, which `encode` puts in one
/// pass) and buffer copies (each ends a pass) among a span of recorded operations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OpCounts {
    pub dispatches: usize,
    pub passes: usize,
    pub copies: usize,
}

/// `groups` workgroups as a 2-D grid within the 65535-per-dimension limit; kernels read
/// their linear index as `x + y * num_workgroups.x`.
fn grid(groups: u32) -> (u32, u32) {
    let x = groups.clamp(1, 65535);
    (x, groups.div_ceil(x).max(1))
}

impl OpRecorder {
    /// `bufs` bind to 1.. in order; `params` to binding 0.
    pub fn dispatch(
        &mut self,
        kernel: Kernel,
        params: Vec<u32>,
        bufs: &[&wgpu::Buffer],
        groups: u32,
    ) {
        if groups == 0 {
            return;
        }
        let gated = self.open.map(|_| {
            let (x, y) = grid(groups);
            self.nominal.push([x, y, 1]);
            self.nominal.len() as u32 - 1
        });
        self.ops.push(Op::Dispatch {
            kernel,
            params,
            bufs: bufs.iter().map(|&b| b.clone()).collect(),
            groups,
            gated,
            gate: false,
        });
    }

    /// Opens a gate (`kernels/gate.wgsl` with `params`, reading `pout`): the dispatches
    /// recorded until `close_gate` are indirect, their workgroup counts written by the gate
    /// on the device each time the graph runs (their nominal counts, or zeros).
    pub fn open_gate(&mut self, params: GateParams, pout: &wgpu::Buffer) {
        assert!(self.open.is_none(), "gates do not nest");
        self.open = Some((self.ops.len(), self.nominal.len() as u32));
        self.ops.push(Op::Dispatch {
            kernel: Kernel::Gate,
            params: params.words(),
            bufs: vec![pout.clone()],
            groups: 1,
            gated: None,
            gate: true,
        });
    }

    /// Closes the open gate: it covers the dispatches recorded since `open_gate`.
    pub fn close_gate(&mut self) {
        let (op, first) = self.open.take().expect("an open gate");
        let count = self.nominal.len() as u32 - first;
        if let Some(Op::Dispatch { params, .. }) = self.ops.get_mut(op) {
            let mut p: GateParams = bytemuck::pod_read_unaligned(bytemuck::cast_slice(params));
            (p.first, p.count) = (first, count);
            *params = p.words();
        }
    }

    /// Bytes `[src_off, src_off + size)` of `src` to `dst_off` of `dst`.
    pub fn copy(
        &mut self,
        src: &wgpu::Buffer,
        src_off: u64,
        dst: &wgpu::Buffer,
        dst_off: u64,
        size: u64,
    ) {
        if size > 0 {
            self.ops.push(Op::Copy {
                src: src.clone(),
                src_off,
                dst: dst.clone(),
                dst_off,
                size,
            });
        }
    }

    /// Operations recorded so far (a mark for `counts`).
    pub fn mark(&self) -> usize {
        self.ops.len()
    }

    /// Dispatches and passes among operations `range` (marks); a pass is counted where it
    /// starts.
    pub fn counts(&self, range: std::ops::Range<usize>) -> OpCounts {
        let mut c = OpCounts::default();
        for i in range {
            match self.ops.get(i) {
                Some(Op::Dispatch { .. }) => {
                    c.dispatches += 1;
                    if i == 0 || !matches!(self.ops.get(i - 1), Some(Op::Dispatch { .. })) {
                        c.passes += 1;
                    }
                }
                Some(Op::Copy { .. }) => c.copies += 1,
                None => {}
            }
        }
        c
    }

    /// Everything recorded, encoded into `encoder`; returns the parameter bytes uploaded.
    pub fn encode(self, gpu: &Gpu, pipes: &Pipelines, encoder: &mut wgpu::CommandEncoder) -> u64 {
        let skip = self.skip_compute;
        let graph = self.build(gpu, pipes);
        graph.encode(pipes, encoder, skip);
        graph.param_bytes
    }

    /// The recording with its parameter buffer (uploaded here) and bind groups, to be encoded
    /// any number of times (`Graph::encode`) while the buffers it names live.
    pub fn build(self, gpu: &Gpu, pipes: &Pipelines) -> Graph {
        assert!(self.open.is_none(), "a gate left open");
        let align = gpu.limits.min_uniform_buffer_offset_alignment.max(16) as usize;
        let mut blob: Vec<u8> = Vec::new();
        let mut offsets = Vec::new();
        for op in &self.ops {
            if let Op::Dispatch { params, .. } = op {
                offsets.push(blob.len());
                let mut p = params.clone();
                p.resize(p.len().div_ceil(4) * 4, 0);
                blob.extend(p.iter().flat_map(|v| v.to_le_bytes()));
                blob.resize(blob.len().div_ceil(align) * align, 0);
            }
        }
        if blob.is_empty() {
            blob.resize(align, 0);
        }
        // Not `create_buffer_init`: it panics on a lost device, where this records the fault
        // (see `context`) and lets the batch return it.
        let ubuf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("params"),
            size: blob.len() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        gpu.queue.write_buffer(&ubuf, 0, &blob);
        let param_bytes = blob.len() as u64;
        // Per gated dispatch: live indirect arguments (the gate writes them), then nominal.
        let args = (!self.nominal.is_empty()).then(|| {
            let words: Vec<u32> = self
                .nominal
                .iter()
                .flat_map(|n| [0, 0, 0, n[0], n[1], n[2]])
                .collect();
            let buf = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("indirect args"),
                size: (words.len() * 4) as u64,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::INDIRECT
                    | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            });
            gpu.queue
                .write_buffer(&buf, 0, bytemuck::cast_slice(&words));
            buf
        });
        let mut groups = Vec::new();
        let mut di = 0;
        for op in &self.ops {
            if let Op::Dispatch {
                kernel,
                params,
                bufs,
                gate,
                ..
            } = op
            {
                let size = (params.len().div_ceil(4) * 16) as u64;
                let mut entries = vec![wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &ubuf,
                        offset: offsets[di] as u64,
                        size: wgpu::BufferSize::new(size),
                    }),
                }];
                let gate_args = gate.then(|| args.as_ref().expect("gated dispatches"));
                for (i, b) in bufs.iter().chain(gate_args).enumerate() {
                    entries.push(wgpu::BindGroupEntry {
                        binding: i as u32 + 1,
                        resource: b.as_entire_binding(),
                    });
                }
                let layout = pipes.get(*kernel).get_bind_group_layout(0);
                groups.push(gpu.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: None,
                    layout: &layout,
                    entries: &entries,
                }));
                di += 1;
            }
        }
        Graph {
            ops: self.ops,
            _ubuf: ubuf,
            args,
            groups,
            param_bytes,
            encode_ops: OpCounts::default(),
            round_ops: Vec::new(),
        }
    }
}

/// A built recording: operations, their parameter buffer and bind groups.
pub struct Graph {
    ops: Vec<Op>,
    _ubuf: wgpu::Buffer,
    /// The gated dispatches' indirect arguments, if any.
    args: Option<wgpu::Buffer>,
    groups: Vec<wgpu::BindGroup>,
    /// Bytes of kernel parameters uploaded when it was built.
    pub param_bytes: u64,
    /// The device loop's: dispatches and passes of the scene encoding and of each round.
    pub encode_ops: OpCounts,
    pub round_ops: Vec<OpCounts>,
}

impl Graph {
    /// The operations into `encoder`: consecutive dispatches share one compute pass; with
    /// `skip_compute` every dispatch has zero workgroups.
    pub fn encode(&self, pipes: &Pipelines, encoder: &mut wgpu::CommandEncoder, skip: bool) {
        let mut gi = 0;
        let mut i = 0;
        while i < self.ops.len() {
            match &self.ops[i] {
                Op::Copy {
                    src,
                    src_off,
                    dst,
                    dst_off,
                    size,
                } => {
                    encoder.copy_buffer_to_buffer(src, *src_off, dst, *dst_off, *size);
                    i += 1;
                }
                Op::Dispatch { .. } => {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: None,
                        timestamp_writes: None,
                    });
                    while let Some(Op::Dispatch {
                        kernel,
                        groups: n,
                        gated,
                        ..
                    }) = self.ops.get(i)
                    {
                        pass.set_pipeline(pipes.get(*kernel));
                        pass.set_bind_group(0, &self.groups[gi], &[]);
                        let (x, y) = grid(*n);
                        match (skip, gated, &self.args) {
                            (true, ..) => pass.dispatch_workgroups(0, 1, 1),
                            (false, Some(s), Some(args)) => {
                                pass.dispatch_workgroups_indirect(args, u64::from(*s) * 24)
                            }
                            _ => pass.dispatch_workgroups(x, y, 1),
                        }
                        gi += 1;
                        i += 1;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What makes dropping naga's loop bounding safe (`Pipelines::new`): no kernel has a `loop`
    /// or `while`, and every `for` steps by a positive amount (`++`, `+= C`) or halves down to
    /// zero (`>>= 1u` with `> 0u`). A new kernel that breaks this fails here.
    #[test]
    fn every_kernel_loop_ends() {
        for k in ALL {
            let (src, _) = k.source();
            for line in src.lines().map(str::trim).filter(|l| !l.starts_with("//")) {
                let code = line.split("//").next().unwrap_or("");
                let words: Vec<&str> = code
                    .split(|c: char| !c.is_alphanumeric() && c != '_')
                    .collect();
                assert!(
                    !words.contains(&"loop") && !words.contains(&"while"),
                    "{k:?}: {line}"
                );
                let Some(at) = code.find("for (") else {
                    continue;
                };
                let header = &code[at..code[at..].find(')').map_or(code.len(), |e| at + e)];
                let step = header.rsplit(';').next().unwrap_or("").trim();
                // A literal above 0, a module constant (BK: 16 or 8), or attention's `split`,
                // which is `max(1u, ...)`.
                let positive = |c: &str| {
                    c.trim_end_matches('u').parse::<u32>().is_ok_and(|c| c > 0)
                        || c.chars().all(|ch| ch.is_ascii_uppercase())
                        || (c == "split" && src.contains("let split = max(1u,"))
                };
                let constant_step = step
                    .split_once("+=")
                    .is_some_and(|(_, c)| positive(c.trim()));
                let ok = step.ends_with("++")
                    || constant_step
                    || (step.ends_with(">>= 1u") && header.contains("> 0u"));
                assert!(
                    ok,
                    "{k:?}: a loop whose step is not a positive constant: {line}"
                );
            }
        }
    }
}
