"""The multi-round loop of README §6 over a batch of scenes (the elitist loop or the paper's).

The network runs in torch (float64 for the golden vectors, float32 for the benchmark); the
Pareto machinery, RNG and selection are the numpy functions of evadrive/contract/pareto.py / evadrive/contract/rng.py, run per
scene in float64. Scenes are independent: each has its own K, M, preference and seed, and
rounds a scene does not need are not computed for it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np
import torch

from evadrive.contract import pareto
from evadrive.contract import rng


@dataclass
class Request:
    ego_status: np.ndarray        # [E]
    history: np.ndarray           # [M_h, 3]
    image_features: np.ndarray    # [L, D_f]
    preference: np.ndarray        # [5]
    iterations: int               # K
    guidance: int                 # M
    seed: int


@dataclass
class Round:
    anchors: np.ndarray           # [N, P, 3] metric
    noise: np.ndarray             # [N, P, 3] eps
    stage1_poses: np.ndarray      # [N, P, 3] normalised
    candidates: np.ndarray        # [N, P, 3] metric
    rewards: np.ndarray           # [N, 5]
    ranks: np.ndarray             # [N] 1-based
    front: np.ndarray             # [|P_t|] ascending
    crowding: np.ndarray          # [|P_t|]
    guidance: Optional[np.ndarray]  # [M], rounds t < K-1
    elites: Optional[np.ndarray]  # [E'], elitist rounds t < K-1
    tie: int                      # README §9 bitmask


@dataclass
class Result:
    rounds: List[Round] = field(default_factory=list)
    final_index: int = -1
    trajectory: Optional[np.ndarray] = None


def _stack(arrays, dtype):
    return torch.from_numpy(np.stack([np.asarray(a, dtype=np.float64) for a in arrays])).to(dtype)


def critic_scene(actor, traj, inputs, active=None):
    """The gather critic's inputs (critic.Critic.forward's `scene`) for the candidates traj
    [B, N, P, 3] of the scenes `active` of inputs (ego, history, image features); None for the
    pooled critic, which reads A_hat alone."""
    if not actor.cfg.gather:
        return None
    ego, history, image = inputs if active is None else (x[active] for x in inputs)
    return traj, actor.poses.norm(traj), actor.poses.norm(history), ego, image


@torch.inference_mode()
def plan(actor, critic, requests: List[Request], dtype=torch.float64, trace: bool = True) -> List[Result]:
    """Run every request; actor/critic must already be in `dtype`.

    trace=False skips the golden-only work (tie flags, per-round copies) for benchmarking.
    """
    cfg = actor.cfg
    N, P = cfg.n_candidates, cfg.n_poses
    for q in requests:
        if not 1 <= q.iterations <= cfg.max_iterations:
            raise ValueError(f"iterations {q.iterations} outside 1..{cfg.max_iterations}")
        if not 1 <= q.guidance <= N:
            raise ValueError(f"guidance {q.guidance} outside 1..{N}")
    results = [Result() for _ in requests]
    elitist = cfg.loop == "elitist"
    wbar = np.stack([cfg.preference_bar(q.preference) for q in requests])
    inputs = (_stack([q.ego_status for q in requests], dtype), _stack([q.history for q in requests], dtype),
              _stack([q.image_features for q in requests], dtype))
    cache = actor.encode_scene(*inputs, _stack(wbar, dtype))
    vocab = actor.anchors.detach().to("cpu", torch.float64).numpy()
    anchors = [vocab] * len(requests)        # round t's anchors, per scene (metric, float64)
    parents = [None] * len(requests)         # (y1, candidates, rewards, E') of each slot's parent
    for t in range(max(q.iterations for q in requests)):
        active = [s for s, q in enumerate(requests) if q.iterations > t]
        sub = cache if len(active) == len(requests) else cache.select(torch.tensor(active))
        eps = [rng.diffusion_noise(requests[s].seed, t, N, P) for s in active]
        y1, traj, a_hat = actor.propose(sub, _stack([anchors[s] for s in active], dtype), _stack(eps, dtype), t)
        rewards = critic(a_hat, sub.wbar, critic_scene(actor, traj, inputs, active)).to(torch.float64).numpy()
        traj = traj.to(torch.float64).numpy()
        y1 = y1.to(torch.float64).numpy()
        for i, s in enumerate(active):
            q = requests[s]
            if parents[s] is not None:       # step 2: each slot steps from its parent
                py, pt, pr, e = parents[s]
                a = np.full(N, cfg.offspring_step)
                a[:e] = cfg.elite_step
                y1[i], traj[i], rewards[i] = (pareto.step(p, x, a) for p, x in
                                              ((py, y1[i]), (pt, traj[i]), (pr, rewards[i])))
            r = rewards[i]
            ranks = pareto.non_dominated_sort(r)
            front = pareto.pareto_front(ranks)
            crowd = pareto.crowding_distance(r[front])
            g = gaps = final_gap = elite = elite_gap = None
            used = anchors[s]
            if t < q.iterations - 1:
                score = pareto.weighted_scores(r[front], wbar[s]) if elitist else None
                g, gaps = pareto.sample_guidance(front, crowd, q.guidance, N, q.seed, t, cfg.tau,
                                                 score, cfg.tau_preference)
                if elitist:
                    elite, elite_gap = pareto.elites(r, front, q.preference, cfg.n_elite)
                    e = len(elite)
                    slots = np.concatenate([elite, g[np.arange(N - e) % q.guidance]])
                    parents[s] = (y1[i][slots].copy(), traj[i][slots].copy(), r[slots].copy(), e)
                else:
                    slots = g[np.arange(N) % q.guidance]          # slot n takes g[n mod M]
                anchors[s] = traj[i][slots]
            else:
                idx, final_gap = pareto.select_final(r, front, q.preference)
                results[s].final_index = idx
                results[s].trajectory = traj[i][idx].copy()
            if trace:
                results[s].rounds.append(Round(
                    anchors=np.array(used), noise=eps[i], stage1_poses=y1[i].copy(),
                    candidates=traj[i].copy(), rewards=r.copy(), ranks=ranks, front=front,
                    crowding=crowd, guidance=g, elites=elite,
                    tie=pareto.tie_flags(r, front, gaps, final_gap, elite_gap)))
    return results
