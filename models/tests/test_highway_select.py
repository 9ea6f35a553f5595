"""The highway chain's closed-loop choice among its last-stage candidates (highway.select)."""
import pytest

from evadrive.highway import select as hs


def _eps(collisions, speeds):
    return [{"collision": float(c), "mean_speed": v, "misses": 0} for c, v in zip(collisions, speeds)]


def test_summary_takes_the_slower_scenario_and_counts_both():
    idm = {"highway": _eps([0, 0], [20.0, 20.0]), "merge": _eps([0, 0], [10.0, 10.0])}
    s = hs.summary({"highway": _eps([1, 0], [19.0, 19.0]), "merge": _eps([0, 1], [8.0, 8.0])}, idm)
    assert s["collisions"] == 2
    assert s["speed_ratio"] == pytest.approx(0.8)           # merge's, the smaller
    assert s["scenarios"]["highway"]["speed_ratio"] == pytest.approx(0.95)


def test_choose_the_fastest_candidate_within_the_collision_slack():
    c = {"slow": {"collisions": 0, "speed_ratio": 0.80}, "fast": {"collisions": 5, "speed_ratio": 0.99},
         "middle": {"collisions": 2, "speed_ratio": 0.92}}
    assert hs.choose(c, idm_collisions=1, slack=1) == "middle"
    assert hs.choose(c, idm_collisions=0, slack=1) == "slow"         # middle's 2 > 0 + 1
    assert hs.choose(c, idm_collisions=4, slack=1) == "fast"


def test_choose_the_safest_when_none_is_within_the_slack():
    c = {"a": {"collisions": 4, "speed_ratio": 0.99}, "b": {"collisions": 3, "speed_ratio": 0.70},
         "c": {"collisions": 3, "speed_ratio": 0.75}}
    assert hs.choose(c, idm_collisions=0, slack=1) == "c"


def test_search_doubles_the_weight_on_collisions_halves_it_on_slowness_and_stops():
    safe_fast, safe_slow, unsafe = ({"collisions": 0, "speed_ratio": 0.95}, {"collisions": 1, "speed_ratio": 0.8},
                                    {"collisions": 3, "speed_ratio": 0.99})
    assert hs.next_weight(4.0, safe_fast, 0, [4.0]) is None
    assert hs.next_weight(4.0, unsafe, 0, [4.0]) == 8.0
    assert hs.next_weight(4.0, unsafe, 2, [4.0]) is None           # 3 <= 2 + slack, and fast
    assert hs.next_weight(4.0, safe_slow, 0, [4.0]) == 2.0
    assert hs.next_weight(8.0, safe_slow, 0, [4.0, 8.0]) is None   # back to 4: bracketed


def test_tuning_episodes_use_their_own_seeds():
    pytest.importorskip("highway_env")
    from evadrive.highway import closed_loop
    from evadrive.highway import data as highway_data
    seed0 = highway_data.SEED0["tune"]
    assert max(highway_data.SEED0.values()) == seed0 < closed_loop.EVAL_SEED0
    _, _, eps, _ = closed_loop._run_setting(("merge", "IDM/MOBIL", 1, {}, seed0))
    assert [e["seed"] for e in eps] == [seed0]
