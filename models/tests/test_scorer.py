"""The PDM-style scorer on hand-made scenes (one case per metric), plus world/expert/features smoke tests."""
import numpy as np
import pytest

import scipy  # noqa: E402,F401  (required, see models/requirements.txt)

from evadrive.world import expert  # noqa: E402
from evadrive.world import features
from evadrive.world import labelled
from evadrive.world import scorer
from evadrive.world.world import TIME_GRID, Scene  # noqa: E402

T = 0.5 * np.arange(1, 9)


def straight_scene(n_lanes=1, speed=10.0, agents=(), bound=40.0):
    """A straight road along x (lane 0 at y = 0, lanes to the left), ego at speed on lane 0.

    agents: (x, y, heading, vx, length, width, static) at t = 0, moving at constant velocity.
    """
    s = np.arange(-60.0, 161.0)
    ref = np.stack([s, np.zeros_like(s)], -1)
    off = 3.5 * np.arange(n_lanes)
    lanes = np.stack([ref + [0, d] for d in off])
    d_min, d_max = -2.25, off[-1] + 2.25
    drivable = np.concatenate([ref + [0, d_max], (ref + [0, d_min])[::-1]])
    xyh = np.array([[[x + vx * t, y, h] for t in TIME_GRID] for x, y, h, vx, *_ in agents]).reshape(-1, len(TIME_GRID), 3)
    size = np.array([[a[4], a[5]] for a in agents], dtype=float).reshape(-1, 2)
    hist = np.stack([-speed * 0.5 * np.arange(3, -1, -1), np.zeros(4), np.zeros(4)], -1)
    return Scene(split="test", index=-1, ref=ref, ref_cum=s, lane_offsets=off, lane_dirs=np.ones(n_lanes, int),
                 lanes=lanes, road_d=(d_min, d_max), drivable=drivable, route=ref[50:], route_cum=s[50:] + 0.0,
                 route_lane=0, ego_lane=0, command=1, speed_limit=15.0, ego_speed=speed,
                 ego_accel=np.zeros(2), history=hist, agents=xyh, agent_size=size,
                 agent_static=np.array([a[6] for a in agents], dtype=bool), agent_kind=["x"] * len(agents),
                 expert=None, progress_bound=bound)


def cruise(speed=10.0, y=0.0):
    return np.stack([speed * T, np.full(8, y), np.zeros(8)], -1)


def test_clean_drive_scores_one():
    r = scorer.score(straight_scene(), cruise())
    assert (r["NC"], r["DAC"], r["TTC"], r["C"], r["EP"]) == (1.0, 1.0, 1.0, 1.0, 1.0)
    assert r["PDMS"] == 1.0 and r["progress"] == pytest.approx(40.0)


def test_nc_at_fault_static_and_not_at_fault():
    car_ahead = (20.0, 0.0, 0.0, 0.0, 4.6, 1.9, False)     # a stopped car in the lane
    assert scorer.score(straight_scene(agents=[car_ahead]), cruise())["NC"] == 0.0
    cone = (20.0, 0.0, 0.0, 0.0, 1.0, 1.0, True)
    r = scorer.score(straight_scene(agents=[cone]), cruise())
    assert r["NC"] == 0.5 and r["PDMS"] == pytest.approx(0.5 * (5 + 5 * r["TTC"] + 2) / 12)
    rear = (-12.0, 0.0, 0.0, 16.0, 4.6, 1.9, False)        # a faster car runs into the ego from behind
    assert scorer.score(straight_scene(agents=[rear]), cruise())["NC"] == 1.0
    hit_parked = scorer.score(straight_scene(speed=0.0, agents=[(-12.0, 0.0, 0.0, 16.0, 4.6, 1.9, False)]),
                              np.zeros((8, 3)))
    assert hit_parked["NC"] == 1.0                          # a stopped ego is never at fault
    beside = (20.0, 3.5, 0.0, 10.0, 4.6, 1.9, False)        # next lane, same speed: no contact
    assert scorer.score(straight_scene(n_lanes=2, agents=[beside]), cruise())["NC"] == 1.0


def test_dac():
    sc = straight_scene()
    assert scorer.score(sc, cruise(y=1.0))["DAC"] == 1.0    # corners at y <= 2.0 < 2.25
    assert scorer.score(sc, cruise(y=1.5))["DAC"] == 0.0    # a corner at 2.5 leaves the road
    drift = cruise()
    drift[-1, 1] = -2.0
    r = scorer.score(sc, drift)
    assert r["DAC"] == 0.0 and r["PDMS"] == 0.0
    assert scorer.score(straight_scene(n_lanes=2), cruise(y=3.5))["DAC"] == 1.0


def test_ep():
    sc = straight_scene(bound=40.0)
    assert scorer.score(sc, cruise(5.0))["EP"] == pytest.approx(0.5)
    assert scorer.score(sc, cruise(15.0))["EP"] == 1.0
    back = cruise(-1.0)
    assert scorer.score(sc, back)["EP"] == 0.0
    assert scorer.score(straight_scene(bound=4.0), cruise(0.5))["EP"] == 1.0   # bound < 5 m: EP = 1


