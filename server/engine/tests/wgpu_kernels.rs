//! Every WGSL kernel against a float64 CPU reference on random shapes that are not multiples
//! of the tile sizes (64 x 64 GEMM tiles, 64-thread workgroups), with strided and offset
//! operands, every epilogue, causal and shared attention, and Pareto fronts with duplicates.
#![cfg(feature = "wgpu")]

mod common;

use evadrive_engine::backend::wgpu::lab::{KernelLab, Operand};
use evadrive_engine::backend::wgpu::ops::{gemm_tile, AttnShape, ACCUMULATE, RELU, SIGMOID};
use evadrive_engine::pareto;

fn lab() -> Option<KernelLab> {
    common::wgpu_engine("tiny")?;
    Some(KernelLab::new().expect("kernel lab"))
}

struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
    fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.next()).collect()
    }
}

fn close(got: &[f32], want: &[f64], tol: f64, ctx: &str) {
    assert_eq!(got.len(), want.len(), "{ctx}: length");
    let scale = want.iter().fold(1.0f64, |m, v| m.max(v.abs()));
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g as f64 - w).abs() <= tol * scale,
            "{ctx}: [{i}] {g} vs {w}"
        );
    }
}

#[test]
fn gemm_shapes_strides_epilogues() {
    let Some(lab) = lab() else { return };
    // n <= 8 takes the 128 x 8 kernel, rows >= 8192 with n >= 128 the 128 x 128 one, the rest
    // the 64 x 64 one; all three run every shape and must agree bit for bit.
    assert_eq!(
        (
            gemm_tile(8200, 130),
            gemm_tile(8200, 127),
            gemm_tile(300, 200),
            gemm_tile(300, 8),
            gemm_tile(8200, 3)
        ),
        (128, 64, 64, 8, 8)
    );
    let mut rng = Rng(0x5eed);
    let shapes = [
        (8200, 19, 130),
        (1, 1, 1),
        (3, 5, 7),
        (65, 17, 63),
        (130, 3, 129),
        (77, 100, 5),
        (200, 33, 70),
    ];
    let flag_sets = [0, RELU, ACCUMULATE, SIGMOID, ACCUMULATE | RELU];
    for (si, &(rows, k, n)) in shapes.iter().enumerate() {
        for (fi, &flags) in flag_sets.iter().enumerate() {
            let (a_ld, a_off, c_ld, c_off) = (k + 3, 2, n + 1, 5);
            let a = rng.vec(a_off + rows * a_ld);
            let w = rng.vec(n * k);
            let b = rng.vec(n);
            let c0 = rng.vec(c_off + rows * c_ld);
            let modulo = 1 + si % 4;
            let table = rng.vec(modulo * n);
            let extra = (fi % 2 == 1).then_some((&table[..], 1usize, modulo));
            // Both tile kernels on the same operands.
            let run = |tile| {
                lab.gemm(
                    tile,
                    rows,
                    Operand {
                        data: &a,
                        off: a_off,
                        ld: a_ld,
                    },
                    &w,
                    &b,
                    Operand {
                        data: &c0,
                        off: c_off,
                        ld: c_ld,
                    },
                    flags,
                    extra,
                )
            };
            let got = run(64);
            let big = run(128);
            assert!(
                got == big,
                "gemm {rows}x{k}x{n} flags {flags}: 64 vs 128 tile kernels differ"
            );
            assert!(
                got == run(8),
                "gemm {rows}x{k}x{n} flags {flags}: 64 vs 8 tile kernels differ"
            );
            let mut want: Vec<f64> = c0.iter().map(|&v| v as f64).collect();
            for r in 0..rows {
                for j in 0..n {
                    let mut v = b[j] as f64;
                    for kk in 0..k {
                        v += a[a_off + r * a_ld + kk] as f64 * w[j * k + kk] as f64;
                    }
                    if let Some((t, _, m)) = extra {
                        v += t[(r % m) * n + j] as f64;
                    }
                    let ci = c_off + r * c_ld + j;
                    if flags & ACCUMULATE != 0 {
                        v += c0[ci] as f64;
                    }
                    if flags & RELU != 0 {
                        v = v.max(0.0);
                    }
                    if flags & SIGMOID != 0 {
                        v = 1.0 / (1.0 + (-v).exp());
                    }
                    want[ci] = v;
                }
            }
            close(
                &got,
                &want,
                1e-5,
                &format!("gemm {rows}x{k}x{n} flags {flags}"),
            );
        }
    }
}

