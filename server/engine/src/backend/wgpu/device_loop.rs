//! The whole multi-round loop (paper or elitist) on the device: per chunk of scenes, encoding,
//! then K rounds of network, elitist splice (rounds `t >= 1`) and Pareto step, each round's
//! tensors written by the network straight into its rows of history buffers on the device
//! (where the splice puts the elites and the next round's splice reads them). Diffusion noise (float64 Box-Muller) and Gumbel noise come from the
//! contract's Philox generator on the host, like the conditioning vectors `c_t` and the
//! critic's `pref_embed(wbar)`.
//!
//! The host side of a call: per chunk, its inputs are written in parallel straight into the
//! set's mapped upload buffer (request features are not copied anywhere else; of the Gumbel
//! draws only the `(K - 1) M N` a scene uses), the chunk's recording (parameter blob and bind
//! groups, cached per set and shape) is encoded after the upload's copies, and the chunk is
//! submitted, so the device computes a chunk while the host writes the next. One wait at the
//! end, then each set's reused readback buffer is read in parallel.

use super::pipelines::OpRecorder;
use super::pool::{self, Lease, Pool};
use super::{pareto, reuse, scene, CallStats, Net, PlanOptions};
use crate::error::DeviceFault;
use crate::loop_params::LoopParams;
use crate::manifest::O;
use crate::types::{RoundResult, SceneRequest, SceneResult};
use crate::validation::ValidScene;
use crate::{preference, rng};
use rayon::prelude::*;
use std::time::Instant;

struct Chunk {
    set: Lease,
    start: usize,
    scenes: usize,
    rounds: usize,
    /// Bytes read back into `set.readback`.
    read: u64,
}

/// Plans validated requests under `opts` (service: the default), filling `stats`.
///
/// Scenes are ordered by descending K (stably) so that the scenes still running in round `t`
/// are a prefix of their chunk and each round computes only those; answers return in request
/// order. A scene's rows never meet another's, so the order changes no bits.
///
/// A device fault (one recorded earlier included) is returned instead of results.
pub fn plan(
    net: &Net,
    params: &LoopParams,
    requests: &[ValidScene],
    opts: PlanOptions,
    stats: &mut CallStats,
) -> Result<Vec<SceneResult>, DeviceFault> {
    let t0 = Instant::now();
    let out = plan_timed(net, params, requests, opts, stats, t0);
    stats.host_after_wait = t0
        .elapsed()
        .saturating_sub(stats.host_before_wait + stats.wait);
    out
}

fn plan_timed(
    net: &Net,
    params: &LoopParams,
    requests: &[ValidScene],
    opts: PlanOptions,
    stats: &mut CallStats,
    t0: Instant,
) -> Result<Vec<SceneResult>, DeviceFault> {
    net.gpu.check()?;
    let mut order: Vec<usize> = (0..requests.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(requests[i].iterations));
    let sorted: Vec<&SceneRequest> = order.iter().map(|&i| requests[i].request()).collect();
    let planned = plan_sorted(net, params, &sorted, opts, stats, t0)?;
    let mut out: Vec<Option<SceneResult>> = (0..requests.len()).map(|_| None).collect();
    for (res, &i) in planned.into_iter().zip(&order) {
        out[i] = Some(res);
    }
    Ok(out
        .into_iter()
        .map(|r| r.expect("every scene planned"))
        .collect())
}

/// A disjoint part of a mapped upload range, written from a worker thread.
struct Part<'a>(wgpu::WriteOnly<'a, [u8]>);

// SAFETY: a `WriteOnly<[u8]>` is an exclusive, write-only reference to its bytes, like a
// `&mut [u8]` (which is `Send`); wgpu's `Send` impl leaves out unsized `T` only through its
// implicit `Sized` bound. Parts are split from one view and never overlap.
unsafe impl Send for Part<'_> {}

impl<'a> Part<'a> {
    /// The next `bytes` bytes of `rest` as a part.
    fn take(rest: &mut Option<Part<'a>>, bytes: usize) -> Part<'a> {
        let (head, tail) = rest.take().expect("upload layout").0.split_at(bytes);
        *rest = Some(Part(tail));
        Part(head)
    }

    fn put<T: bytemuck::Pod>(&mut self, v: &[T]) {
        self.0.copy_from_slice(bytemuck::cast_slice(v));
    }

    fn zero(&mut self) {
        self.0.fill(0);
    }
}

/// One scene's parts of the upload buffer.
struct ScenePart<'a> {
    image: Part<'a>,
    ego: Part<'a>,
    hist: Part<'a>,
    cpref: Part<'a>,
    rowmap: Part<'a>,
    info: Part<'a>,
    anchors: Part<'a>,
    gumbel: Part<'a>,
    /// `c_t` and the diffusion noise of each of the chunk's rounds.
    rounds: Vec<(Part<'a>, Part<'a>)>,
}

