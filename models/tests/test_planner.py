"""The multi-round loop (README §6): determinism and independence of scenes. Needs torch."""
import numpy as np
import pytest

import torch  # noqa: E402  (a required dependency: missing it must fail, not skip)

from evadrive.golden import vectors as golden  # noqa: E402
from evadrive.contract import pareto
from evadrive.contract.export import load  # noqa: E402
from evadrive.contract.planner import Request, plan  # noqa: E402
from conftest import MODELS  # noqa: E402


@pytest.fixture(scope="module")
def model():
    return load(MODELS / "tiny", dtype=torch.float64)


def requests(cfg):
    scenes = [golden.make_scene(cfg, s) for s in range(3)]
    w = np.array([0.2, 0.1, 0.4, 0.1, 0.2], dtype=np.float32)
    return [Request(*scenes[0], preference=w, iterations=3, guidance=4, seed=11),
            Request(*scenes[1], preference=w[::-1].copy(), iterations=1, guidance=2, seed=2 ** 40 + 3),
            Request(*scenes[2], preference=w, iterations=4, guidance=16, seed=5),
            Request(*scenes[0], preference=w, iterations=2, guidance=1, seed=12)]


def same(a, b, rtol=0.0):
    """Identical discrete outputs; floats equal (rtol=0) or within rtol (other batch shapes:
    BLAS blocking depends on the number of rows, so float64 rounding may move at 1e-15)."""
    assert a.final_index == b.final_index
    np.testing.assert_allclose(a.trajectory, b.trajectory, rtol=rtol, atol=rtol)
    assert len(a.rounds) == len(b.rounds)
    for ra, rb in zip(a.rounds, b.rounds):
        for k in ("ranks", "front"):
            np.testing.assert_array_equal(getattr(ra, k), getattr(rb, k), err_msg=k)
        np.testing.assert_array_equal(ra.noise, rb.noise)
        for k in ("anchors", "stage1_poses", "candidates", "rewards", "crowding"):
            np.testing.assert_allclose(getattr(ra, k), getattr(rb, k), rtol=rtol, atol=rtol, err_msg=k)
        assert (ra.guidance is None) == (rb.guidance is None)
        if ra.guidance is not None:
            np.testing.assert_array_equal(ra.guidance, rb.guidance)


def test_same_seed_same_output(model):
    actor, critic, cfg = model
    a, b = plan(actor, critic, requests(cfg)), plan(actor, critic, requests(cfg))
    for x, y in zip(a, b):
        same(x, y)


def test_scene_independent_of_batch(model):
    actor, critic, cfg = model
    reqs = requests(cfg)
    batch = plan(actor, critic, reqs)
    for s, q in enumerate(reqs):
        same(plan(actor, critic, [q])[0], batch[s], rtol=1e-12)      # alone
    rev = plan(actor, critic, reqs[::-1])                               # reordered
    for s in range(len(reqs)):
        same(rev[len(reqs) - 1 - s], batch[s], rtol=1e-12)


def test_different_seed_different_noise(model):
    actor, critic, cfg = model
    q = requests(cfg)[0]
    a = plan(actor, critic, [q])[0]
    q.seed += 1
    b = plan(actor, critic, [q])[0]
    assert not np.array_equal(a.rounds[0].noise, b.rounds[0].noise)


