"""Pareto functions against pymoo 0.6.2 (README §6), and the near-tie flags (§9). No torch."""
import subprocess
import sys

import numpy as np

from evadrive.contract import pareto
from evadrive.contract import rng

from pymoo.operators.survival.rank_and_crowding.metrics import (  # noqa: E402
    FunctionalDiversity, calc_crowding_distance)
from pymoo.util.nds.non_dominated_sorting import NonDominatedSorting  # noqa: E402

CROWDING = FunctionalDiversity(calc_crowding_distance, filter_out_duplicates=True)


def pymoo_ranks(r):
    _, rank = NonDominatedSorting().do(-r, return_rank=True)   # pymoo minimises
    return np.asarray(rank) + 1


def reward_sets():
    g = np.random.default_rng(2)
    sets = []
    for i in range(400):
        n = int(g.integers(1, 65))
        r = g.random((n, 5))
        if i % 4 == 1:
            r = np.round(r * 4) / 4                     # many ties
        if i % 5 == 2 and n > 1:
            r[g.integers(0, n, size=n // 2)] = r[0]     # exact duplicates
        if i % 6 == 3:
            r[:, g.integers(5)] = 0.5                   # zero-range objective
        sets.append(r)
    sets += [np.full((7, 5), 0.3), np.full((1, 5), 0.2), np.array([[0.1] * 5, [0.2] * 5]),
             np.array([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0.0]]),                  # front of 2
             np.array([[1, 0, 0, 0, 0], [0, 1, 0, 0, 0], [0.5, 0.5, 0, 0, 0], [0.5, 0.5, 0, 0, 0.0]]),
             np.eye(5), np.vstack([np.eye(5), np.eye(5)])]
    return sets


def test_ranks_match_pymoo():
    for r in reward_sets():
        np.testing.assert_array_equal(pareto.non_dominated_sort(r), pymoo_ranks(r))


def test_crowding_matches_pymoo_exactly():
    for r in reward_sets():
        front = pareto.pareto_front(pareto.non_dominated_sort(r))
        for F in (r, r[front]):                      # any point set, and the actual front
            ours, ref = pareto.crowding_distance(F), CROWDING.do(F)
            assert ours.dtype == np.float64
            np.testing.assert_array_equal(ours, ref)


def test_crowding_edge_cases():
    assert np.isinf(pareto.crowding_distance(np.random.rand(2, 5))).all()
    assert np.isinf(pareto.crowding_distance(np.random.rand(1, 5))).all()
    np.testing.assert_array_equal(pareto.crowding_distance(np.full((4, 5), 0.5)), 0.0)
    F = np.array([[0.1, 0.5, 0.5, 0.5, 0.5], [0.3, 0.5, 0.5, 0.5, 0.5], [0.2, 0.5, 0.5, 0.5, 0.5],
                  [0.2, 0.5, 0.5, 0.5, 0.5]])
    d = pareto.crowding_distance(F)
    # one objective with range 0.2: interior point 2 adds (0.1 + 0.1)/0.2 = 1, divided by 5
    np.testing.assert_array_equal(d, [np.inf, np.inf, 0.2, 0.0])


def test_front_is_ascending_rank_one():
    r = np.random.default_rng(5).random((64, 5))
    ranks = pareto.non_dominated_sort(r)
    front = pareto.pareto_front(ranks)
    assert (np.diff(front) > 0).all() and (ranks[front] == 1).all()
    D = pareto.dominance(r)
    assert not D[:, front].any()                      # nobody dominates a front member


def test_guidance_is_gumbel_max():
    g = np.random.default_rng(1)
    r = g.random((16, 5))
    front = pareto.pareto_front(pareto.non_dominated_sort(r))
    d = pareto.crowding_distance(r[front])
    picks, gaps = pareto.sample_guidance(front, d, 6, 16, seed=99, rnd=1, tau=0.5)
    for m in range(6):
        scores = {int(n): min(max(dn, 0), 1) / 0.5 + float(rng.gumbel(99, 1, m * 16 + n))
                  for n, dn in zip(front, d)}
        best = max(scores.values())
        assert picks[m] == min(n for n, s in scores.items() if s == best)
        ordered = sorted(scores.values())
        assert gaps[m] == ordered[-1] - ordered[-2]
    assert set(picks) <= set(front)
    one, gap = pareto.sample_guidance(np.array([3]), np.array([np.inf]), 4, 16, 1, 0, 0.5)
    assert (one == 3).all() and np.isinf(gap).all()


def test_guidance_distribution_follows_logits():
    front, d = np.array([0, 1]), np.array([0.0, 1.0])
    picks, _ = pareto.sample_guidance(front, d, 20000, 2, seed=3, rnd=0, tau=0.5)
    # softmax([0, 2]) = [0.119, 0.881]
    assert abs((picks == 1).mean() - 1 / (1 + np.exp(-2))) < 0.01


def test_final_selection():
    r = np.array([[0.9, 0.1, 0.1, 0.1, 0.1], [0.1, 0.9, 0.1, 0.1, 0.1], [0.1, 0.1, 0.1, 0.1, 0.9]])
    front = np.array([0, 1, 2])
    assert pareto.select_final(r, front, [1, 0, 0, 0, 0])[0] == 0
    assert pareto.select_final(r, front, [0, 0, 0, 0, 2])[0] == 2
    idx, gap = pareto.select_final(r, front, [1, 1, 0, 0, 0])     # exact tie -> lowest index
    assert idx == 0 and gap == 0.0


def test_tie_flags():
    r = np.array([[0.5, 0.2, 0.3, 0.4, 0.6], [0.1, 0.8, 0.3 + 2e-6, 0.1, 0.2]])  # robustly incomparable
    front = pareto.pareto_front(pareto.non_dominated_sort(r))
    assert pareto.tie_flags(r, front) == 0
    r2 = np.array([[0.5, 0.2, 0.3, 0.4, 0.6], [0.4, 0.1, 0.3 + 2e-6, 0.3, 0.5]])  # dominated but close
    assert pareto.tie_flags(r2, np.array([0])) & pareto.TIE_DOMINANCE
    r3 = np.array([[0.9, 0.1, 0.5, 0.5, 0.5], [0.1, 0.9, 0.2, 0.8, 0.4], [0.9 - 5e-6, 0.5, 0.8, 0.1, 0.1]])
    assert pareto.tie_flags(r3, np.array([0, 1, 2])) == pareto.TIE_BOUNDARY
    assert pareto.tie_flags(r, front, guidance_gaps=[0.5, 1e-4]) & pareto.TIE_GUIDANCE
    assert pareto.tie_flags(r, front, final_gap=1e-6) & pareto.TIE_FINAL


def test_numpy_modules_do_not_import_torch():
    code = ("import sys, evadrive.contract.pareto, evadrive.contract.rng, evadrive.contract.config, "
            "evadrive.contract.st_io; sys.exit(sys.modules.get('torch') is not None)")
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
