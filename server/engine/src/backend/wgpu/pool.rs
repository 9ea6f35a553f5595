//! Device buffers for a chunk of scenes, pooled by capacity: a batch takes one set per chunk
//! and gives it back when its results are read (or its encoded scenes are dropped).

use super::context::{Gpu, GpuError};
use super::kernel_params::SPLIT_K;
use super::pipelines::Graph;
use super::Dims;
use crate::error::DeviceFault;
use std::collections::HashMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::{Arc, Mutex, PoisonError};

/// The upload buffer's mapping: unmapped (in use by a submission), being mapped, mapped.
const UNMAPPED: u8 = 0;
const MAPPING: u8 = 1;
const MAPPED: u8 = 2;

/// What a chunk's recording depends on besides its set: scenes, scenes running each round,
/// Pareto repeats, whether elite copies are skipped. Kernel parameters depend on nothing else
/// (per-scene data is uploaded).
pub type GraphKey = (usize, Vec<usize>, usize, bool);

/// Built recordings kept per set; past this many the cache starts over.
const GRAPHS: usize = 16;

/// u32 words per scene in `set.info`: K, M, `w [5]`, `wbar [5]`, padding.
pub const INFO: usize = 16;

/// Words per scene and round in `set.pout`: ranks, crowding, guidance, final, E', elites.
pub fn out_len(n: usize) -> usize {
    4 * n + 2
}

/// Every buffer one chunk of `cap` scenes needs (sizes in floats unless noted).
pub struct Set {
    pub cap: usize,
    sbias_at: usize,
    // Scene inputs and tokens.
    pub ego: wgpu::Buffer,
    pub hist: wgpu::Buffer,
    pub histn: wgpu::Buffer,
    pub image: wgpu::Buffer,
    /// `[H'; F']` per scene, `[cap (M_h + L), d]`.
    pub mem: wgpu::Buffer,
    /// Stage-I layers' `[k; v]` of the memory, then MHCA_S's of the image rows.
    pub skv: wgpu::Buffer,
    pub egoe: wgpu::Buffer,
    /// Job -> scene of this set (u32), for the round's jobs.
    pub rowmap: wgpu::Buffer,
    /// Anchor init's `c_t` per round and scene, `[k_max, cap, d]` (host-computed), then the
    /// ego half of `anchor_init.mlp.0` per scene `[cap, d]` (from the encoding; `sbias_off`).
    pub ctab: wgpu::Buffer,
    /// The critic's `pref_embed(wbar)` per scene, `[cap, d_critic]` (host-computed).
    pub cpref: wgpu::Buffer,
    // One round's activations, `R = cap N P` rows.
    pub anchors: wgpu::Buffer,
    pub eps: wgpu::Buffer,
    /// Stage I's residual stream `X`.
    pub stage1_x: wgpu::Buffer,
    /// A layer norm's output; after stage II, `A_hat` (the critic pools it).
    pub normed: wgpu::Buffer,
    /// An attention's output, before its `W_o`.
    pub attn_out: wgpu::Buffer,
    pub a0: wgpu::Buffer,
    /// Stage II's residual stream `Z`.
    pub stage2_z: wgpu::Buffer,
    /// Fused `[q; k; v]` projections, `3 d` wide.
    pub qkv: wgpu::Buffer,
    pub kva: wgpu::Buffer,
    /// The FFN's hidden layer.
    pub ffn_hidden: wgpu::Buffer,
    /// The split-K slices of the FFN's second product (`kernel_params::SPLIT_K` of them at most), which
    /// the next GEMM adds as it loads them.
    pub ffn_part: wgpu::Buffer,
    pub y1: wgpu::Buffer,
    pub cand: wgpu::Buffer,
    /// The critic's hidden layer.
    pub critic_hidden: wgpu::Buffer,
    /// The gather critic (§5b): the reads and normalised pose of each row, `[R, gather_row]`,
    /// the normalised poses `[R, 3]`, the branch's two hidden layers `[R, d_critic]` (one
    /// float where the model has no gather critic).
    pub gather_rows: wgpu::Buffer,
    pub gather_norm: wgpu::Buffer,
    pub gather_e: wgpu::Buffer,
    pub gather_m: wgpu::Buffer,
    pub rewards: wgpu::Buffer,
    // The device loop: Gumbel noise, per-scene settings, Pareto outputs and round history.
    pub gumbel: wgpu::Buffer,
    pub info: wgpu::Buffer,
    pub pout: wgpu::Buffer,
    pub hist_y1: wgpu::Buffer,
    pub hist_cand: wgpu::Buffer,
    pub hist_anchors: wgpu::Buffer,
    pub hist_rewards: wgpu::Buffer,
    /// Host-visible staging of the device loop's inputs (`MAP_WRITE`), kept mapped between
    /// calls: a call writes straight into it and copies from it on the device.
    pub upload: wgpu::Buffer,
    upload_state: Arc<AtomicU8>,
    /// The device loop's readback staging (`MAP_READ`), reused by every call.
    pub readback: wgpu::Buffer,
    /// The device loop's recordings (parameter blobs, bind groups) by shape.
    graphs: Mutex<HashMap<GraphKey, Arc<Graph>>>,
}

