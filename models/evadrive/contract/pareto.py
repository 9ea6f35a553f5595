"""Pareto machinery of the multi-round loop (README §6, §9), numpy only (no torch).

Rewards are maximised. All functions take one scene's rewards r [N, 5] (float64).
"""
from __future__ import annotations

import numpy as np

from evadrive.contract import rng

TIE_DOMINANCE, TIE_BOUNDARY, TIE_GUIDANCE, TIE_FINAL, TIE_ELITE = 1, 2, 4, 8, 16
REWARD_TIE = 1e-5     # README §9: rewards within this are "the same" for a float32 backend
GUMBEL_TIE = 1e-3     # README §9: guidance scores within this are "the same"


def dominance(r: np.ndarray) -> np.ndarray:
    """D[a, b] = a dominates b: r_a >= r_b everywhere and > somewhere."""
    ge = (r[:, None, :] >= r[None, :, :]).all(-1)
    gt = (r[:, None, :] > r[None, :, :]).any(-1)
    return ge & gt


def non_dominated_sort(r: np.ndarray) -> np.ndarray:
    """Deb's fast non-dominated sort; ranks [N] int64, 1-based (front 1 = Pareto front)."""
    D = dominance(r)
    n_dominators = D.sum(0)            # how many candidates dominate each one
    ranks = np.zeros(len(r), dtype=np.int64)
    front = np.flatnonzero(n_dominators == 0)
    k = 1
    while front.size:
        ranks[front] = k
        n_dominators = n_dominators - D[front].sum(0)
        front = np.flatnonzero((n_dominators == 0) & (ranks == 0))
        k += 1
    return ranks


def pareto_front(ranks: np.ndarray) -> np.ndarray:
    """Indices of rank-1 candidates, ascending."""
    return np.flatnonzero(ranks == 1).astype(np.int64)


def crowding_distance(F: np.ndarray) -> np.ndarray:
    """pymoo 0.6.2's calc_crowding_distance behind its duplicate filter (README §6.3).

    F [n, O] are the front's rewards in front order. Returns d [n] float64.
    """
    F = np.asarray(F, dtype=np.float64)
    n, n_obj = F.shape
    if n <= 2:
        return np.full(n, np.inf)
    # exact duplicates after their first occurrence get 0 and are left out
    unique = [i for i in range(n) if not any(np.array_equal(F[i], F[j]) for j in range(i))]
    U = F[unique]
    contrib = np.zeros((len(unique), n_obj))
    for o in range(n_obj):
        order = np.argsort(U[:, o], kind="stable")   # ties keep index order
        f = U[order, o]
        span = f[-1] - f[0]
        if span == 0.0:
            continue                                # zero range adds 0, boundaries included
        c = np.empty(len(f))
        c[0] = c[-1] = np.inf
        c[1:-1] = (f[1:-1] - f[:-2]) / span + (f[2:] - f[1:-1]) / span
        contrib[order, o] = c
    total = contrib[:, 0].copy()
    for o in range(1, n_obj):                       # objective order
        total += contrib[:, o]
    d = np.zeros(n)
    d[unique] = total / n_obj
    return d


def guidance_logits(d: np.ndarray, tau: float, s=None, tau_w: float = 1.0) -> np.ndarray:
    """l = min(max(d, 0), 1) / tau (+inf counts as 1), plus s / tau_w in the elitist loop
    (s = wbar . r of each front member), so the draws follow the caller's preference."""
    l = np.minimum(np.maximum(d, 0.0), 1.0) / tau
    return l if s is None else l + np.asarray(s, dtype=np.float64) / tau_w


def sample_guidance(front, crowding, n_draws, n_candidates, seed, rnd, tau, s=None, tau_w=1.0):
    """Gumbel-max draws over the front (README §6.4); s [|P|] (elitist loop) adds s / tau_w.

    Returns (g [M] int64 candidate indices, gap [M]: best minus second-best score, +inf for a
    front of one point).
    """
    front = np.asarray(front, dtype=np.int64)
    logits = guidance_logits(crowding, tau, s, tau_w)
    G = rng.gumbel_noise(seed, rnd, n_draws, n_candidates)[:, front]  # [M, |P|]
    scores = logits[None, :] + G
    best = np.argmax(scores, axis=1)            # first maximum = lowest candidate index
    if len(front) > 1:
        top2 = np.sort(scores, axis=1)[:, -2:]
        gap = top2[:, 1] - top2[:, 0]
    else:
        gap = np.full(n_draws, np.inf)
    return front[best], gap


def step(parent: np.ndarray, refined: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """README §6 step 2: rows (1 - alpha_n) parent_n + alpha_n refined_n (alpha [N]; parent and
    refined [N, ...]); alpha 0 is the parent's row and alpha 1 the refined one, exactly."""
    a = np.asarray(alpha, dtype=np.float64).reshape((-1,) + (1,) * (parent.ndim - 1))
    out = np.where(a == 0.0, parent, (1.0 - a) * parent + a * refined)
    return np.where(a == 1.0, refined, out)


def weighted_scores(r: np.ndarray, w) -> np.ndarray:
    """w . r per row, summed in objective order."""
    w = np.asarray(w, dtype=np.float64)
    s = w[0] * r[:, 0]
    for o in range(1, r.shape[1]):
        s = s + w[o] * r[:, o]
    return s


def elites(rewards, front, w, n_elite):
    """README §6.5: the min(n_elite, |P|) front members of highest w . r (descending, lowest
    index first on a tie), and the smallest gap between adjacent scores among the first E' + 1
    (+inf when there is no such pair)."""
    front = np.asarray(front, dtype=np.int64)
    s = weighted_scores(rewards[front], w)
    order = np.lexsort((front, -s))                 # descending score, then ascending index
    e = min(n_elite, len(front))
    top = s[order][:e + 1]
    gap = float(np.min(top[:-1] - top[1:])) if len(top) > 1 else np.inf
    return front[order[:e]], gap


def select_final(rewards, front, w):
    """Member of the front maximising w . r (lowest index on an exact tie); (index, gap)."""
    front = np.asarray(front, dtype=np.int64)
    s = weighted_scores(rewards[front], w)
    best = int(front[np.argmax(s)])
    gap = float(np.diff(np.sort(s)[-2:])[0]) if len(front) > 1 else np.inf
    return best, gap


def tie_flags(rewards, front, guidance_gaps=None, final_gap=None, elite_gap=None) -> int:
    """README §9 near-tie bitmask of one round."""
    flags = 0
    diff = rewards[:, None, :] - rewards[None, :, :]
    robust = (diff > REWARD_TIE).any(-1) & (diff < -REWARD_TIE).any(-1)
    close = (np.abs(diff) < REWARD_TIE).any(-1)
    amb = close & ~robust
    np.fill_diagonal(amb, False)
    if amb.any():
        flags |= TIE_DOMINANCE
    if len(front) > 2:  # fronts of <= 2 points are all +inf whatever their order
        f = np.sort(rewards[front], axis=0)
        if ((f[1] - f[0]) < REWARD_TIE).any() or ((f[-1] - f[-2]) < REWARD_TIE).any():
            flags |= TIE_BOUNDARY
    if guidance_gaps is not None and (np.asarray(guidance_gaps) < GUMBEL_TIE).any():
        flags |= TIE_GUIDANCE
    if final_gap is not None and final_gap < REWARD_TIE:
        flags |= TIE_FINAL
    if elite_gap is not None and elite_gap < REWARD_TIE:
        flags |= TIE_ELITE
    return flags
