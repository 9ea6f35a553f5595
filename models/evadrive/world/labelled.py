"""The labelled data set: world scenes (evadrive/world/world.py) with the expert's plan (evadrive/world/expert.py).

Public API (used by evadrive/train/apo.py, evadrive/world/scenes.py and the evaluation script):
- `generate(split, index) -> Scene`: scene `index` of split `"train"`, `"val"` or `"test"`
  (`world.build`, numpy seed `SPLITS[split] + index`, so a scene is rebuilt exactly from
  (split, index)), holding the expert's plan (`scene.expert`, `expert.solve`) and the EP
  normaliser (`scene.progress_bound`).

It stands above both: the expert plans over the world's geometry and scores with the scorer,
so the world does not know the expert.
"""
from __future__ import annotations

from evadrive.world import expert
from evadrive.world import world
from evadrive.world.world import SPLITS, Scene

__all__ = ["generate", "SPLITS", "Scene"]


def generate(split: str, index: int) -> Scene:
    """Scene `index` of `split` (seed SPLITS[split] + index), with its expert plan."""
    scene = world.build(split, index)
    scene.expert, scene.progress_bound = expert.solve(scene)
    return scene
