"""The highway chain's closed-loop search of its last stage's safety weight (highway.select,
issue 18) with the real server binary: each candidate is served and drives the tuning seeds
beside IDM/MOBIL, and the record says what was tried and chosen. The candidates here are the
committed highway models (no training), one tuning episode per scenario.

Runs in a child process, as test_closed_loop.py (the harness's stubs shadow the model package)."""
import json
import os
import subprocess
import sys

import pytest

from harness import BINARY, ROOT

try:
    import highway_env  # noqa: F401
except ImportError:
    if os.environ.get("EVADRIVE_REQUIRE_SIM"):
        raise
    pytest.skip("highway-env is not installed (set EVADRIVE_REQUIRE_SIM=1 to make its absence a failure)",
                allow_module_level=True)

SEARCH = """
import json, sys
from pathlib import Path
from evadrive.highway import select as highway_select
models = {4.0: Path("highway"), 2.0: Path("previous/highway-v6-rerun"), 8.0: Path("previous/highway-v6-rerun")}
trained = []
def train_candidate(w):
    trained.append(w)
    return models[w]
folder, record = highway_select.search(train_candidate, 1, Path(sys.argv[1]), max_candidates=2)
print(json.dumps({"folder": str(folder), "trained": trained, "record": record}))
"""


def test_search_serves_each_candidate_on_the_tuning_seeds(tmp_path):
    env = {**os.environ, "EVADRIVE_SERVER_BIN": str(BINARY), "EVADRIVE_HIGHWAY_PREDICTION": "lane"}
    r = subprocess.run([sys.executable, "-c", SEARCH, str(tmp_path)], cwd=ROOT / "models", env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    rec = out["record"]
    assert out["trained"][0] == 4.0 and 1 <= len(out["trained"]) <= 2
    assert list(rec["candidates"]) == [f"safety weight {w:g}" for w in out["trained"]]
    assert rec["chosen"] in rec["candidates"]
    assert rec["seed0"] == 3_000_000 and rec["episodes_per_scenario"] == 1
    for s in (rec["idm"], *rec["candidates"].values()):
        assert set(s["scenarios"]) == {"highway", "merge"}
        assert all(v["episodes"] == 1 and v["mean_speed"] > 0 for v in s["scenarios"].values())
    assert rec["idm"]["speed_ratio"] == 1.0
    for c in rec["candidates"].values():
        assert c["misses"] == 0                       # an idle server keeps the 200 ms period
    # the step follows the rule: doubled after too many collisions, halved when safe but slow
    first = rec["candidates"]["safety weight 4"]
    if len(out["trained"]) == 2:
        assert out["trained"][1] == (8.0 if first["collisions"] > rec["idm"]["collisions"] + rec["slack"] else 2.0)
    assert not (tmp_path / "highway_selection_server.log").exists()
