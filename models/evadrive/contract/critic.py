"""The critic of README §5: temporal max-pool of A_hat, 2-layer MLP conditioned on the
normalised preference, sigmoid (NC, DAC, EP, TTC, C); with a format-4 manifest, the gather
critic of README §5b adds what the scene holds at each of the candidate's poses."""
from __future__ import annotations

import torch
from torch import nn

from evadrive.contract.config import Config


def raster_of(cfg: Config, image_features: torch.Tensor) -> torch.Tensor:
    """README §5b: the raster [B, C, rows, cols] the image tokens [B, L, D_f] carry, patch by patch."""
    r = cfg.raster
    C, H, W, (ph, pw), f0 = r["channels"], r["rows"], r["cols"], r["patch"], r["feature_offset"]
    B = image_features.shape[0]
    x = image_features[..., f0:f0 + C * ph * pw].reshape(B, H // ph, W // pw, C, ph, pw)
    return x.permute(0, 3, 1, 4, 2, 5).reshape(B, C, H, W)


def gather(cfg: Config, raster: torch.Tensor, traj: torch.Tensor) -> torch.Tensor:
    """README §5b: bilinear samples g [B, N, P, Q C] (k = q C + c) of raster [B, C, H, W] at
    the critic's points around each pose of traj [B, N, P, 3] (metric); taps outside read 0."""
    r = cfg.raster
    B, C, H, W = raster.shape
    pts = torch.tensor(cfg.critic["points"], dtype=traj.dtype)                  # [Q, 2]
    cos, sin = torch.cos(traj[..., 2:3]), torch.sin(traj[..., 2:3])
    px = traj[..., 0:1] + cos * pts[:, 0] - sin * pts[:, 1]                     # [B, N, P, Q]
    py = traj[..., 1:2] + sin * pts[:, 0] + cos * pts[:, 1]
    a = (px - r["origin"][0]) / r["cell"] - 0.5                                 # row coordinate
    b = (py - r["origin"][1]) / r["cell"] - 0.5                                 # column coordinate
    i0, j0 = torch.floor(a), torch.floor(b)
    fa, fb = a - i0, b - j0
    flat = raster.reshape(B, C, H * W)
    out = 0
    for di, wi in ((0, 1 - fa), (1, fa)):
        for dj, wj in ((0, 1 - fb), (1, fb)):
            i, j = i0 + di, j0 + dj
            inside = (i >= 0) & (i < H) & (j >= 0) & (j < W)
            idx = (i.clamp(0, H - 1) * W + j.clamp(0, W - 1)).long().reshape(B, 1, -1).expand(B, C, -1)
            v = torch.gather(flat, 2, idx).reshape(B, C, *i.shape[1:])          # [B, C, N, P, Q]
            out = out + v * (wi * wj * inside)[:, None]
    return out.permute(0, 2, 3, 4, 1).reshape(*traj.shape[:3], -1)


class GatherBranch(nn.Module):
    """README §5b: per-pose reads of the scene, max-pooled over time, into the critic's hidden."""

    def __init__(self, cfg: Config):
        super().__init__()
        dc, P = cfg.d_critic, cfg.n_poses
        k = len(cfg.critic["points"]) * cfg.raster["channels"]
        self.cfg = cfg
        self.weight = nn.Parameter(torch.zeros(P, dc, k))
        self.pose_embed = nn.Linear(3, dc)
        self.time_embed = nn.Parameter(torch.zeros(P, dc))
        self.mlp = nn.Linear(dc, dc)
        self.out = nn.Linear(dc, dc)
        self.traj = nn.Linear(3 * P + 3 * cfg.n_history + cfg.d_ego, dc)

    def forward(self, traj, traj_norm, history_norm, ego, image_features):
        """traj [B, N, P, 3] metric and normalised, history_norm [B, M_h, 3], ego [B, E],
        image_features [B, L, D_f] -> the hidden's addend [B, N, d_critic]."""
        B, N, P = traj.shape[:3]
        g = gather(self.cfg, raster_of(self.cfg, image_features), traj)        # [B, N, P, Q C]
        e = torch.einsum("bnpk,pdk->bnpd", g, self.weight) + self.pose_embed(traj_norm) + self.time_embed
        v = torch.relu(self.mlp(torch.relu(e))).amax(dim=-2)                    # [B, N, d_critic]
        flat = torch.cat([traj_norm.reshape(B, N, 3 * P), history_norm.reshape(B, 1, -1).expand(B, N, -1),
                          ego[:, None].expand(B, N, -1)], -1)
        return self.out(v) + self.traj(flat)


class Critic(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_critic), nn.ReLU(),
                                 nn.Linear(cfg.d_critic, len(cfg.objectives)))
        self.pref_embed = nn.Linear(len(cfg.objectives), cfg.d_critic)
        if cfg.gather:
            self.gather = GatherBranch(cfg)

    def forward(self, a_hat: torch.Tensor, wbar: torch.Tensor, scene=None) -> torch.Tensor:
        """a_hat [B, N, P, d], wbar [B, 5] -> rewards [B, N, 5] in [0, 1]:
        sigmoid(mlp.2(relu(mlp.0(v) + pref_embed(wbar) [+ gather(...)]))).

        scene: for the gather critic, (traj [B, N, P, 3] metric, traj_norm, history_norm,
        ego [B, E], image_features [B, L, D_f]) of the candidates a_hat belongs to."""
        h = self.mlp[0](a_hat.amax(dim=-2)) + self.pref_embed(wbar)[:, None, :]
        if self.cfg.gather:
            h = h + self.gather(*scene)
        return torch.sigmoid(self.mlp[2](torch.relu(h)))