def test_loop_semantics(model):
    actor, critic, cfg = model
    res = plan(actor, critic, requests(cfg))
    for q, r in zip(requests(cfg), res):
        assert len(r.rounds) == q.iterations
        np.testing.assert_array_equal(r.rounds[0].anchors, actor.anchors.double().numpy())
        for t, rd in enumerate(r.rounds):
            assert (rd.guidance is None) == (t == q.iterations - 1)
            if rd.guidance is not None:
                assert len(rd.guidance) == q.guidance and set(rd.guidance) <= set(rd.front)
                nxt, e = r.rounds[t + 1], len(rd.elites)
                # README §6: elites (best w . r first) take slots 0..E'-1, unchanged; the rest
                # start from the guidance
                assert e == min(cfg.n_elite, len(rd.front)) and set(rd.elites) <= set(rd.front)
                s = pareto.weighted_scores(rd.rewards[rd.elites], q.preference)
                assert (np.diff(s) <= 0).all()
                for n in range(cfg.n_candidates):
                    src = rd.elites[n] if n < e else rd.guidance[(n - e) % q.guidance]
                    np.testing.assert_array_equal(nxt.anchors[n], rd.candidates[src])
                for n in range(e):         # format 2's steps (0, 1): an elite is copied
                    for key in ("stage1_poses", "candidates", "rewards"):
                        np.testing.assert_array_equal(getattr(nxt, key)[n], getattr(rd, key)[rd.elites[n]])
                # the best preference score so far is never lost
                assert pareto.weighted_scores(nxt.rewards[nxt.front], q.preference).max() >= s[0]
            else:
                assert rd.elites is None
        last = r.rounds[-1]
        assert r.final_index in last.front
        np.testing.assert_array_equal(r.trajectory, last.candidates[r.final_index])
        assert r.final_index == pareto.select_final(last.rewards, last.front, q.preference)[0]


def test_float32_close_to_float64():
    a64, c64, cfg = load(MODELS / "tiny", dtype=torch.float64)
    a32, c32, _ = load(MODELS / "tiny")
    q = requests(cfg)[:1]
    r64, r32 = plan(a64, c64, q)[0], plan(a32, c32, q, dtype=torch.float32)[0]
    x, y = r64.rounds[0].rewards, r32.rounds[0].rewards
    assert np.abs(x - y).max() / max(np.abs(x).max(), 1) < 1e-4


def test_rejects_bad_requests(model):
    actor, critic, cfg = model
    q = requests(cfg)[0]
    q.iterations = 5
    with pytest.raises(ValueError):
        plan(actor, critic, [q])


def test_refined_slots_name_each_slots_anchor(model):
    """evaluate.refined_slots (the refinement table's pairing) matches the anchors the loop fed."""
    from evadrive.evaluate.run import refined_slots
    actor, critic, cfg = model
    for q, res in zip(requests(cfg), plan(actor, critic, requests(cfg))):
        for prev, cur in zip(res.rounds, res.rounds[1:]):
            slots, src = refined_slots(prev, len(cur.candidates))
            assert len(slots) == cfg.n_candidates - len(prev.elites) > 0
            np.testing.assert_array_equal(cur.anchors[slots], prev.candidates[src])


def test_steps_move_each_slot_from_its_parent(model):
    """README §6 step 2 with format 3's steps: round 1's rows are (1 - a) parent + a refined. The
    refined rows are those of the same requests under steps (1, 1): round 0 and round 1's anchors
    do not depend on the steps, so neither does the network's round-1 output."""
    import dataclasses
    actor, critic, cfg = model
    reqs = [q for q in requests(cfg) if q.iterations >= 2]
    runs = {}
    for steps in ((0.25, 0.5), (1.0, 1.0)):
        actor.cfg = dataclasses.replace(cfg, elite_step=steps[0], offspring_step=steps[1])
        try:
            runs[steps] = plan(actor, critic, [dataclasses.replace(q, iterations=2) for q in reqs])
        finally:
            actor.cfg = cfg
    for got, full in zip(runs[(0.25, 0.5)], runs[(1.0, 1.0)]):
        r0, r1, f1 = got.rounds[0], got.rounds[1], full.rounds[1]
        np.testing.assert_array_equal(r1.anchors, f1.anchors)
        e = len(r0.elites)
        parent = np.concatenate([r0.elites, r0.guidance[np.arange(cfg.n_candidates - e) % len(r0.guidance)]])
        a = np.where(np.arange(cfg.n_candidates) < e, 0.25, 0.5)
        for key in ("stage1_poses", "candidates", "rewards"):
            p, x = getattr(r0, key)[parent], getattr(f1, key)
            want = (1 - a).reshape((-1,) + (1,) * (p.ndim - 1)) * p + a.reshape((-1,) + (1,) * (p.ndim - 1)) * x
            np.testing.assert_allclose(getattr(r1, key), want, rtol=1e-12, atol=1e-12, err_msg=key)
        assert not np.allclose(r1.candidates, f1.candidates)     # the steps changed something