def test_ttc():
    # ego at 10 m/s reaches x = 40 (front 42.45); a stopped car's rear at 45 m is within the 1 s
    # projection (10 m) but never touched by the plan itself
    near = (47.3, 0.0, 0.0, 0.0, 4.6, 1.9, False)
    r = scorer.score(straight_scene(agents=[near]), cruise())
    assert (r["NC"], r["TTC"]) == (1.0, 0.0)
    far = (60.0, 0.0, 0.0, 0.0, 4.6, 1.9, False)
    assert scorer.score(straight_scene(agents=[far]), cruise())["TTC"] == 1.0
    behind = (-9.0, 0.0, 0.0, 10.0, 4.6, 1.9, False)        # objects behind do not count
    assert scorer.score(straight_scene(agents=[behind]), cruise())["TTC"] == 1.0
    stopped = scorer.score(straight_scene(speed=0.0, agents=[(7.0, 0.0, 0.0, 0.0, 4.6, 1.9, False)]), np.zeros((8, 3)))
    assert stopped["TTC"] == 1.0                            # a stopped ego has no TTC violation


def test_ttc_headway_label():
    """The highway model's stricter TTC label (score(headway=True), README §16a): a car ahead at
    the ego's own speed, 0.7 s away, passes NAVSIM's TTC (both move on) but not the headway
    test; 1.3 s away it passes both, and a car behind counts for neither."""
    for gap_s, want in ((0.7, 0.0), (1.3, 1.0)):
        x = 10.0 * gap_s + 4.6 / 2 + 4.9 / 2           # centre distance for that bumper gap at 10 m/s
        sc = straight_scene(agents=[(x, 0.0, 0.0, 10.0, 4.6, 1.9, False)])
        assert scorer.score(sc, cruise())["TTC"] == 1.0
        assert scorer.score(sc, cruise(), headway=True)["TTC"] == want
        assert scorer.score(sc, cruise(), headway=True)["NC"] == 1.0
    behind = straight_scene(agents=[(-8.0, 0.0, 0.0, 10.0, 4.6, 1.9, False)])
    assert scorer.score(behind, cruise(), headway=True)["TTC"] == 1.0


def _accel(v0, a):
    x = v0 * T + 0.5 * a * T ** 2
    return np.stack([x, np.zeros(8), np.zeros(8)], -1)


def test_comfort_thresholds():
    sc = straight_scene()
    assert scorer.score(sc, _accel(10.0, 2.0))["C"] == 1.0
    assert scorer.score(sc, _accel(10.0, 3.0))["C"] == 0.0     # > 2.40 m/s^2
    assert scorer.score(sc, _accel(10.0, -3.5))["C"] == 1.0
    assert scorer.score(sc, _accel(10.0, -5.0))["C"] == 0.0    # deceleration > 4.05 m/s^2
    # a constant-speed circle with yaw rate 0.8 rad/s (lateral 8 m/s^2) fails lateral acc ...
    yaw = 0.8 * T
    arc = np.stack([np.sin(yaw) * 10 / 0.8, (1 - np.cos(yaw)) * 10 / 0.8, yaw], -1)
    assert scorer.score(sc, arc)["C"] == 0.0
    # ... a gentle one (0.3 rad/s, 3 m/s^2) passes; heading wiggles fail yaw acceleration
    yaw = 0.3 * T
    gentle = np.stack([np.sin(yaw) * 10 / 0.3, (1 - np.cos(yaw)) * 10 / 0.3, yaw], -1)
    assert scorer.score(sc, gentle)["C"] == 1.0
    yaw = 1.2 * T                                              # 2 m/s, 1.2 rad/s: only the yaw rate fails
    slow = np.stack([np.sin(yaw) * 2 / 1.2, (1 - np.cos(yaw)) * 2 / 1.2, yaw], -1)
    sc_slow = straight_scene(speed=2.0)
    assert scorer.score(sc_slow, slow)["C"] == 0.0
    assert scorer.score(sc_slow, slow * [1, 1, 0.7])["C"] == 1.0  # same path, 0.84 rad/s
    wiggle = cruise()
    wiggle[:, 2] = 0.6 * (-1.0) ** np.arange(8)               # heading flips: yaw acceleration
    assert scorer.score(sc, wiggle)["C"] == 0.0
    jerky = cruise()
    jerky[3:, 0] += 1.5                                        # a 1.5 m jump: huge jerk
    assert scorer.score(sc, jerky)["C"] == 0.0


def test_pdms_formula_and_batch():
    sc = straight_scene(agents=[(47.3, 0.0, 0.0, 0.0, 4.6, 1.9, False)])
    batch = np.stack([cruise(), cruise(5.0), _accel(10.0, 3.0), cruise(y=1.5)])
    r = scorer.score(sc, batch)
    want = r["NC"] * r["DAC"] * (5 * r["EP"] + 5 * r["TTC"] + 2 * r["C"]) / 12
    np.testing.assert_allclose(r["PDMS"], want)
    for i in range(len(batch)):
        assert scorer.score(sc, batch[i])["PDMS"] == r["PDMS"][i]