/// Issue #20 item 4: the GEMM's A prologues (a layer norm of each A row, for all columns or
/// only those before a tile-aligned split, with the normalised A written out; the critic's
/// max-pool) against float64, and the two tile kernels bit for bit.
#[test]
fn gemm_prologues() {
    let Some(lab) = lab() else { return };
    let mut rng = Rng(0xa11);
    // (rows, k, n, ln_cols): a split must be a multiple of both tiles' width (128).
    let shapes: [(usize, usize, usize, usize); 6] = [
        (1, 1, 1, 0),
        (3, 5, 7, 0),
        (65, 33, 63, 0),
        (130, 100, 129, 0),
        (70, 64, 300, 128),
        (8200, 19, 130, 128),
    ];
    // Unaligned A (scalar loads), then A's offset, stride and k multiples of 4 where k is
    // (vec4 loads; B's where n is too).
    for (&(rows, k, n, ln_cols), aligned) in shapes.iter().flat_map(|s| [(s, false), (s, true)]) {
        for pool in [None, Some(3)] {
            let src_rows = rows * pool.unwrap_or(1);
            let (a_ld, a_off) = if aligned {
                (k.next_multiple_of(4) + 4, 4)
            } else {
                (k + 3, 2)
            };
            // An offset and scale per row so the statistics matter.
            let mut a = rng.vec(a_off + src_rows * a_ld);
            for (i, v) in a.iter_mut().enumerate() {
                *v = *v * (1.0 + (i / a_ld % 5) as f32) + (i / a_ld % 7) as f32 - 3.0;
            }
            let w = rng.vec(n * k);
            let b = rng.vec(n);
            let (g, beta) = (rng.vec(k), rng.vec(k));
            let eps = 1e-5;
            let ln = pool.is_none().then_some((&g[..], &beta[..], eps));
            let run = |tile| {
                let op = Operand {
                    data: &a,
                    off: a_off,
                    ld: a_ld,
                };
                lab.gemm_prologue(tile, rows, op, &w, &b, RELU, ln, ln_cols, pool)
            };
            let (got, written) = run(64);
            let ctx =
                format!("gemm {rows}x{k}x{n} ln_cols {ln_cols} pool {pool:?} aligned {aligned}");
            assert!(
                run(128) == (got.clone(), written.clone()),
                "{ctx}: 64 vs 128 tiles"
            );
            assert!(
                run(8) == (got.clone(), written.clone()),
                "{ctx}: 64 vs 8 tiles"
            );
            // The prologue's A in float64: raw, normalised, pooled.
            let row = |r: usize| &a[a_off + r * a_ld..a_off + r * a_ld + k];
            let mut raw = vec![0.0f64; rows * k];
            let mut normed = vec![0.0f64; rows * k];
            for r in 0..rows {
                match pool {
                    Some(p) => {
                        for kk in 0..k {
                            let m = (0..p).map(|q| row(r * p + q)[kk]).fold(f32::MIN, f32::max);
                            raw[r * k + kk] = m as f64;
                        }
                    }
                    None => {
                        let x: Vec<f64> = row(r).iter().map(|&v| v as f64).collect();
                        let mean = x.iter().sum::<f64>() / k as f64;
                        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / k as f64;
                        for kk in 0..k {
                            raw[r * k + kk] = x[kk];
                            normed[r * k + kk] = (x[kk] - mean) / (var + eps as f64).sqrt()
                                * g[kk] as f64
                                + beta[kk] as f64;
                        }
                    }
                }
            }
            let mut want = vec![0.0f64; rows * n];
            for r in 0..rows {
                for j in 0..n {
                    let normalised = ln.is_some() && (ln_cols == 0 || j < ln_cols);
                    let av = if normalised { &normed } else { &raw };
                    let mut v = b[j] as f64;
                    for kk in 0..k {
                        v += av[r * k + kk] * w[j * k + kk] as f64;
                    }
                    want[r * n + j] = v.max(0.0);
                }
            }
            close(&got, &want, 1e-5, &ctx);
            if ln.is_some() {
                close(&written, &normed, 1e-5, &format!("{ctx}: written A"));
            }
        }
    }
}

