//! The multi-round loop of models/README.md §6 (the paper's Algorithms 1 and 2) and its elitist
//! variant (models/README.md §6), written once for every backend: per round the backend proposes
//! and scores candidates; the loop splices in the last round's elites, sorts, crowds, samples
//! guidance, keeps the elites and builds the next round's anchors.

use crate::backend::{Backend, RoundJob, SceneInput};
use crate::error::DeviceFault;
use crate::loop_params::LoopParams;
use crate::manifest::{Loop, O};
use crate::pareto::{self, Reward};
use crate::preference;
use crate::rng;
use crate::types::{RoundResult, SceneRequest, SceneResult};
use crate::validation::ValidScene;
use rayon::prelude::*;

/// Runs every scene for its own `K` rounds. Requests must already be validated; a device
/// fault of the backend ends the run.
pub fn run<B: Backend>(
    backend: &B,
    params: &LoopParams,
    requests: &[ValidScene],
) -> Result<Vec<SceneResult>, DeviceFault> {
    let inputs: Vec<SceneInput<'_>> = requests
        .iter()
        .map(|r| SceneInput {
            ego_status: &r.ego_status,
            history: &r.history,
            image_features: &r.image_features,
            wbar: preference::normalise(&r.preference),
        })
        .collect();
    let encoded: Vec<B::Scene> = backend.encode_scenes(&inputs)?;
    let mut anchors: Vec<Vec<f32>> = vec![params.vocabulary.clone(); requests.len()];
    let mut rounds: Vec<Vec<RoundResult>> = vec![Vec::new(); requests.len()];
    let k_max = requests.iter().map(|r| r.iterations).max().unwrap_or(0);

    for t in 0..k_max {
        let active: Vec<usize> = (0..requests.len())
            .filter(|&s| requests[s].iterations > t)
            .collect();
        let noise: Vec<Vec<f32>> = active
            .par_iter()
            .map(|&s| rng::diffusion_noise(requests[s].seed, t as u32, params.n, params.p))
            .collect();
        let mut jobs: Vec<RoundJob<'_, B::Scene>> = active
            .iter()
            .zip(&noise)
            .map(|(&s, eps)| RoundJob {
                scene: &encoded[s],
                round: t,
                anchors: &anchors[s],
                noise: eps,
                reused: reused(params, rounds[s].last()),
                stage1_poses: Vec::new(),
                candidates: Vec::new(),
                rewards: Vec::new(),
            })
            .collect();
        backend.round(&mut jobs)?;

        let results: Vec<RoundResult> = active
            .par_iter()
            .zip(jobs.into_par_iter())
            .map(|(&s, job)| select(params, &requests[s], t, job, rounds[s].last()))
            .collect();
        for (&s, result) in active.iter().zip(results) {
            if !result.guidance.is_empty() {
                anchors[s] = next_anchors(params, &result);
            }
            rounds[s].push(result);
        }
    }

    Ok(requests
        .iter()
        .zip(rounds)
        .map(|(req, rounds)| {
            let last = rounds.last().expect("K >= 1");
            let rewards = as_rewards(&last.rewards);
            let w = req.preference.map(f64::from);
            let final_index = pareto::select_final(&last.front, &rewards, &w);
            let len = params.p * 3;
            let trajectory = last.candidates[final_index * len..(final_index + 1) * len].to_vec();
            SceneResult {
                rounds,
                final_index,
                trajectory,
            }
        })
        .collect())
}

/// How many of this round's first slots the splice overwrites with exact copies: the
/// previous round's elites when `elite_step` is 0 (format 2's semantics), else none. The
/// backend skips them.
fn reused(params: &LoopParams, previous: Option<&RoundResult>) -> usize {
    let copies = params.loop_kind == Loop::Elitist && params.elite_step == 0.0;
    match previous {
        Some(prev) if copies && params.reuse_elites => prev.elites.len(),
        _ => 0,
    }
}

fn as_rewards(flat: &[f32]) -> Vec<Reward> {
    flat.chunks_exact(O)
        .map(|r| std::array::from_fn(|k| f64::from(r[k])))
        .collect()
}

