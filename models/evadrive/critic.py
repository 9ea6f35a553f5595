"""The critic of README §5: temporal max-pool of A_hat, 2-layer MLP conditioned on the
normalised preference, sigmoid (NC, DAC, EP, TTC, C)."""
from __future__ import annotations

import torch
from torch import nn

from .config import Config


class Critic(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        self.mlp = nn.Sequential(nn.Linear(cfg.d_model, cfg.d_critic), nn.ReLU(),
                                 nn.Linear(cfg.d_critic, len(cfg.objectives)))
        self.pref_embed = nn.Linear(len(cfg.objectives), cfg.d_critic)

    def forward(self, a_hat: torch.Tensor, wbar: torch.Tensor) -> torch.Tensor:
        """a_hat [B, N, P, d], wbar [B, 5] -> rewards [B, N, 5] in [0, 1]:
        sigmoid(mlp.2(relu(mlp.0(v) + pref_embed(wbar))))."""
        h = self.mlp[0](a_hat.amax(dim=-2)) + self.pref_embed(wbar)[:, None, :]
        return torch.sigmoid(self.mlp[2](torch.relu(h)))