/// Bytes of a set's upload buffer: every input the device loop sends for `cap` scenes.
pub fn upload_bytes(d: &Dims, cap: usize) -> u64 {
    let span = d.n * d.p * 3;
    let per_scene =
        d.l * d.df + d.e + d.mh * 3 + d.dc + 1 + INFO + span + d.k_max * (d.d + span + d.n * d.n);
    (cap * per_scene * 4) as u64
}

/// Bytes of a set's readback buffer: the device loop's history and Pareto outputs.
pub fn readback_bytes(d: &Dims, cap: usize) -> u64 {
    let span = d.n * d.p * 3;
    (d.k_max * cap * (3 * span + d.n * crate::manifest::O + out_len(d.n)) * 4) as u64
}

/// Floats per scene of each buffer, with the name a "does not fit" error reports.
pub fn per_scene(d: &Dims) -> Vec<(&'static str, usize)> {
    let rows = d.n * d.p;
    let mem = d.mh + d.l;
    vec![
        ("image features", d.l * d.df),
        ("memory tokens", mem * d.d),
        ("scene keys/values", (d.n1 * mem + d.l) * 2 * d.d),
        ("activations", rows * d.d),
        ("fused q/k/v", rows * 3 * d.d),
        (
            "stage-I queries, keys and values of A0",
            rows * (1 + 2 * d.n1) * d.d,
        ),
        ("FFN hidden", rows * d.ffn.max(d.d)),
        ("FFN split-K slices", rows * SPLIT_K as usize * d.d),
        ("Gumbel noise", d.k_max * d.n * d.n),
        ("round history and noise", d.k_max * rows * 3),
        ("Pareto outputs", d.k_max * out_len(d.n)),
        ("gather-critic reads", rows * d.gather_row()),
        (
            "gather-critic hidden layers",
            if d.gather.is_some() { rows * d.dc } else { 0 },
        ),
    ]
}

/// The most scenes one set may hold under the adapter's binding limit.
pub fn max_chunk(gpu: &Gpu, d: &Dims) -> Result<usize, GpuError> {
    let limit = gpu.max_binding();
    let (name, floats) = per_scene(d)
        .into_iter()
        .max_by_key(|x| x.1)
        .expect("buffers");
    let chunk = limit / (floats as u64 * 4);
    if chunk == 0 {
        return Err(GpuError(format!(
            "the model does not fit: one scene's {name} take {} bytes, the adapter {} binds at \
             most {limit} bytes per storage buffer",
            floats * 4,
            super::context::describe(&gpu.info)
        )));
    }
    Ok(chunk.min(128) as usize)
}

impl Set {
    /// Where the per-scene ego half of `anchor_init.mlp.0` starts in `ctab` (floats).
    pub fn sbias_off(&self) -> usize {
        self.sbias_at
    }

