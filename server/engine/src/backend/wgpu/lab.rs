//! Single kernels on host data, for the per-kernel tests (`tests/wgpu_kernels.rs`) and the
//! benchmark's FP32 GEMM rate: each call uploads, runs one dispatch and reads the result.

use super::context::{AdapterPolicy, Gpu, GpuError};
use super::kernel_params::{KernelParams, ParetoParams};
use super::ops::{self, AttnShape, Extra, Kv, Mat, SharedKv};
use super::pipelines::{f32s, submit_and_read, u32s, Kernel, OpRecorder, Pipelines};
use super::weights::{Lin, Ln};
use wgpu::util::DeviceExt;

pub struct KernelLab {
    pub gpu: Gpu,
    pipes: Pipelines,
}

/// An operand: data, float offset of element 0, row stride.
pub struct Operand<'a> {
    pub data: &'a [f32],
    pub off: usize,
    pub ld: usize,
}

impl KernelLab {
    pub fn new() -> Result<KernelLab, GpuError> {
        KernelLab::with_policy(AdapterPolicy::Any)
    }

    /// On an adapter of `policy` (the benchmark's, so it times the same device).
    pub fn with_policy(policy: AdapterPolicy) -> Result<KernelLab, GpuError> {
        let gpu = Gpu::new(policy)?;
        let pipes = Pipelines::new(&gpu, None);
        Ok(KernelLab { gpu, pipes })
    }

