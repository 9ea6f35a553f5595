"""The highway-env adapter (README §16a): frames, the contract's shapes, and a raster that puts
the road where the simulator has it. Skipped where highway-env is not installed."""
import numpy as np
import pytest

pytest.importorskip("highway_env")

from evadrive import closed_loop, features, highway  # noqa: E402


def test_frame_round_trip_and_mirror():
    fr = highway.Frame(10.0, 4.0, 0.3)
    pts = np.array([[12.0, 5.0, 0.1], [-3.0, 8.0, -2.0]])
    back = fr.to_world(fr.poses(pts))
    assert np.allclose(back[:, :2], pts[:, :2])
    assert np.allclose(np.angle(np.exp(1j * (back[:, 2] - pts[:, 2]))), 0.0)
    # highway-env's +y is the driver's right: a point there is at negative ego-frame y
    assert highway.Frame(0.0, 0.0, 0.0).points(np.array([0.0, 3.0]))[1] == pytest.approx(-3.0)


@pytest.mark.parametrize("name", list(highway.SCENARIOS))
def test_scene_shapes(name):
    env = highway.make_env(name)
    env.reset(seed=closed_loop.EVAL_SEED0)
    ad = highway.Adapter(env, name)
    ad.reset()
    f = features.encode(ad.scene())
    assert f["ego_status"].shape == (8,) and f["history"].shape == (4, 3) and f["image_features"].shape == (32, 32)
    assert all(v.dtype == np.float32 and np.isfinite(v).all() for v in f.values())
    assert f["ego_status"][:4].sum() == 1.0 and np.allclose(f["history"][-1], 0.0)
    assert 0.0 <= f["image_features"].min() and f["image_features"].max() <= 1.0


def test_highway_raster_puts_the_road_where_the_simulator_has_it():
    env = highway.make_env("highway")
    env.reset(seed=closed_loop.EVAL_SEED0)
    lane = env.unwrapped.vehicle.lane_index[2]    # 0 is the leftmost of the 4 lanes (4 m wide)
    ad = highway.Adapter(env, "highway")
    ad.reset()
    raster = features.bev(ad.scene())            # [C, x, y], y from the right (-16 m) to the left
    drivable = raster[0].mean(0)
    ys = np.arange(-16, 16, features.RES) + features.RES / 2
    left, right = 4.0 * lane + 2.0 + 0.5, -(4.0 * (3 - lane) + 2.0 + 0.5)   # road edges + shoulder
    assert drivable[(ys > right + 0.5) & (ys < left - 0.5)].min() == 1.0
    assert drivable[(ys < right - 0.5) | (ys > left + 0.5)].max() == 0.0
    # the route channel covers the ego's own lane ahead
    assert raster[1][40:, np.abs(ys) < 1].mean() > 0.9