/// The FFN's split-K (`ops::split_k`): `x = resid + a W^T + b` in slices, then the next
/// GEMM's layer norm and product from the slices with `x` written back whole, against float64,
/// on slice counts 1 to 4 (uneven last slices included) and every tile, bit for bit.
#[test]
fn gemm_split_k() {
    let Some(lab) = lab() else { return };
    let mut rng = Rng(0x5b1);
    // (rows, k, n, n2)
    let shapes = [
        (1, 16, 4, 3),
        (3, 40, 8, 5),
        (70, 200, 64, 130),
        (9, 1024, 36, 20),
        (130, 70, 33, 8),
    ];
    for &(rows, k, n, n2) in &shapes {
        let a = rng.vec(rows * k);
        let (w, b) = (rng.vec(n * k), rng.vec(n));
        let resid: Vec<f32> = rng.vec(rows * n).iter().map(|v| 3.0 * v + 1.0).collect();
        let (w2, b2) = (rng.vec(n2 * n), rng.vec(n2));
        let (g, beta) = (rng.vec(n), rng.vec(n));
        let run = |tile| {
            lab.gemm_split(
                tile,
                rows,
                &a,
                (&w, &b),
                &resid,
                (&w2, &b2),
                (&g, &beta, 1e-5),
            )
        };
        let (y, x) = run(64);
        let ctx = format!("split {rows}x{k}x{n}x{n2}");
        assert!(run(128) == (y.clone(), x.clone()), "{ctx}: 64 vs 128 tiles");
        assert!(run(8) == (y.clone(), x.clone()), "{ctx}: 64 vs 8 tiles");
        let mut xw = vec![0.0f64; rows * n];
        for r in 0..rows {
            for j in 0..n {
                let mut v = b[j] as f64 + resid[r * n + j] as f64;
                for kk in 0..k {
                    v += a[r * k + kk] as f64 * w[j * k + kk] as f64;
                }
                xw[r * n + j] = v;
            }
        }
        close(&x, &xw, 1e-5, &format!("{ctx}: x"));
        let mut yw = vec![0.0f64; rows * n2];
        for r in 0..rows {
            let row = &xw[r * n..(r + 1) * n];
            let mean = row.iter().sum::<f64>() / n as f64;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
            let normed: Vec<f64> = (0..n)
                .map(|j| (row[j] - mean) / (var + 1e-5).sqrt() * g[j] as f64 + beta[j] as f64)
                .collect();
            for i in 0..n2 {
                let mut v = b2[i] as f64;
                for j in 0..n {
                    v += normed[j] * w2[i * n + j] as f64;
                }
                yw[r * n2 + i] = v.max(0.0);
            }
        }
        close(&y, &yw, 1e-4, &format!("{ctx}: y"));
    }
}

#[test]
fn layer_norm_widths() {
    let Some(lab) = lab() else { return };
    let mut rng = Rng(11);
    for d in [1, 5, 63, 100, 257] {
        let rows = 37;
        let x: Vec<f32> = rng.vec(rows * d).iter().map(|v| v * 3.0 + 0.5).collect();
        let (g, b) = (rng.vec(d), rng.vec(d));
        let got = lab.layer_norm(&x, d, &g, &b, 1e-5);
        let mut want = vec![0.0f64; rows * d];
        for r in 0..rows {
            let row = &x[r * d..(r + 1) * d];
            let mean = row.iter().map(|&v| v as f64).sum::<f64>() / d as f64;
            let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
            for i in 0..d {
                want[r * d + i] =
                    (row[i] as f64 - mean) / (var + 1e-5).sqrt() * g[i] as f64 + b[i] as f64;
            }
        }
        close(&got, &want, 1e-4, &format!("layer norm d={d}"));
    }
}

/// Reference attention: per row and head, local keys (own block, causal) then shared keys.
#[allow(clippy::too_many_arguments)]
fn attention_ref(
    s: &AttnShape,
    q: &[f32],
    local: Option<(&[f32], bool)>,
    shared: Option<(&[f32], usize)>,
    rowmap: &[u32],
    div: usize,
) -> Vec<f64> {
    let d = s.heads * s.dh;
    let mut out = vec![0.0f64; s.rows * d];
    for r in 0..s.rows {
        let (p, base) = (r % s.poses, r - r % s.poses);
        for j in 0..s.heads {
            let hc = j * s.dh;
            let dot = |kv: &[f32], row: usize| -> f64 {
                (0..s.dh)
                    .map(|i| q[r * d + hc + i] as f64 * kv[row * 2 * d + hc + i] as f64)
                    .sum::<f64>()
                    / (s.dh as f64).sqrt()
            };
            let mut keys: Vec<(f64, &[f32], usize)> = Vec::new();
            if let Some((kv, causal)) = local {
                for pp in 0..s.poses {
                    if !causal || pp <= p {
                        keys.push((dot(kv, base + pp), kv, base + pp));
                    }
                }
            }
            if let Some((kv, len)) = shared {
                let sc = rowmap[r / div] as usize;
                for key in 0..len {
                    keys.push((dot(kv, sc * len + key), kv, sc * len + key));
                }
            }
            let m = keys.iter().fold(f64::NEG_INFINITY, |m, k| m.max(k.0));
            let z: f64 = keys.iter().map(|k| (k.0 - m).exp()).sum();
            for (sv, kv, row) in keys {
                let wgt = (sv - m).exp() / z;
                for i in 0..s.dh {
                    out[r * d + hc + i] += wgt * kv[row * 2 * d + d + hc + i] as f64;
                }
            }
        }
    }
    out
}

