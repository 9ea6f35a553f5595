"""Seeded random weights (numpy only, so the model folders regenerate bit for bit).

Every tensor has its own generator, seeded from sha256(f"{config}:{name}") (first 8 bytes,
big-endian), so adding a tensor never changes the others.
"""
from __future__ import annotations

import hashlib

import numpy as np

from evadrive.contract.config import Config

# Gains on the N(0, 1/fan_in) Linear init, by tensor name, where the default would not keep
# activations O(1) or would make the random model degenerate.
GAINS = {
    "anchor_init.ego_embed.weight": 0.1,   # ego status is fed raw (speeds up to ~20 m/s)
    "anchor_init.pose_embed.weight": 3.0,  # candidates differ by their anchors, not only by scene
    "stage1.pose_head.weight": 0.15,       # small Y1, so the diffusion noise (c_s ~ 0.03) matters:
    "stage2.pose_embed.weight": 8.0,       #   candidates sharing a guidance anchor must differ
    "stage2.head.2.weight": 0.5,           # candidates in a plausible metric range
    "mlp.2.weight": 3.0,                   # critic logits spread so rewards span (0, 1)
    "gather.out.weight": 0.5,              # the gather critic's addends (README §5b) shift the
    "gather.traj.weight": 0.5,             #   hidden by about what mlp.0 does, no more
}
# Rows made zero-sum: the critic's inputs (a max-pool, then ReLU outputs) share a large positive
# common mode; cancelling it keeps the logits centred (no saturated objective) and lets the
# candidate-dependent part decide the rewards.
ZERO_SUM_ROWS = ("mlp.0.weight", "mlp.2.weight", "gather.out.weight", "gather.traj.weight")
EMBEDDINGS = ("image_pos", "history_pos", "anchor_init.time_embed", "anchor_init.round_embed", "stage2.pose_pos",
              "gather.time_embed")


def tensor_rng(config: str, name: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{config}:{name}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "big"))


def anchor_vocabulary(cfg: Config) -> np.ndarray:
    """N constant-speed, constant-curvature arcs (closed form), [N, P, 3] float32.

    A grid of speeds (0.5-15 m/s) x lateral accelerations (-2..2 m/s^2); curvature
    k = a_lat / max(v, 4)^2 (radius >= 8 m at walking pace), arc length s = v t,
    heading = k s (integrated yaw).
    """
    N, P = cfg.n_candidates, cfg.n_poses
    n_curv = int(np.sqrt(N))
    while N % n_curv:
        n_curv -= 1
    n_speed = N // n_curv
    speeds = np.linspace(0.5, 15.0, n_speed)
    lateral = np.linspace(-2.0, 2.0, n_curv)
    t = 0.5 * np.arange(1, P + 1)
    out = np.zeros((N, P, 3))
    for i, v in enumerate(speeds):
        for j, a in enumerate(lateral):
            k = a / max(v, 4.0) ** 2
            s = v * t
            if k == 0.0:
                x, y = s, np.zeros_like(s)
            else:
                x, y = np.sin(k * s) / k, (1.0 - np.cos(k * s)) / k
            out[i * n_curv + j] = np.stack([x, y, k * s], axis=-1)
    return out.astype(np.float32)


def init_tensor(cfg: Config, name: str, shape, kind: str) -> np.ndarray:
    """kind: 'linear', 'per_pose', 'bias', 'norm', 'embedding' or 'anchors'."""
    if kind == "anchors":
        return anchor_vocabulary(cfg)
    g = tensor_rng(cfg.name, name)
    if kind == "linear":
        w = g.standard_normal(shape) * (GAINS.get(name, 1.0) / np.sqrt(shape[1]))
        if name in ZERO_SUM_ROWS:
            w = w - w.mean(axis=1, keepdims=True)
    elif kind == "per_pose":             # [P, out, in]: one Linear weight per pose (README §5b)
        w = g.standard_normal(shape) / np.sqrt(shape[2])
    elif kind == "bias":
        w = g.standard_normal(shape) * 0.02
    elif kind == "norm":
        w = 1.0 + g.standard_normal(shape) * 0.05
    elif kind == "embedding":
        w = g.standard_normal(shape) * 0.5
    else:
        raise ValueError(kind)
    return w.astype(np.float32)


def classify(module, name: str) -> str:
    """Which init rule a state_dict entry follows, from the module that owns it."""
    import torch.nn as nn
    if name == "anchors":
        return "anchors"
    if name in EMBEDDINGS:
        return "embedding"
    if name == "gather.weight":
        return "per_pose"
    owner, _, leaf = name.rpartition(".")
    m = module.get_submodule(owner)
    if isinstance(m, nn.LayerNorm):
        return "norm"
    if isinstance(m, nn.Linear):
        return "linear" if leaf == "weight" else "bias"
    raise ValueError(f"no init rule for {name}")


def random_state(module, cfg: Config) -> dict:
    """{name: float32 numpy array} for every state_dict entry of module."""
    return {name: init_tensor(cfg, name, tuple(t.shape), classify(module, name))
            for name, t in module.state_dict().items()}