/// Where a chunk's inputs lie in its upload buffer (bytes) and where each goes.
struct Upload<'s> {
    regions: Vec<(&'s wgpu::Buffer, u64, u64)>,
}

fn plan_sorted(
    net: &Net,
    params: &LoopParams,
    requests: &[&SceneRequest],
    opts: PlanOptions,
    stats: &mut CallStats,
    t0: Instant,
) -> Result<Vec<SceneResult>, DeviceFault> {
    let d = &net.dims;
    let (n, span) = (d.n, d.n * d.p * 3);
    let f = 4usize;
    let mut chunks = Vec::new();
    let mut noise: Vec<Vec<Vec<f32>>> = Vec::with_capacity(requests.len());
    let mut last = None;
    for (ci, reqs) in requests.chunks(net.chunk).enumerate() {
        net.gpu.check()?;
        let s = reqs.len();
        let set = Pool::take(&net.pool, &net.gpu, &net.dims, s, net.chunk);
        set.upload_ready(&net.gpu)?;
        let rounds = reqs.iter().map(|r| r.iterations).max().unwrap_or(0);
        let draws = |r: &SceneRequest| r.iterations.saturating_sub(1) * r.guidance * n;
        let gumbel_floats: usize = reqs.iter().map(|r| draws(r)).sum();

        // The layout: per-scene regions, then `c_t` and noise by round, then the draws.
        let sizes = [
            (&set.image, d.l * d.df * s),
            (&set.ego, d.e * s),
            (&set.hist, d.mh * 3 * s),
            (&set.cpref, d.dc * s),
            (&set.rowmap, s),
            (&set.info, pool::INFO * s),
            (&set.hist_anchors, span * s),
            (&set.ctab, rounds * s * d.d),
            (&set.eps, rounds * s * span),
            (&set.gumbel, gumbel_floats),
        ];
        let mut at = 0u64;
        let mut upload = Upload {
            regions: Vec::new(),
        };
        for (buf, floats) in sizes {
            upload.regions.push((buf, at, (floats * f) as u64));
            at += (floats * f) as u64;
        }
        let total = at;
        let chunk_noise: Vec<Vec<Vec<f32>>> = {
            let mut view = set
                .upload
                .get_mapped_range_mut(..)
                .map_err(|e| net.gpu.fail(format!("writing the upload buffer: {e}")))?;
            let mut rest = Some(Part(view.slice(..total as usize)));
            let mut per = |floats: usize| -> Vec<Part<'_>> {
                (0..s).map(|_| Part::take(&mut rest, floats * f)).collect()
            };
            let (image, ego, hist) = (per(d.l * d.df), per(d.e), per(d.mh * 3));
            let (cpref, rowmap, info, anchors) = (per(d.dc), per(1), per(pool::INFO), per(span));
            let mut ctab: Vec<Option<Part>> = (0..rounds * s)
                .map(|_| Some(Part::take(&mut rest, d.d * f)))
                .collect();
            let mut eps: Vec<Option<Part>> = (0..rounds * s)
                .map(|_| Some(Part::take(&mut rest, span * f)))
                .collect();
            let gumbel: Vec<Part> = reqs
                .iter()
                .map(|r| Part::take(&mut rest, draws(r) * f))
                .collect();
            let mut parts: Vec<ScenePart> = Vec::with_capacity(s);
            for (i, (((((((image, ego), hist), cpref), rowmap), info), anchors), gumbel)) in image
                .into_iter()
                .zip(ego)
                .zip(hist)
                .zip(cpref)
                .zip(rowmap)
                .zip(info)
                .zip(anchors)
                .zip(gumbel)
                .enumerate()
            {
                let rounds = (0..rounds)
                    .map(|t| {
                        let k = t * s + i;
                        (
                            ctab[k].take().expect("c_t part"),
                            eps[k].take().expect("noise part"),
                        )
                    })
                    .collect();
                parts.push(ScenePart {
                    image,
                    ego,
                    hist,
                    cpref,
                    rowmap,
                    info,
                    anchors,
                    gumbel,
                    rounds,
                });
            }
            let mut goff = vec![0u32; s];
            for i in 1..s {
                goff[i] = goff[i - 1] + draws(reqs[i - 1]) as u32;
            }
            parts
                .into_par_iter()
                .zip(reqs.par_iter())
                .enumerate()
                .map(|(i, (mut p, r))| {
                    p.image.put(&r.image_features);
                    p.ego.put(&r.ego_status);
                    p.hist.put(&r.history);
                    let wbar = preference::normalise(&r.preference);
                    let pref = net.cond.scene(&wbar, &r.history, &r.ego_status);
                    p.cpref.put(&pref.critic);
                    p.rowmap.put(&[i as u32]);
                    let mut info = vec![r.iterations as u32, r.guidance as u32];
                    info.extend(r.preference.iter().map(|w| w.to_bits()));
                    info.extend(wbar.map(f32::to_bits));
                    info.push(goff[i]);
                    info.resize(pool::INFO, 0);
                    p.info.put(&info);
                    p.anchors.put(&params.vocabulary);
                    let g: Vec<f32> = (0..draws(r))
                        .map(|x| {
                            let (t, mc) = (x / (r.guidance * n), x % (r.guidance * n));
                            rng::gumbel(r.seed, t as u32, mc as u32) as f32
                        })
                        .collect();
                    p.gumbel.put(&g);
                    let mut noise = Vec::with_capacity(r.iterations);
                    for (t, (c_t, eps)) in p.rounds.iter_mut().enumerate() {
                        if t < r.iterations {
                            c_t.put(&net.cond.round_term(&pref, t));
                            let e = rng::diffusion_noise(r.seed, t as u32, n, d.p);
                            eps.put(&e);
                            noise.push(e);
                        } else {
                            c_t.zero();
                            eps.zero();
                        }
                    }
                    noise
                })
                .collect()
        };
        set.upload.unmap();
        set.upload_unmapped();
        noise.extend(chunk_noise);
        stats.bytes_uploaded += total;

        // The chunk's recording: built once per set and shape, then replayed.
        let active: Vec<usize> = (0..rounds)
            .map(|t| reqs.iter().filter(|r| r.iterations > t).count())
            .collect();
        let key = (s, active.clone(), opts.pareto_repeat, params.reuse_elites);
        let (graph, built) = set.graph(key, || {
            let mut rec = OpRecorder::default();
            let m0 = rec.mark();
            scene::encode(&mut rec, net, &set, s);
            let encode_ops = rec.counts(m0..rec.mark());
            let mut round_ops = Vec::new();
            for (t, &a) in active.iter().enumerate() {
                // The first `a` scenes (K > t) run this round; round t's history keeps stride `s`.
                // Round t's anchors are in its rows of the anchor history (the upload put
                // round 0's there, round t-1's Pareto step the others), and its Y1, T_pred
                // and r go straight to its rows of the other histories, where the splice, the
                // Pareto step and the readback find them: no copy, so every round of the
                // chunk runs in the scene encoding's one compute pass.
                // An elitist round whose elites are copies runs the network on the other
                // slots only, through compact rows (`reuse`).
                let mt = rec.mark();
                reuse::record(&mut rec, net, &set, params, (a, s, t));
                if d.elitist() && t > 0 {
                    pareto::splice(&mut rec, net, &set, a, s, t);
                }
                for _ in 0..=opts.pareto_repeat {
                    pareto::record(&mut rec, net, &set, a, s, t);
                }
                round_ops.push(rec.counts(mt..rec.mark()));
            }
            let mut g = rec.build(&net.gpu, &net.pipes);
            g.encode_ops = encode_ops;
            g.round_ops = round_ops;
            g
        });
        if built {
            stats.bytes_uploaded += graph.param_bytes;
        }
        if ci == 0 {
            stats.encode_ops = graph.encode_ops;
            stats.round_ops = graph.round_ops.clone();
        }
        let mut encoder = net
            .gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: None });
        for &(dst, off, bytes) in &upload.regions {
            if bytes > 0 {
                encoder.copy_buffer_to_buffer(&set.upload, off, dst, 0, bytes);
            }
        }
        graph.encode(&net.pipes, &mut encoder, opts.skip_compute);
        let rb = (rounds * s * span * 4) as u64;
        let cb = (rounds * s * n * O * 4) as u64;
        let ob = (rounds * s * pool::out_len(n) * 4) as u64;
        let mut read = 0;
        for (src, bytes) in [
            (&set.hist_anchors, rb),
            (&set.hist_y1, rb),
            (&set.hist_cand, rb),
            (&set.hist_rewards, cb),
            (&set.pout, ob),
        ] {
            if bytes > 0 {
                encoder.copy_buffer_to_buffer(src, 0, &set.readback, read, bytes);
            }
            read += bytes;
        }
        last = Some(net.gpu.queue.submit([encoder.finish()]));
        chunks.push(Chunk {
            set,
            start: ci * net.chunk,
            scenes: s,
            rounds,
            read,
        });
    }
    stats.chunks = chunks.len();
    stats.submits = chunks.len();
    let Some(last) = last else {
        return Ok(Vec::new());
    };

    let mut mapped = Vec::new();
    for c in &chunks {
        let (tx, rx) = std::sync::mpsc::channel();
        c.set
            .readback
            .map_async(wgpu::MapMode::Read, ..c.read.max(4), move |r| {
                let _ = tx.send(r);
            });
        mapped.push(rx);
        stats.bytes_read += c.read;
    }
    let waited = Instant::now();
    stats.host_before_wait = waited - t0;
    let done = net.gpu.wait(last);
    stats.wait = waited.elapsed();
    done?;

    let mut results = Vec::with_capacity(requests.len());
    let mut noise = noise.into_iter();
    for (c, rx) in chunks.iter().zip(mapped) {
        match rx.try_recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(net.gpu.fail(format!("mapping the readback buffer: {e}"))),
            Err(_) => {
                return Err(net
                    .gpu
                    .fail("the readback buffer was not mapped after its submission finished"))
            }
        }
        let view = c
            .set
            .readback
            .get_mapped_range(..c.read.max(4))
            .map_err(|e| {
                net.gpu
                    .fail(format!("reading the mapped readback buffer: {e}"))
            })?;
        let words: &[u32] = bytemuck::cast_slice(&view[..c.read as usize]);
        let floats: &[f32] = bytemuck::cast_slice(&view[..c.read as usize]);
        let rf = c.rounds * c.scenes * span;
        let cf = c.rounds * c.scenes * n * O;
        let anch = &floats[..rf];
        let y1 = &floats[rf..2 * rf];
        let cand = &floats[2 * rf..3 * rf];
        let rew = &floats[3 * rf..3 * rf + cf];
        let pout = &words[3 * rf + cf..];
        let chunk_noise: Vec<Vec<Vec<f32>>> = noise.by_ref().take(c.scenes).collect();
        let planned: Vec<SceneResult> = chunk_noise
            .into_par_iter()
            .enumerate()
            .map(|(i, noise)| {
                let req = requests[c.start + i];
                scene_result(d, req, c.scenes, i, noise, (anch, y1, cand, rew, pout))
            })
            .collect();
        drop(view);
        c.set.readback.unmap();
        stats.candidates += reuse::candidates_run(d, params, &planned);
        results.extend(planned);
    }
    // The upload buffers mapped again for the next call (their submissions are done).
    for c in &chunks {
        c.set.remap_upload();
    }
    net.gpu.wait_idle()?;
    Ok(results)
}