def test_world_is_seeded_and_splits_differ():
    a, b = labelled.generate("test", 3), labelled.generate("test", 3)
    np.testing.assert_array_equal(a.agents, b.agents)
    np.testing.assert_array_equal(a.expert, b.expert)
    c = labelled.generate("train", 3)
    assert not (np.array_equal(a.ref, c.ref) and a.ego_speed == c.ego_speed)
    assert a.history.shape == (4, 3) and np.all(a.history[-1] == 0)
    assert 0 <= a.ego_speed <= 20 and a.command in (0, 1, 2)


def test_expert_beats_constant_velocity():
    pdms_e, pdms_cv = [], []
    for i in range(12):
        sc = labelled.generate("val", i)
        pdms_e.append(scorer.score(sc, expert.plan(sc))["PDMS"])
        v = sc.ego_speed
        pdms_cv.append(scorer.score(sc, np.stack([v * T, 0 * T, 0 * T], -1))["PDMS"])
        assert expert.proposals(sc).shape == (len(expert.OFFSETS) * len(expert.SPEED_FRACTIONS), 8, 3)
    assert np.mean(pdms_e) > 0.9 and np.mean(pdms_e) > np.mean(pdms_cv) + 0.1


def test_features_fixed_projection():
    sc = labelled.generate("val", 1)
    f = features.encode(sc)
    assert f["ego_status"].shape == (8,) and f["history"].shape == (4, 3)
    assert f["image_features"].shape == (features.N_TOKENS, features.D_FEATURE) == (32, 32)
    assert f["ego_status"][sc.command] == 1 and f["ego_status"][4] == np.float32(sc.ego_speed)
    raster = features.bev(sc)
    assert raster.shape == (8, 128, 64)
    # token l = 4 ix + iy, feature 4 c + 2 sx + sy = mean of the 8 x 8 px cell
    ix, iy, c, sx, sy = 2, 1, 0, 1, 0
    cell = raster[c, 16 * ix + 8 * sx: 16 * ix + 8 * sx + 8, 16 * iy + 8 * sy: 16 * iy + 8 * sy + 8]
    assert f["image_features"][4 * ix + iy, 4 * c + 2 * sx + sy] == pytest.approx(cell.mean())
    # the ego stands on the road and its route (pixel of x = y = 0: row 16, column 32)
    assert raster[0, 16, 32] == 1.0 and raster[1, 16, 32] == 1.0 and raster[4, 16, 32] == 0.0
    assert f["image_features"][0 * 4 + 2, 4 * 0 + 2 * 1 + 0] > 0.5


def test_boxes_overlap_is_the_separating_axis_test_on_every_pair():
    """The circumcircle prefilter only skips pairs the full test finds apart: random boxes, many
    of them touching (a corner on an edge, shared edges), broadcast as the scorer does."""
    from evadrive.world.world import box_corners, boxes_overlap, separating_axes_overlap
    g = np.random.default_rng(0)
    ego = box_corners(np.c_[g.uniform(-30, 30, (64, 8, 2)).reshape(-1, 2), g.uniform(-np.pi, np.pi, 512)].reshape(64, 8, 3),
                      4.5, 1.9)
    xyh = np.concatenate([g.uniform(-30, 30, (8, 12, 2)), g.uniform(-np.pi, np.pi, (8, 12, 1))], -1)
    obj = box_corners(xyh, g.uniform(2, 12, 12), g.uniform(1, 3, 12))
    a, b = ego[:, :, None], obj[None]                                     # [64, 8, 1] x [1, 8, 12]
    got = boxes_overlap(a, b)
    assert got.shape == (64, 8, 12) and got.any() and not got.all()
    np.testing.assert_array_equal(got, separating_axes_overlap(a, b))
    # touching: the same box shifted by exactly its length or width, or turned about a corner
    base = np.array([3.0, -2.0, 0.3])
    c, s = np.cos(base[2]), np.sin(base[2])
    shifts = [(4.5 * c, 4.5 * s), (-1.9 * s, 1.9 * c), (4.5 * c - 1.9 * s, 4.5 * s + 1.9 * c), (4.6 * c, 4.6 * s)]
    other = np.array([[base[0] + dx, base[1] + dy, base[2] + t] for dx, dy in shifts for t in (0.0, 1e-12, np.pi / 2)])
    a, b = box_corners(base, 4.5, 1.9), box_corners(other, 4.5, 1.9)
    np.testing.assert_array_equal(boxes_overlap(a, b), separating_axes_overlap(a, b))
    assert boxes_overlap(a, a) and bool(boxes_overlap(box_corners(np.zeros(3), 1, 1), box_corners(np.zeros(3), 1, 1)))
