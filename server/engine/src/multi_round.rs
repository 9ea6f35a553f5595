//! The multi-round loop of models/README.md §6 (the paper's Algorithms 1 and 2), written once
//! for every backend: per round the backend proposes and scores candidates; the loop sorts,
//! crowds, samples guidance and builds the next round's anchors.

use crate::backend::{Backend, EncodedScene, RoundJob, SceneInput};
use crate::manifest::O;
use crate::pareto::{self, Reward};
use crate::rng;
use crate::types::{RoundResult, SceneRequest, SceneResult};
use rayon::prelude::*;

/// The loop's view of the model: sizes, `tau` and the round-0 anchor vocabulary.
#[derive(Debug, Clone)]
pub struct LoopParams {
    pub n_candidates: usize,
    pub n_poses: usize,
    pub tau: f64,
    /// `anchors [N, P, 3]`, metric.
    pub vocabulary: Vec<f32>,
}

/// Runs every scene for its own `K` rounds. Requests must already be validated.
pub fn run(
    backend: &dyn Backend,
    params: &LoopParams,
    requests: &[SceneRequest],
) -> Vec<SceneResult> {
    let inputs: Vec<SceneInput<'_>> = requests
        .iter()
        .map(|r| SceneInput {
            ego_status: &r.ego_status,
            history: &r.history,
            image_features: &r.image_features,
        })
        .collect();
    let encoded: Vec<EncodedScene> = backend.encode_scenes(&inputs);
    let mut anchors: Vec<Vec<f32>> = vec![params.vocabulary.clone(); requests.len()];
    let mut rounds: Vec<Vec<RoundResult>> = vec![Vec::new(); requests.len()];
    let k_max = requests.iter().map(|r| r.iterations).max().unwrap_or(0);

    for t in 0..k_max {
        let active: Vec<usize> = (0..requests.len())
            .filter(|&s| requests[s].iterations > t)
            .collect();
        let noise: Vec<Vec<f32>> = active
            .par_iter()
            .map(|&s| {
                rng::diffusion_noise(
                    requests[s].seed,
                    t as u32,
                    params.n_candidates,
                    params.n_poses,
                )
            })
            .collect();
        let mut jobs: Vec<RoundJob<'_>> = active
            .iter()
            .zip(&noise)
            .map(|(&s, eps)| RoundJob {
                scene: &encoded[s],
                anchors: &anchors[s],
                noise: eps,
                stage1_poses: Vec::new(),
                candidates: Vec::new(),
                rewards: Vec::new(),
            })
            .collect();
        backend.round(&mut jobs);

        let results: Vec<RoundResult> = active
            .par_iter()
            .zip(jobs.into_par_iter())
            .map(|(&s, job)| select(params, &requests[s], t, job))
            .collect();
        for (&s, result) in active.iter().zip(results) {
            if !result.guidance.is_empty() {
                anchors[s] = next_anchors(params, &result);
            }
            rounds[s].push(result);
        }
    }

    requests
        .iter()
        .zip(rounds)
        .map(|(req, rounds)| {
            let last = rounds.last().expect("K >= 1");
            let rewards = as_rewards(&last.rewards);
            let w = req.preference.map(f64::from);
            let final_index = pareto::select_final(&last.front, &rewards, &w);
            let len = params.n_poses * 3;
            let trajectory = last.candidates[final_index * len..(final_index + 1) * len].to_vec();
            SceneResult {
                rounds,
                final_index,
                trajectory,
            }
        })
        .collect()
}

fn as_rewards(flat: &[f32]) -> Vec<Reward> {
    flat.chunks_exact(O)
        .map(|r| std::array::from_fn(|k| f64::from(r[k])))
        .collect()
}

/// Steps 2-4 of round `t` for one scene.
fn select(params: &LoopParams, req: &SceneRequest, t: usize, job: RoundJob<'_>) -> RoundResult {
    let rewards = as_rewards(&job.rewards);
    let ranks = pareto::non_dominated_ranks(&rewards);
    let front = pareto::front(&ranks);
    let front_rewards: Vec<Reward> = front.iter().map(|&n| rewards[n]).collect();
    let crowding = pareto::crowding_distance(&front_rewards);
    let guidance = if t + 1 < req.iterations {
        pareto::guidance(
            &front,
            &crowding,
            params.tau,
            params.n_candidates,
            req.guidance,
            req.seed,
            t as u32,
        )
    } else {
        Vec::new()
    };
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
    }
}

/// Step 5: slot `n` of the next round takes guidance trajectory `g[n mod M]`.
fn next_anchors(params: &LoopParams, round: &RoundResult) -> Vec<f32> {
    let len = params.n_poses * 3;
    let g = &round.guidance;
    (0..params.n_candidates)
        .flat_map(|n| {
            let c = g[n % g.len()];
            round.candidates[c * len..(c + 1) * len].iter().copied()
        })
        .collect()
}
