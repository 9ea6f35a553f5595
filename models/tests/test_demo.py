"""The trained demo model (models/demo) loads and drives better than constant velocity; its
held-out scene file (models/scenes/demo.safetensors) rebuilds into the world scenes it came from."""
from pathlib import Path

import numpy as np

import torch  # noqa: E402  (a required dependency: missing it must fail, not skip)
import scipy  # noqa: E402,F401  (required, see models/requirements.txt)

from evadrive.contract import export  # noqa: E402
from evadrive.world import features
from evadrive.world import labelled
from evadrive.world import scenes
from evadrive.world import scorer
from evadrive.contract.config import DEMO, PRESETS  # noqa: E402
from evadrive.contract.planner import Request, plan  # noqa: E402
from evadrive.world.expert import constant_velocity  # noqa: E402

MODELS = Path(__file__).resolve().parents[1]
N_SCENES = 100          # all held-out scenes (~4 s)


def test_scene_file_matches_the_world():
    meta, rows = scenes.read(MODELS / "scenes" / "demo.safetensors")
    assert meta["config"] == "demo" and meta["split"] == "test" and len(rows) == int(meta["n_scenes"])
    for s in (0, 5):
        sc = labelled.generate(meta["split"], int(rows[s]["world_index"][0]))
        f = features.encode(sc, fine=True)          # the served demo reads the fine features
        for k in ("ego_status", "history", "image_features"):
            np.testing.assert_array_equal(rows[s][k], f[k])
        np.testing.assert_allclose(rows[s]["expert"], sc.expert, atol=1e-5)


def test_demo_loads_and_beats_constant_velocity():
    actor, critic, cfg = export.load(MODELS / "demo")
    assert cfg == DEMO
    meta, rows = scenes.read(MODELS / "scenes" / "demo.safetensors")
    rows = rows[:N_SCENES]
    reqs = [Request(r["ego_status"], r["history"], r["image_features"], np.array(PRESETS["balanced"], np.float32),
                    2, cfg.default_guidance, i) for i, r in enumerate(rows)]
    torch.set_num_threads(1)
    res = plan(actor, critic, reqs, dtype=torch.float32, trace=False)
    worlds = [labelled.generate(meta["split"], int(r["world_index"][0])) for r in rows]
    model = np.mean([scorer.score(w, q.trajectory)["PDMS"] for w, q in zip(worlds, res)])
    cv = np.mean([scorer.score(w, constant_velocity(w))["PDMS"] for w in worlds])
    assert model > cv + 0.08, (model, cv)   # measured: 0.753 vs 0.626 (README §17)
