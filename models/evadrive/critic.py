"""The critic of README §5: temporal max-pool of A_hat, 2-layer MLP, sigmoid (NC, DAC, EP, TTC, C)."""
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

    def forward(self, a_hat: torch.Tensor) -> torch.Tensor:
        """a_hat [..., P, d] -> rewards [..., 5] in [0, 1]."""
        return torch.sigmoid(self.mlp(a_hat.amax(dim=-2)))