/// A chunk's readback: history of anchors, `Y1`, candidates, rewards; Pareto outputs.
type Readback<'a> = (&'a [f32], &'a [f32], &'a [f32], &'a [f32], &'a [u32]);

/// Scene `i` of a chunk of `scenes` from the chunk's readback.
fn scene_result(
    d: &super::Dims,
    req: &SceneRequest,
    scenes: usize,
    i: usize,
    noise: Vec<Vec<f32>>,
    (anch, y1, cand, rew, pout): Readback<'_>,
) -> SceneResult {
    let (n, span) = (d.n, d.n * d.p * 3);
    let ol = pool::out_len(n);
    let rounds: Vec<RoundResult> = noise
        .into_iter()
        .enumerate()
        .map(|(t, noise)| {
            let at = (t * scenes + i) * span;
            let po = &pout[(t * scenes + i) * ol..(t * scenes + i + 1) * ol];
            let ranks = po[..n].to_vec();
            let front: Vec<usize> = (0..n).filter(|&k| ranks[k] == 1).collect();
            let crowding = front
                .iter()
                .map(|&k| f64::from(f32::from_bits(po[n + k])))
                .collect();
            let guidance = if t + 1 < req.iterations {
                po[2 * n..2 * n + req.guidance]
                    .iter()
                    .map(|&g| g as usize)
                    .collect()
            } else {
                Vec::new()
            };
            // E' is 0 in the paper loop and the last round.
            let elites = po[3 * n + 2..3 * n + 2 + po[3 * n + 1] as usize]
                .iter()
                .map(|&e| e as usize)
                .collect();
            let ra = (t * scenes + i) * n * O;
            RoundResult {
                anchors: anch[at..at + span].to_vec(),
                noise,
                stage1_poses: y1[at..at + span].to_vec(),
                candidates: cand[at..at + span].to_vec(),
                rewards: rew[ra..ra + n * O].to_vec(),
                ranks,
                front,
                crowding,
                guidance,
                elites,
            }
        })
        .collect();
    let last = req.iterations - 1;
    let final_index = pout[(last * scenes + i) * ol + 3 * n] as usize;
    let len = d.p * 3;
    let trajectory = rounds[last].candidates[final_index * len..(final_index + 1) * len].to_vec();
    SceneResult {
        rounds,
        final_index,
        trajectory,
    }
}