/// Steps 2-5 of round `t` for one scene; `previous` is its round `t-1`.
fn select<S>(
    params: &LoopParams,
    req: &SceneRequest,
    t: usize,
    mut job: RoundJob<'_, S>,
    previous: Option<&RoundResult>,
) -> RoundResult {
    let elitist = params.loop_kind == Loop::Elitist;
    if let Some(prev) = previous.filter(|_| elitist) {
        splice(params, prev, &mut job);
    }
    let rewards = as_rewards(&job.rewards);
    let ranks = pareto::non_dominated_ranks(&rewards);
    let front = pareto::front(&ranks);
    let front_rewards: Vec<Reward> = front.iter().map(|&n| rewards[n]).collect();
    let crowding = pareto::crowding_distance(&front_rewards);
    let (mut guidance, mut elites) = (Vec::new(), Vec::new());
    if t + 1 < req.iterations {
        let logits = if elitist {
            let wbar = preference::normalise(&req.preference).map(f64::from);
            let tau_w = params.tau_preference;
            pareto::elitist_logits(&front, &crowding, &rewards, &wbar, params.tau, tau_w)
        } else {
            pareto::guidance_logits(&crowding, params.tau)
        };
        let (n, m) = (params.n, req.guidance);
        guidance = pareto::draw(&front, &logits, n, m, req.seed, t as u32);
        if elitist {
            let w = req.preference.map(f64::from);
            elites = pareto::elites(&front, &rewards, &w, params.n_elite);
        }
    }
    RoundResult {
        anchors: job.anchors.to_vec(),
        noise: job.noise.to_vec(),
        stage1_poses: job.stage1_poses,
        candidates: job.candidates,
        rewards: job.rewards,
        ranks,
        front,
        crowding,
        guidance,
        elites,
    }
}

/// Step 2 (elitist, `t >= 1`): slot `n`'s stage-I poses, candidate and rewards become
/// `(1 - a) parent + a refined`, its parent being the previous round's row its anchor came
/// from (elite `e_n`, then the guidance draws) and `a` the manifest's `elite_step` or
/// `offspring_step`. Format 2's (0, 1) copies each elite with the scores it was chosen for and
/// keeps the network's rows elsewhere, exactly.
fn splice<S>(params: &LoopParams, prev: &RoundResult, job: &mut RoundJob<'_, S>) {
    let len = params.p * 3;
    for n in 0..params.n {
        let (c, a) = match prev.elites.get(n) {
            Some(&e) => (e, params.elite_step),
            None => (parent(prev, n), params.offspring_step),
        };
        let (dst, src) = (n * len..(n + 1) * len, c * len..(c + 1) * len);
        step(
            &mut job.stage1_poses[dst.clone()],
            &prev.stage1_poses[src.clone()],
            a,
        );
        step(&mut job.candidates[dst], &prev.candidates[src], a);
        step(
            &mut job.rewards[n * O..(n + 1) * O],
            &prev.rewards[c * O..(c + 1) * O],
            a,
        );
    }
}

/// `x <- (1 - a) p + a x`, elementwise; `a = 0` copies `p` and `a = 1` keeps `x`, exactly.
fn step(x: &mut [f32], p: &[f32], a: f32) {
    if a == 0.0 {
        x.copy_from_slice(p);
    } else if a != 1.0 {
        for (x, &p) in x.iter_mut().zip(p) {
            *x = (1.0 - a) * p + a * *x;
        }
    }
}

/// The previous round's candidate that slot `n >= E'` of this round was refined from.
fn parent(round: &RoundResult, n: usize) -> usize {
    let (g, e) = (&round.guidance, &round.elites);
    g[(n - e.len()) % g.len()]
}

/// Step 6: slot `n < E'` of the next round takes elite `e_n`, slot `n >= E'` guidance
/// trajectory `g[(n - E') mod M]` (`E' = 0` in the paper loop).
fn next_anchors(params: &LoopParams, round: &RoundResult) -> Vec<f32> {
    let len = params.p * 3;
    (0..params.n)
        .flat_map(|n| {
            let c = round
                .elites
                .get(n)
                .copied()
                .unwrap_or_else(|| parent(round, n));
            round.candidates[c * len..(c + 1) * len].iter().copied()
        })
        .collect()
}