#[test]
fn attention_local_causal_shared_heads() {
    let Some(lab) = lab() else { return };
    let mut rng = Rng(99);
    // (heads, dh, poses, candidates per scene, shared len): dh below, at and above 64 / threads.
    // P = 11 and a width of 904 keys split a candidate's rows over workgroups (8 + 3, 3 + 1).
    let shapes = [
        (3, 7, 5, 4, 13),
        (2, 33, 3, 3, 70),
        (1, 70, 6, 2, 9),
        (2, 9, 11, 2, 20),
        (1, 16, 4, 2, 900),
    ];
    for &(heads, dh, poses, cands, len) in &shapes {
        let d = heads * dh;
        let scenes = 2;
        let rows = scenes * cands * poses;
        let q = rng.vec(rows * d);
        let lkv = rng.vec(rows * 2 * d);
        let skv = rng.vec(scenes * len * 2 * d);
        let rowmap = [1u32, 0];
        let div = cands * poses;
        for (local, shared) in [(true, true), (true, false), (false, true)] {
            for causal in [true, false] {
                let shape = AttnShape {
                    rows,
                    poses,
                    heads,
                    dh,
                };
                let l = local.then_some((&lkv[..], causal));
                let s = shared.then_some((&skv[..], len));
                let got = lab.attention(
                    AttnShape {
                        rows,
                        poses,
                        heads,
                        dh,
                    },
                    &q,
                    l,
                    s,
                    &rowmap,
                    div,
                );
                let want = attention_ref(&shape, &q, l, s, &rowmap, div);
                close(
                    &got,
                    &want,
                    1e-5,
                    &format!("attention h{heads} dh{dh} P{poses} local {local} causal {causal} shared {shared}"),
                );
            }
        }
    }
}

#[test]
fn maxpool_awkward() {
    let Some(lab) = lab() else { return };
    let mut rng = Rng(5);
    let (cands, poses, d) = (7, 5, 19);
    let a = rng.vec(cands * poses * d);
    let got = lab.maxpool(&a, poses, d);
    let want: Vec<f64> = (0..cands * d)
        .map(|i| {
            (0..poses)
                .map(|p| a[((i / d) * poses + p) * d + i % d] as f64)
                .fold(f64::NEG_INFINITY, f64::max)
        })
        .collect();
    close(&got, &want, 0.0, "maxpool");
}

#[test]
fn pareto_ranks_crowding_final_with_duplicates() {
    let Some(lab) = lab() else { return };
    let mut rng = Rng(1234);
    let n = 37;
    let w = [0.3f32, 0.1, 0.2, 0.3, 0.1];
    // Coarse levels make ties and exact duplicates common; scene 4 is all one point, scene 5
    // has two distinct points (a front of <= 2 is all infinite).
    let mut rewards = Vec::new();
    for s in 0..6 {
        for c in 0..n {
            for _ in 0..5 {
                let v = match s {
                    4 => 0.5,
                    5 => [0.2, 0.7][c % 2],
                    _ => ((rng.next() + 1.0) * 2.0).round() / 4.0,
                };
                rewards.push(v);
            }
        }
        if s == 5 {
            let base = rewards.len() - n * 5;
            rewards[base + 5] = 0.9; // candidate 1 now differs from 0 on objective 0
        }
    }
    let got = lab.pareto(&rewards, n, w);
    for (s, (ranks, crowd, fin)) in got.iter().enumerate() {
        let r: Vec<pareto::Reward> = (0..n)
            .map(|c| std::array::from_fn(|k| rewards[(s * n + c) * 5 + k] as f64))
            .collect();
        let want_ranks = pareto::non_dominated_ranks(&r);
        assert_eq!(ranks, &want_ranks, "scene {s}: ranks");
        let front = pareto::front(&want_ranks);
        let fr: Vec<pareto::Reward> = front.iter().map(|&c| r[c]).collect();
        let want_crowd = pareto::crowding_distance(&fr);
        for (i, &c) in front.iter().enumerate() {
            let (g, wv) = (crowd[c] as f64, want_crowd[i]);
            let ok = if wv.is_infinite() {
                g == wv
            } else {
                (g - wv).abs() <= 1e-5
            };
            assert!(ok, "scene {s}: crowding of {c}: {g} vs {wv}");
        }
        let wf = w.map(f64::from);
        assert_eq!(
            *fin as usize,
            pareto::select_final(&front, &r, &wf),
            "scene {s}: final"
        );
    }
}