    pub fn buffer<T: bytemuck::Pod>(&self, data: &[T]) -> wgpu::Buffer {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let mut v = bytes.to_vec();
        // Whole vec4s, as the pool's buffers (the GEMM binds A and W as vec4 arrays).
        v.resize(v.len().max(16).next_multiple_of(16), 0);
        self.gpu
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: None,
                contents: &v,
                usage: wgpu::BufferUsages::STORAGE
                    | wgpu::BufferUsages::COPY_SRC
                    | wgpu::BufferUsages::COPY_DST,
            })
    }

    /// The first `floats` floats of `out` after `rec` (buffers are padded to whole vec4s).
    fn run(&self, rec: OpRecorder, out: &wgpu::Buffer, floats: usize) -> Vec<f32> {
        f32s(&self.read(rec, &[(out, 0, (floats * 4) as u64)])[0])
    }

    /// `submit_and_read`; a device fault fails the test or benchmark that uses the lab.
    fn read(&self, rec: OpRecorder, reads: &[(&wgpu::Buffer, u64, u64)]) -> Vec<Vec<u8>> {
        submit_and_read(&self.gpu, &self.pipes, rec, reads).unwrap_or_else(|e| panic!("{e}"))
    }

    /// `c = epilogue(a W^T + b)` with the 8-, 64- or 128-wide tile kernel, `W [n, k]` as PyTorch stores
    /// it; `c` holds the initial output (read when `flags` has ACCUMULATE); `extra` = (table,
    /// div, modulo).
    #[allow(clippy::too_many_arguments)]
    pub fn gemm(
        &self,
        tile: u32,
        rows: usize,
        a: Operand<'_>,
        w: &[f32],
        bias: &[f32],
        c: Operand<'_>,
        flags: u32,
        extra: Option<(&[f32], usize, usize)>,
    ) -> Vec<f32> {
        let (n, k) = (bias.len(), w.len() / bias.len());
        let mut blob = transposed(w, n, k);
        blob.extend_from_slice(bias);
        let wb = self.buffer(&blob);
        let lin = Lin {
            w: 0,
            b: (k * n) as u32,
            n_in: k as u32,
            n_out: n as u32,
        };
        let (ab, cb) = (self.buffer(a.data), self.buffer(c.data));
        let xb = extra.map(|x| self.buffer(x.0));
        let ex = match (&xb, extra) {
            (Some(buf), Some((_, div, modulo))) => Extra::Cyclic {
                buf,
                off: 0,
                div: div as u32,
                modulo: modulo as u32,
            },
            _ => Extra::None,
        };
        let map = self.buffer(&[0u32]);
        let mut rec = OpRecorder::default();
        ops::gemm_full(
            &mut rec,
            &wb,
            &map,
            lin,
            rows,
            Mat::at(&ab, a.off, a.ld),
            Mat::at(&cb, c.off, c.ld),
            flags,
            ex,
            ops::Prologue::default(),
            tile,
        );
        self.run(rec, &cb, c.data.len())
    }

    /// `gemm` (no extra vector) with an A prologue: the layer norm (gamma, beta, eps) of each
    /// A row, for the output columns before `ln_cols` (0: all), the normalised A also written
    /// out (returned second, `rows x k`); or the max over `pool` consecutive A rows.
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_prologue(
        &self,
        tile: u32,
        rows: usize,
        a: Operand<'_>,
        w: &[f32],
        bias: &[f32],
        flags: u32,
        ln: Option<(&[f32], &[f32], f32)>,
        ln_cols: usize,
        pool: Option<usize>,
    ) -> (Vec<f32>, Vec<f32>) {
        let (n, k) = (bias.len(), w.len() / bias.len());
        let mut blob = transposed(w, n, k);
        blob.extend_from_slice(bias);
        let ln = ln.map(|(g, b, eps)| {
            let at = blob.len() as u32;
            blob.extend_from_slice(g);
            blob.extend_from_slice(b);
            (
                Ln {
                    g: at,
                    b: at + k as u32,
                },
                eps,
            )
        });
        let wb = self.buffer(&blob);
        let lin = Lin {
            w: 0,
            b: (k * n) as u32,
            n_in: k as u32,
            n_out: n as u32,
        };
        let ab = self.buffer(a.data);
        let cb = self.buffer(&vec![0.0f32; rows * n]);
        let out = self.buffer(&vec![0.0f32; rows * k]);
        let map = self.buffer(&[0u32]);
        let mut rec = OpRecorder::default();
        ops::gemm_full(
            &mut rec,
            &wb,
            &map,
            lin,
            rows,
            Mat::at(&ab, a.off, a.ld),
            Mat::at(&cb, 0, n),
            flags,
            Extra::None,
            ops::Prologue {
                ln,
                ln_cols: if ln.is_some() { ln_cols as u32 } else { 0 },
                write: ln.is_some().then(|| Mat::at(&out, 0, k)),
                pool,
                ..Default::default()
            },
            tile,
        );
        let (cl, ol) = ((rows * n * 4) as u64, (rows * k * 4) as u64);
        let got = self.read(rec, &[(&cb, 0, cl), (&out, 0, ol)]);
        (f32s(&got[0]), f32s(&got[1]))
    }

    /// Split-K as the FFN's second product runs it: `x = resid + a W^T + b` (`a [rows, k]`,
    /// `W [n, k]`) written as `ops::split_k(k)` slices, then `y = relu(norm(x) W2^T + b2)`
    /// (`W2 [n2, n]`, the layer norm's gamma, beta and eps) from the slices, with `x` written
    /// back whole on the way. Returns `(y, x)`.
    #[allow(clippy::too_many_arguments)]
    pub fn gemm_split(
        &self,
        tile: u32,
        rows: usize,
        a: &[f32],
        (w, b): (&[f32], &[f32]),
        resid: &[f32],
        (w2, b2): (&[f32], &[f32]),
        (g, beta, eps): (&[f32], &[f32], f32),
    ) -> (Vec<f32>, Vec<f32>) {
        let (n, k) = (b.len(), w.len() / b.len());
        let n2 = b2.len();
        let mut blob: Vec<f32> = Vec::new();
        let mut push = |v: &[f32]| {
            blob.resize(blob.len().next_multiple_of(4), 0.0);
            let at = blob.len() as u32;
            blob.extend_from_slice(v);
            at
        };
        let lin1 = Lin {
            w: push(&transposed(w, n, k)),
            b: push(b),
            n_in: k as u32,
            n_out: n as u32,
        };
        let lin2 = Lin {
            w: push(&transposed(w2, n2, n)),
            b: push(b2),
            n_in: n as u32,
            n_out: n2 as u32,
        };
        let ln = Ln {
            g: push(g),
            b: push(beta),
        };
        let wb = self.buffer(&blob);
        let (ab, rb) = (self.buffer(a), self.buffer(resid));
        let part = self.buffer(&vec![
            0.0f32;
            rows * n * super::kernel_params::SPLIT_K as usize
        ]);
        let (yb, xb) = (
            self.buffer(&vec![0.0f32; rows * n2]),
            self.buffer(&vec![0.0f32; rows * n]),
        );
        let map = self.buffer(&[0u32]);
        let (_, nz) = ops::split_k(k as u32);
        let slices = Mat::at(&part, 0, n).slices(nz, rows * n);
        let mut rec = OpRecorder::default();
        let resid = Extra::Resid { buf: &rb, off: 0 };
        let none = ops::Prologue::default();
        let a = Mat::at(&ab, 0, k);
        ops::gemm_full(
            &mut rec, &wb, &map, lin1, rows, a, slices, 0, resid, none, tile,
        );
        let pro = ops::Prologue {
            ln: Some((ln, eps)),
            write_raw: Some(Mat::at(&xb, 0, n)),
            ..Default::default()
        };
        let y = Mat::at(&yb, 0, n2);
        ops::gemm_full(
            &mut rec,
            &wb,
            &map,
            lin2,
            rows,
            slices,
            y,
            ops::RELU,
            Extra::None,
            pro,
            tile,
        );
        let got = self.read(
            rec,
            &[
                (&yb, 0, (rows * n2 * 4) as u64),
                (&xb, 0, (rows * n * 4) as u64),
            ],
        );
        (f32s(&got[0]), f32s(&got[1]))
    }

    pub fn layer_norm(&self, x: &[f32], d: usize, g: &[f32], b: &[f32], eps: f32) -> Vec<f32> {
        let mut blob = g.to_vec();
        blob.extend_from_slice(b);
        let wb = self.buffer(&blob);
        let (xb, yb) = (self.buffer(x), self.buffer(&vec![0.0f32; x.len()]));
        let mut rec = OpRecorder::default();
        let ln = Ln { g: 0, b: d as u32 };
        ops::layer_norm(&mut rec, &wb, ln, x.len() / d, d, eps, (&xb, 0), (&yb, 0));
        self.run(rec, &yb, x.len())
    }

    /// Attention with `q [rows, heads dh]`, local `[k; v]` rows `[rows, 2 d]` (own `poses`
    /// rows per candidate, optionally causal) and shared `[k; v]` `[scenes len, 2 d]`, scene of
    /// candidate block `b` = `rowmap[b]` (blocks of `div` rows).
    #[allow(clippy::too_many_arguments)]
    pub fn attention(
        &self,
        shape: AttnShape,
        q: &[f32],
        local: Option<(&[f32], bool)>,
        shared: Option<(&[f32], usize)>,
        rowmap: &[u32],
        div: usize,
    ) -> Vec<f32> {
        let d = shape.heads * shape.dh;
        let qb = self.buffer(q);
        let lb = local.map(|l| self.buffer(l.0));
        let sb = shared.map(|s| self.buffer(s.0));
        let map = self.buffer(rowmap);
        let ob = self.buffer(&vec![0.0f32; shape.rows * d]);
        let kv = |buf| Kv {
            buf,
            k_off: 0,
            v_off: d,
            ld: 2 * d,
        };
        let mut rec = OpRecorder::default();
        ops::attention(
            &mut rec,
            &map,
            &shape,
            Mat::at(&qb, 0, d),
            lb.as_ref().map(|b| (kv(b), local.unwrap().1)),
            sb.as_ref().map(|b| SharedKv {
                kv: kv(b),
                len: shared.unwrap().1,
                scene: shared.unwrap().1 * 2 * d,
                div,
            }),
            Mat::at(&ob, 0, d),
        );
        self.run(rec, &ob, shape.rows * d)
    }

    /// The gather critic's reads (`kernels/gather.wgsl`) of `jobs` jobs' poses `traj [jobs N P, 3]`
    /// (metric, from float `t_off`), job `j` reading scene `rowmap[j]` of `image [scenes, L, D_f]`:
    /// (rows `[jobs N P, Shape::gather_row]`, normalised poses `[jobs N P, 3]`).
    pub fn gather(
        &self,
        d: &crate::shape::Shape,
        traj: (&[f32], usize),
        image: &[f32],
        rowmap: &[u32],
    ) -> (Vec<f32>, Vec<f32>) {
        let g = d.gather.as_ref().expect("a gather model");
        let jobs = rowmap.len();
        let rows = jobs * d.n * d.p;
        let points: Vec<f32> = g.points.iter().flat_map(|q| q.map(|v| v as f32)).collect();
        let (tb, ib, wb, mb) = (
            self.buffer(traj.0),
            self.buffer(image),
            self.buffer(&points),
            self.buffer(rowmap),
        );
        // NaN-filled outputs: every float the kernel owns must be written.
        let rb = self.buffer(&vec![f32::NAN; rows * d.gather_row()]);
        let nb = self.buffer(&vec![f32::NAN; rows * 3]);
        let mut rec = OpRecorder::default();
        ops::gather(
            &mut rec,
            d,
            g,
            (jobs, d.n),
            (&tb, traj.1),
            &ib,
            &wb,
            0,
            &mb,
            &rb,
            &nb,
        );
        let out = self.read(
            rec,
            &[
                (&rb, 0, (rows * d.gather_row() * 4) as u64),
                (&nb, 0, (rows * 3 * 4) as u64),
            ],
        );
        (f32s(&out[0]), f32s(&out[1]))
    }

    /// `v[c, j] = max_p a[c, p, j]`.
    pub fn maxpool(&self, a: &[f32], poses: usize, d: usize) -> Vec<f32> {
        let ab = self.buffer(a);
        let yb = self.buffer(&vec![0.0f32; a.len() / poses]);
        let mut rec = OpRecorder::default();
        let n = a.len() / poses;
        ops::pointwise(
            &mut rec,
            Kernel::MaxPool,
            n,
            (&ab, 0),
            (&ab, 0),
            (&yb, 0),
            [poses as u32, d as u32],
            [0.0; 4],
            [0.0; 4],
        );
        self.run(rec, &yb, n)
    }

    /// The Pareto kernel on rewards `[scenes, n, 5]` for the last round of K = 1 (no guidance):
    /// per scene (ranks, crowding by candidate index, final index for weights `w`).
    pub fn pareto(&self, rewards: &[f32], n: usize, w: [f32; 5]) -> Vec<(Vec<u32>, Vec<f32>, u32)> {
        let scenes = rewards.len() / (n * 5);
        let info: Vec<u32> = (0..scenes)
            .flat_map(|_| {
                let mut v = vec![1u32, 1];
                v.extend(w.iter().map(|x| x.to_bits()));
                v.resize(super::pool::INFO, 0);
                v
            })
            .collect();
        let (rb, ib) = (self.buffer(rewards), self.buffer(&info));
        let dummy = self.buffer(&vec![0.0f32; n * n]);
        let anchors = self.buffer(&[0.0f32]);
        let ol = super::pool::out_len(n);
        let pout = self.buffer(&vec![0u32; scenes * ol]);
        let params = ParetoParams {
            n: n as u32,
            poses: 1,
            round: 0,
            k_max: 1,
            jobs: scenes as u32,
            tau: 1.0,
            inf_bits: f32::INFINITY.to_bits(),
            stride: scenes as u32,
            n_elite: 0,
            elitist: 0,
            tau_w: 1.0,
            anchors_off: 0,
            r_off: 0,
            c_off: 0,
            _p0: 0,
            _p1: 0,
        };
        let mut rec = OpRecorder::default();
        rec.dispatch(
            Kernel::Pareto,
            params.words(),
            &[&rb, &dummy, &dummy, &ib, &anchors, &pout],
            scenes as u32,
        );
        let out = u32s(&self.read(rec, &[(&pout, 0, (scenes * ol * 4) as u64)])[0]);
        out.chunks_exact(ol)
            .map(|o| {
                let crowd = o[n..2 * n].iter().map(|&b| f32::from_bits(b)).collect();
                (o[..n].to_vec(), crowd, o[3 * n])
            })
            .collect()
    }

    /// Seconds per `a [m, k] W^T [k, n]` (best of `reps` after one warm-up, all `reps` in one
    /// submission each): the adapter's measured FP32 GEMM rate is `2 m n k / t`.
    pub fn time_gemm(&self, m: usize, k: usize, n: usize, reps: usize) -> f64 {
        let wb = self.buffer(&vec![0.01f32; k * n + n]);
        let ab = self.buffer(&vec![0.5f32; m * k]);
        let cb = self.buffer(&vec![0.0f32; m * n]);
        let map = self.buffer(&[0u32]);
        let lin = Lin {
            w: 0,
            b: (k * n) as u32,
            n_in: k as u32,
            n_out: n as u32,
        };
        let mut best = f64::INFINITY;
        for round in 0..3 {
            let mut rec = OpRecorder::default();
            let count = if round == 0 { 1 } else { reps };
            for _ in 0..count {
                ops::gemm(
                    &mut rec,
                    &wb,
                    &map,
                    lin,
                    m,
                    Mat::at(&ab, 0, k),
                    Mat::at(&cb, 0, n),
                    0,
                    Extra::None,
                );
            }
            let t = std::time::Instant::now();
            self.read(rec, &[(&cb, 0, 4)]);
            if round > 0 {
                best = best.min(t.elapsed().as_secs_f64() / count as f64);
            }
        }
        best
    }
}

/// `W^T [k, n]` of a PyTorch `W [n, k]`, as the GEMM kernels read their weights.
fn transposed(w: &[f32], n: usize, k: usize) -> Vec<f32> {
    (0..k * n).map(|x| w[(x % n) * k + x / n]).collect()
}
