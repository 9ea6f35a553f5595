"""Committed model folders and golden vectors regenerate from the code (README §12). Needs torch."""
import hashlib

import numpy as np
import pytest

import torch  # noqa: E402  (a required dependency: missing it must fail, not skip)

from evadrive.golden import vectors as golden  # noqa: E402
from evadrive.golden.make_models import make  # noqa: E402
from conftest import MODELS  # noqa: E402


def sha(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("name", ["tiny", "paper", "stepped", "gathered"])
def test_model_folders_regenerate_bit_identically(name, tmp_path):
    folder = make(name, tmp_path)
    for f in ("manifest.json", "actor.safetensors", "critic.safetensors"):
        assert sha(folder / f) == sha(MODELS / name / f), f"{name}/{f}: run python -m evadrive.make_models"


@pytest.mark.parametrize("name", ["tiny", "paper", "stepped", "gathered"])
def test_golden_matches_fresh_computation(name):
    problems = golden.check(name)
    assert not problems, "\n".join(problems[:20])


def test_golden_layout():
    T, meta = golden.read(MODELS / "golden" / "tiny.safetensors")
    assert meta == {"config": "tiny", "format_version": "2", "loop": "elitist", "n_cases": "12", "n_scenes": "3"}
    assert T["scene.0.image_features"].dtype == np.float32 and (T["scene.0.image_features"] >= 0).all()
    ks, ms = set(), set()
    for c in range(12):
        K, M = int(T[f"case.{c}.iterations"][0]), int(T[f"case.{c}.guidance"][0])
        ks.add(K), ms.add(M)
        assert T[f"case.{c}.seed"].dtype == np.uint64 and T[f"case.{c}.preference"].dtype == np.float32
        for t in range(K):
            p = f"case.{c}.round.{t}."
            assert T[p + "candidates"].shape == (16, 6, 3) and T[p + "rewards"].dtype == np.float64
            assert T[p + "ranks"].dtype == np.int64 and len(T[p + "front"]) == len(T[p + "crowding"])
            assert (p + "guidance" in T) == (t < K - 1)
        assert f"case.{c}.round.{K}.rewards" not in T
    assert ks == {1, 2, 3, 4} and {1, 4, 16} <= ms


def test_near_ties_are_rare():
    for name in ("tiny", "paper", "stepped", "gathered"):
        flagged, total, compared = golden.tie_summary(golden.read(MODELS / "golden" / f"{name}.safetensors")[0])
        assert flagged <= 0.25 * total and compared >= 0.75 * total, (name, flagged, total)
