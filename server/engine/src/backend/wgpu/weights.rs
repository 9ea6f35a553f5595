//! The model on the device: every tensor and load-time constant in one storage buffer,
//! uploaded once; layers refer to it by offsets (in floats).

use super::context::{Gpu, GpuError};
use crate::weights::Model;
use wgpu::util::DeviceExt;

/// A `Linear(n_in -> n_out)`: `W^T [n_in, n_out]` at `w`, bias at `b`.
#[derive(Debug, Clone, Copy)]
pub struct Lin {
    pub w: u32,
    pub b: u32,
    pub n_in: u32,
    pub n_out: u32,
}

/// A layer norm's weight and bias.
#[derive(Debug, Clone, Copy)]
pub struct Ln {
    pub g: u32,
    pub b: u32,
}

#[derive(Debug, Clone, Copy)]
pub struct Attn {
    pub q: Lin,
    /// `[k; v]` stacked: one product for both.
    pub kv: Lin,
    /// `[q; k; v]` for self-attention.
    pub qkv: Lin,
    pub o: Lin,
}

#[derive(Debug, Clone, Copy)]
pub struct Layer {
    pub norm1: Ln,
    pub attn: Attn,
    pub norm2: Ln,
    pub up: Lin,
    pub down: Lin,
}

pub struct DevWeights {
    pub buf: wgpu::Buffer,
    pub image_proj: Lin,
    pub image_pos: u32,
    pub history_embed: Lin,
    pub history_pos: u32,
    /// `mlp.0[:, :d] . pose_embed` folded at load (float64), as the CPU backend.
    pub anchor_fold: Lin,
    pub ego_embed: Lin,
    /// `mlp.0[:, d:]` with a zero bias.
    pub ego_half: Lin,
    pub mlp2: Lin,
    pub time_embed: u32,
    pub stage1: Vec<Layer>,
    /// Every stage-I layer's `[k; v]` stacked (`d -> 2 n1 d`): their keys and values of `A0`,
    /// which all layers read unnormalised, in one product.
    pub stage1_kv: Lin,
    /// `[q; stage1_kv]`: layer 0's queries (of `norm1(A0)`) stacked before those keys and values
    /// (`d -> (1 + 2 n1) d`), one product where the layer norm can stop at column `d`.
    pub stage1_qkv: Lin,
    pub s1_norm: Ln,
    pub pose_head: Lin,
    /// `stage2.pose_embed` (with its bias).
    pub pose_embed: Lin,
    /// `tvec + pose_pos[p]`, `[P, d]`.
    pub pose_const: u32,
    pub cross_norm: Ln,
    pub cross: Attn,
    pub decoder: Vec<Layer>,
    pub s2_norm: Ln,
    pub head0: Lin,
    pub head2: Lin,
    pub critic0: Lin,
    pub critic2: Lin,
    /// The gather critic's branch (format 4, models/README.md §5b).
    pub gather: Option<GatherW>,
}

/// The gather branch on the device.
#[derive(Debug, Clone)]
pub struct GatherW {
    /// Per pose `p`: `[gather.weight[p] | gather.pose_embed.weight]` over a read row
    /// (`Shape::gather_row`: reads, normalised pose, zero padding), bias
    /// `gather.pose_embed.bias + gather.time_embed[p]` (float64, rounded once).
    pub pose: Vec<Lin>,
    pub mlp: Lin,
    pub out: Lin,
    /// The first `3 P` input columns of `gather.traj` (the candidate's normalised poses), with
    /// its bias; the history and ego columns go into the per-scene vector on the host
    /// (`cond::Conditioning::scene`).
    pub traj: Lin,
    /// The points `[Q, 2]`, float32.
    pub points: u32,
}

struct Blob {
    data: Vec<f32>,
}

impl Blob {
    /// `v` from a float offset that is a multiple of 4 (so a GEMM's vec4 loads of W^T rows
    /// are aligned), the buffer a whole number of vec4s.
    fn push(&mut self, v: &[f32]) -> u32 {
        self.data.resize(self.data.len().next_multiple_of(4), 0.0);
        let at = self.data.len() as u32;
        self.data.extend_from_slice(v);
        at
    }
    /// `W [n_out, n_in]` (PyTorch) stored transposed.
    fn lin(&mut self, w: &[f32], b: &[f32], n_in: usize, n_out: usize) -> Lin {
        assert_eq!((w.len(), b.len()), (n_in * n_out, n_out));
        let wt: Vec<f32> = (0..n_in * n_out)
            .map(|x| w[(x % n_out) * n_in + x / n_out])
            .collect();
        Lin {
            w: self.push(&wt),
            b: self.push(b),
            n_in: n_in as u32,
            n_out: n_out as u32,
        }
    }
}

fn stack(parts: &[(Vec<f32>, Vec<f32>)]) -> (Vec<f32>, Vec<f32>) {
    (
        parts.iter().flat_map(|p| p.0.iter().copied()).collect(),
        parts.iter().flat_map(|p| p.1.iter().copied()).collect(),
    )
}

