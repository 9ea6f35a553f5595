"""The demo evaluation (`python -m evadrive.evaluate`) end to end on a few held-out scenes: it
starts the real server binary, plans over gRPC, scores, and writes its report and picture."""
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_evaluation_runs_through_the_server(tmp_path):
    out = tmp_path / "eval"
    r = subprocess.run([sys.executable, "-m", "evadrive.evaluate", "--n-scenes", "4", "--seeds", "3",
                        "--latency-plans", "2", "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads((out / "results.json").read_text())
    assert res["n_scenes"] == 4 and res["plans"] == 4 * (4 + 4)   # K = 1..4; 3 presets + custom
    assert res["backend"] == "cpu-faer"
    assert sorted(res["by_k"]) == ["1", "2", "3", "4"]
    for k, row in res["by_k"].items():
        assert len(row["front_sizes"]) == int(k)
        assert all(1 <= f <= res["n_candidates"] for f in row["front_sizes"])
        assert 0.0 <= row["PDMS"] <= row["oracle"]["PDMS"] <= 1.0 and row["latency"]["p50_ms"] > 0
    # the K = 1 baseline row is the server's K = 1 plan, scored the same way
    assert res["baselines"]["actor + critic, K = 1"] == {k: v for k, v in res["by_k"]["1"].items()
                                                       if k not in ("front_sizes", "oracle", "latency")}
    # the same weights under the paper loop and the previous model ran through their own servers
    assert {"paper loop, K = 2", "previous model, K = 1", "previous model, K = 2"} <= set(res["others"])
    for name, c in res["comparisons"].items():
        for key, (m, lo, hi) in c.items():
            assert lo <= m <= hi, (name, key)
    # EP is normalised by the best safe expert proposal, so the expert itself scores near 1
    assert res["baselines"]["expert"]["EP"] >= 0.95
    # what a round adds: paired intervals per round t >= 2, and the share of new answers per K
    assert sorted(res["refinement"]["gain"]) == ["2", "3", "4"]
    for t, g in res["refinement"]["gain"].items():
        for key, (m, lo, hi) in g.items():
            assert lo <= m <= hi and -1.0 <= m <= 1.0, (t, key)
    assert sorted(res["refinement"]["new_answer"]) == ["2", "3", "4"]
    assert all(0.0 <= v <= 1.0 for v in res["refinement"]["new_answer"].values())
    md = (out / "EVAL.md").read_text()
    assert "## What a round adds" in md
    assert "| K = 4 |" in md and "| aggressive |" in md and "constant velocity" in md
    assert "| K = 2 - K = 1 |" in md and "| aggressive - conservative |" in md
    for png in ("bev.png", "k_tradeoff.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