/// The gather critic's reads (README §5b) against the host's (`evadrive_engine::gather`, which
/// the CPU backend runs): poses inside the raster, on its cell centres and edges, just outside
/// (partial taps), far away and at every heading; jobs mapped to scenes out of order; the
/// normalised-pose columns and the zero padding of each row.
#[test]
fn gather_reads() {
    let Some(lab) = lab() else { return };
    let model = evadrive_engine::Model::load(common::model_dir("gathered")).unwrap();
    let d = evadrive_engine::shape::Shape::new(&model.manifest);
    let g = d.gather.clone().unwrap();
    let consts = evadrive_engine::gather::GatherConsts::new(&g);
    let mut rng = Rng(0x9a7e);
    let scenes = 3;
    let image = rng.vec(scenes * d.l * d.df);
    let rowmap = [2u32, 0, 1, 2];
    let rows = rowmap.len() * d.n * d.p;
    let (x0, y0, c) = (g.origin[0] as f32, g.origin[1] as f32, g.cell as f32);
    let (h, w) = (g.rows as f32 * c, g.cols as f32 * c);
    let t_off = 5;
    let mut traj = vec![0.0f32; t_off];
    for r in 0..rows {
        let pose = match r % 6 {
            // Anywhere over the raster and a cell beyond each side.
            0 | 1 => [
                x0 - c + rng.next().abs() * (h + 2.0 * c),
                y0 - c + rng.next().abs() * (w + 2.0 * c),
            ],
            // Cell centres and edges.
            2 => [
                x0 + c * (r % 11) as f32 * 0.5,
                y0 + c * (r % 5) as f32 * 0.5,
            ],
            // Just outside the first and last cells.
            3 => [x0 - 0.3 * c, y0 + w + 0.3 * c],
            // Far away.
            4 => [1e7 * rng.next(), -1e7 * rng.next()],
            _ => [x0 + rng.next() * 3.0 * h, y0 + rng.next() * 3.0 * w],
        };
        traj.extend([pose[0], pose[1], rng.next() * std::f32::consts::PI]);
    }
    let (got, norms) = lab.gather(&d, (&traj, t_off), &image, &rowmap);
    let ld = d.gather_row();
    let k = g.width();
    let rasters: Vec<Vec<f32>> = (0..scenes)
        .map(|s| {
            evadrive_engine::gather::raster(&g, d.df, &image[s * d.l * d.df..(s + 1) * d.l * d.df])
        })
        .collect();
    let mut want = vec![0.0f32; k];
    let mut nonzero = 0;
    for r in 0..rows {
        let pose = &traj[t_off + r * 3..t_off + r * 3 + 3];
        let scene = rowmap[r / (d.n * d.p)] as usize;
        evadrive_engine::gather::reads(&consts, &rasters[scene], pose, &mut want);
        let row = &got[r * ld..(r + 1) * ld];
        let want64: Vec<f64> = want.iter().map(|&v| v as f64).collect();
        // sin/cos on the device may differ from the host's in the last bits.
        close(
            &row[..k],
            &want64,
            2e-5,
            &format!("row {r} reads at {pose:?}"),
        );
        nonzero += want.iter().filter(|v| **v != 0.0).count();
        for cc in 0..3 {
            let n = 2.0 * (pose[cc] as f64 + d.pose_offset[cc]) / d.pose_scale[cc] - 1.0;
            for (what, v) in [("row", row[k + cc]), ("norms", norms[r * 3 + cc])] {
                assert!(
                    (v as f64 - n).abs() <= 1e-6 * n.abs().max(1.0),
                    "row {r} {what} norm {cc}: {v} vs {n}"
                );
            }
        }
        assert!(row[k + 3..].iter().all(|v| *v == 0.0), "row {r} padding");
    }
    assert!(nonzero > rows, "the poses must read the raster");
}