/// `tvec = time_mlp.2(relu(time_mlp.0(temb)))` in float64 (models/README.md §4, §14).
fn timestep_vector(model: &Model, d: usize, step: f64) -> Vec<f64> {
    let half = d / 2;
    let f = |i: usize| (-(10000f64.ln()) * i as f64 / half as f64).exp();
    let temb: Vec<f64> = (0..half)
        .map(|i| (step * f(i)).sin())
        .chain((0..half).map(|i| (step * f(i)).cos()))
        .collect();
    let lin = |name: &str, x: &[f64]| -> Vec<f64> {
        let w = model.actor(&format!("{name}.weight"));
        let b = model.actor(&format!("{name}.bias"));
        (0..d)
            .map(|o| b[o] as f64 + (0..d).map(|i| w[o * d + i] as f64 * x[i]).sum::<f64>())
            .collect()
    };
    let h: Vec<f64> = lin("stage2.time_mlp.0", &temb)
        .into_iter()
        .map(|v| v.max(0.0))
        .collect();
    lin("stage2.time_mlp.2", &h)
}

impl DevWeights {
    pub fn upload(gpu: &Gpu, model: &Model) -> Result<DevWeights, GpuError> {
        let m = &model.manifest;
        let (d, f, p) = (m.d_model, m.d_ffn, m.n_poses);
        let mut bl = Blob { data: Vec::new() };
        let a = |n: &str| model.actor(n).to_vec();
        let wb = |n: &str| (a(&format!("{n}.weight")), a(&format!("{n}.bias")));
        let lin = |bl: &mut Blob, n: &str, i: usize, o: usize| {
            let (w, b) = wb(n);
            bl.lin(&w, &b, i, o)
        };
        let ln = |bl: &mut Blob, n: &str| {
            let (g, b) = wb(n);
            Ln {
                g: bl.push(&g),
                b: bl.push(&b),
            }
        };
        let attn = |bl: &mut Blob, pre: &str| {
            let q = wb(&format!("{pre}.attn.q"));
            let k = wb(&format!("{pre}.attn.k"));
            let v = wb(&format!("{pre}.attn.v"));
            let o = wb(&format!("{pre}.attn.o"));
            let kv = stack(&[k.clone(), v.clone()]);
            let qkv = stack(&[q.clone(), k, v]);
            Attn {
                q: bl.lin(&q.0, &q.1, d, d),
                kv: bl.lin(&kv.0, &kv.1, d, 2 * d),
                qkv: bl.lin(&qkv.0, &qkv.1, d, 3 * d),
                o: bl.lin(&o.0, &o.1, d, d),
            }
        };
        let layer = |bl: &mut Blob, pre: &str| Layer {
            norm1: ln(bl, &format!("{pre}.norm1")),
            attn: attn(bl, pre),
            norm2: ln(bl, &format!("{pre}.norm2")),
            up: {
                let (w, b) = wb(&format!("{pre}.ffn.0"));
                bl.lin(&w, &b, d, f)
            },
            down: {
                let (w, b) = wb(&format!("{pre}.ffn.2"));
                bl.lin(&w, &b, f, d)
            },
        };

        // Anchor init: fold the pose half of mlp.0 with pose_embed (float64, rounded once).
        let (pw, pb) = wb("anchor_init.pose_embed");
        let (m0w, m0b) = wb("anchor_init.mlp.0");
        let mut fold_w = vec![0.0f32; d * 3];
        let mut fold_b = vec![0.0f32; d];
        let mut ego_half = vec![0.0f32; d * d];
        for o in 0..d {
            let row = &m0w[o * 2 * d..(o + 1) * 2 * d];
            ego_half[o * d..(o + 1) * d].copy_from_slice(&row[d..]);
            for ci in 0..3 {
                fold_w[o * 3 + ci] = (0..d)
                    .map(|i| row[i] as f64 * pw[i * 3 + ci] as f64)
                    .sum::<f64>() as f32;
            }
            fold_b[o] =
                (m0b[o] as f64 + (0..d).map(|i| row[i] as f64 * pb[i] as f64).sum::<f64>()) as f32;
        }
        let tvec = timestep_vector(model, d, m.diffusion.step as f64);
        let pos = a("stage2.pose_pos");
        let pose_const: Vec<f32> = (0..p * d)
            .map(|i| (tvec[i % d] + pos[i] as f64) as f32)
            .collect();

        let s1_kv: Vec<_> = (0..m.n_stage1_layers)
            .flat_map(|i| {
                let pre = format!("stage1.layers.{i}.attn");
                [wb(&format!("{pre}.k")), wb(&format!("{pre}.v"))]
            })
            .collect();
        let w = DevWeights {
            image_proj: lin(&mut bl, "image_proj", m.d_image, d),
            image_pos: bl.push(&a("image_pos")),
            history_embed: lin(&mut bl, "history_embed", 3, d),
            history_pos: bl.push(&a("history_pos")),
            anchor_fold: bl.lin(&fold_w, &fold_b, 3, d),
            ego_embed: lin(&mut bl, "anchor_init.ego_embed", m.d_ego, d),
            ego_half: bl.lin(&ego_half, &vec![0.0; d], d, d),
            mlp2: lin(&mut bl, "anchor_init.mlp.2", d, d),
            time_embed: bl.push(&a("anchor_init.time_embed")),
            stage1: (0..m.n_stage1_layers)
                .map(|i| layer(&mut bl, &format!("stage1.layers.{i}")))
                .collect(),
            stage1_kv: {
                let (w, b) = stack(&s1_kv);
                bl.lin(&w, &b, d, 2 * m.n_stage1_layers * d)
            },
            stage1_qkv: {
                let q0 = m.n_stage1_layers.min(1);
                let mut parts: Vec<_> = (0..q0).map(|_| wb("stage1.layers.0.attn.q")).collect();
                parts.extend(s1_kv.iter().cloned());
                let (w, b) = stack(&parts);
                bl.lin(&w, &b, d, (q0 + 2 * m.n_stage1_layers) * d)
            },
            s1_norm: ln(&mut bl, "stage1.norm"),
            pose_head: lin(&mut bl, "stage1.pose_head", d, 3),
            pose_embed: lin(&mut bl, "stage2.pose_embed", 3, d),
            pose_const: bl.push(&pose_const),
            cross_norm: ln(&mut bl, "stage2.cross.norm"),
            cross: attn(&mut bl, "stage2.cross"),
            decoder: (0..m.n_decoder_layers)
                .map(|i| layer(&mut bl, &format!("stage2.decoder.{i}")))
                .collect(),
            s2_norm: ln(&mut bl, "stage2.norm"),
            head0: lin(&mut bl, "stage2.head.0", d, d),
            head2: lin(&mut bl, "stage2.head.2", d, 3),
            critic0: {
                let c = |n: &str| model.critic(n).to_vec();
                bl.lin(&c("mlp.0.weight"), &c("mlp.0.bias"), d, m.d_critic)
            },
            critic2: {
                let c = |n: &str| model.critic(n).to_vec();
                bl.lin(
                    &c("mlp.2.weight"),
                    &c("mlp.2.bias"),
                    m.d_critic,
                    crate::manifest::O,
                )
            },
            gather: m.gather.as_ref().map(|g| {
                let c = |n: &str| model.critic(n);
                let (dc, k) = (m.d_critic, g.width());
                let row = (k + 3).next_multiple_of(4);
                let (w, pe_w, pe_b, te) = (
                    c("gather.weight"),
                    c("gather.pose_embed.weight"),
                    c("gather.pose_embed.bias"),
                    c("gather.time_embed"),
                );
                let pose = (0..p)
                    .map(|pi| {
                        let mut wcat = vec![0.0f32; dc * row];
                        for j in 0..dc {
                            let src = &w[(pi * dc + j) * k..(pi * dc + j + 1) * k];
                            wcat[j * row..j * row + k].copy_from_slice(src);
                            wcat[j * row + k..j * row + k + 3]
                                .copy_from_slice(&pe_w[j * 3..j * 3 + 3]);
                        }
                        let b: Vec<f32> = (0..dc)
                            .map(|j| (pe_b[j] as f64 + te[pi * dc + j] as f64) as f32)
                            .collect();
                        bl.lin(&wcat, &b, row, dc)
                    })
                    .collect();
                let tw = c("gather.traj.weight");
                let width = 3 * p + 3 * m.n_history + m.d_ego;
                let traj_w: Vec<f32> = (0..dc)
                    .flat_map(|j| tw[j * width..j * width + 3 * p].iter().copied())
                    .collect();
                let points: Vec<f32> = g.points.iter().flat_map(|q| q.map(|v| v as f32)).collect();
                GatherW {
                    pose,
                    mlp: bl.lin(c("gather.mlp.weight"), c("gather.mlp.bias"), dc, dc),
                    out: bl.lin(c("gather.out.weight"), c("gather.out.bias"), dc, dc),
                    traj: bl.lin(&traj_w, c("gather.traj.bias"), 3 * p, dc),
                    points: bl.push(&points),
                }
            }),
            buf: gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: None,
                size: 4,
                usage: wgpu::BufferUsages::STORAGE,
                mapped_at_creation: false,
            }),
        };
        bl.data.resize(bl.data.len().next_multiple_of(4), 0.0);
        let bytes = (bl.data.len() * 4) as u64;
        if bytes > gpu.max_binding() {
            return Err(GpuError(format!(
                "the weights take {bytes} bytes, more than one storage binding allows on {} ({})",
                super::context::describe(&gpu.info),
                gpu.max_binding()
            )));
        }
        let buf = gpu
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("weights"),
                contents: bytemuck::cast_slice(&bl.data),
                usage: wgpu::BufferUsages::STORAGE,
            });
        Ok(DevWeights { buf, ..w })
    }
}