    fn new(gpu: &Gpu, d: &Dims, cap: usize) -> Set {
        let buf = |floats: usize| {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                // Whole vec4s: the GEMM binds its A as an array of them.
                size: (floats.max(1).next_multiple_of(4) * 4) as u64,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        };
        let (rows, mem) = (cap * d.n * d.p, d.mh + d.l);
        Set {
            cap,
            sbias_at: d.k_max * cap * d.d,
            ego: buf(cap * d.e),
            hist: buf(cap * d.mh * 3),
            histn: buf(cap * d.mh * 3),
            image: buf(cap * d.l * d.df),
            mem: buf(cap * mem * d.d),
            skv: buf(cap * (d.n1 * mem + d.l) * 2 * d.d),
            egoe: buf(cap * d.d),
            rowmap: buf(cap),
            ctab: buf((d.k_max + 1) * cap * d.d),
            cpref: buf(cap * d.dc),
            anchors: buf(rows * 3),
            eps: buf(d.k_max * rows * 3),
            stage1_x: buf(rows * d.d),
            normed: buf(rows * d.d),
            attn_out: buf(rows * d.d),
            a0: buf(rows * d.d),
            stage2_z: buf(rows * d.d),
            qkv: buf(rows * 3 * d.d),
            kva: buf(rows * (1 + 2 * d.n1) * d.d),
            ffn_hidden: buf(rows * d.ffn.max(d.d)),
            ffn_part: buf(rows * SPLIT_K as usize * d.d),
            y1: buf(rows * 3),
            cand: buf(rows * 3),
            critic_hidden: buf(cap * d.n * d.dc),
            gather_rows: buf(rows * d.gather_row()),
            gather_norm: buf(if d.gather.is_some() { rows * 3 } else { 0 }),
            gather_e: buf(if d.gather.is_some() { rows * d.dc } else { 0 }),
            gather_m: buf(if d.gather.is_some() { rows * d.dc } else { 0 }),
            rewards: buf(cap * d.n * 5),
            gumbel: buf(cap * d.k_max * d.n * d.n),
            info: buf(cap * INFO),
            pout: buf(cap * d.k_max * out_len(d.n)),
            hist_y1: buf(d.k_max * rows * 3),
            hist_cand: buf(d.k_max * rows * 3),
            hist_anchors: buf(d.k_max * rows * 3),
            hist_rewards: buf(d.k_max * cap * d.n * 5),
            upload: gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("upload"),
                size: upload_bytes(d, cap),
                usage: wgpu::BufferUsages::MAP_WRITE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: true,
            }),
            upload_state: Arc::new(AtomicU8::new(MAPPED)),
            readback: gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size: readback_bytes(d, cap),
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            graphs: Mutex::default(),
        }
    }

    /// Marks the upload buffer unmapped (the caller has unmapped it for a submission).
    pub fn upload_unmapped(&self) {
        self.upload_state.store(UNMAPPED, Ordering::Release);
    }

    /// Asks for the upload buffer to be mapped again once its submission is done; a later
    /// poll of the device completes it (`upload_ready` waits for it).
    pub fn remap_upload(&self) {
        let state = self.upload_state.clone();
        if state
            .compare_exchange(UNMAPPED, MAPPING, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
        {
            self.upload.map_async(wgpu::MapMode::Write, .., move |r| {
                state.store(if r.is_ok() { MAPPED } else { UNMAPPED }, Ordering::Release);
            });
        }
    }

    /// The upload buffer mapped, mapping it (and waiting) first where needed.
    pub fn upload_ready(&self, gpu: &Gpu) -> Result<(), DeviceFault> {
        if self.upload_state.load(Ordering::Acquire) != MAPPED {
            self.remap_upload();
            gpu.wait_idle()?;
        }
        match self.upload_state.load(Ordering::Acquire) {
            MAPPED => Ok(()),
            _ => Err(gpu.fail("the upload buffer could not be mapped")),
        }
    }

    /// The built recording for `key`, built by `build` where there is none yet.
    pub fn graph(&self, key: GraphKey, build: impl FnOnce() -> Graph) -> (Arc<Graph>, bool) {
        let mut graphs = self.graphs.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(g) = graphs.get(&key) {
            return (g.clone(), false);
        }
        if graphs.len() >= GRAPHS {
            graphs.clear();
        }
        let g = Arc::new(build());
        graphs.insert(key, g.clone());
        (g, true)
    }
}

#[derive(Default)]
pub struct Pool {
    free: Mutex<HashMap<usize, Vec<Set>>>,
}

/// A set on loan; it goes back to the pool when dropped. A set created on a failed device is
/// invalid but harmless: the failure is recorded (see `context`) and the batch that took it
/// returns the fault.
pub struct Lease {
    set: Option<Set>,
    pool: Arc<Pool>,
}

impl std::ops::Deref for Lease {
    type Target = Set;
    fn deref(&self) -> &Set {
        self.set.as_ref().expect("leased set")
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        if let Some(set) = self.set.take() {
            // A poisoned lock only means a panic elsewhere; the free lists stay consistent.
            let mut free = self
                .pool
                .free
                .lock()
                .unwrap_or_else(PoisonError::into_inner);
            free.entry(set.cap).or_default().push(set);
        }
    }
}

impl Pool {
    /// A set for `scenes` scenes; capacities are powers of two up to `max` so few sizes exist.
    pub fn take(pool: &Arc<Pool>, gpu: &Gpu, d: &Dims, scenes: usize, max: usize) -> Lease {
        let cap = scenes.next_power_of_two().min(max).max(scenes);
        let reused = pool
            .free
            .lock()
            .unwrap_or_else(PoisonError::into_inner)
            .get_mut(&cap)
            .and_then(|v| v.pop());
        Lease {
            set: Some(reused.unwrap_or_else(|| Set::new(gpu, d, cap))),
            pool: pool.clone(),
        }
    }
}
