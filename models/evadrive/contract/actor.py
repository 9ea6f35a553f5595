"""The actor of README §4: anchor initialisation, stage I (MHCA_T), stage II (MHCA_S + decoder).

Shapes: B scenes, N candidates, P poses, d width, h heads. Attention is written out so the
parameter names are the contract's (attn.q/k/v/o). The scene's image/history keys and values
are projected once per scene (SceneCache) and broadcast over candidates and rounds.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from evadrive.contract.config import Config


def split_heads(x: torch.Tensor, h: int) -> torch.Tensor:
    """[..., T, d] -> [..., h, T, d/h]"""
    *lead, t, d = x.shape
    return x.view(*lead, t, h, d // h).transpose(-3, -2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """[..., h, T, d_h] -> [..., T, h d_h]"""
    *lead, h, t, dh = x.shape
    return x.transpose(-3, -2).reshape(*lead, t, h * dh)


class Attention(nn.Module):
    """The q/k/v/o projections of one MHA (README §3); the softmax is done by the callers."""

    def __init__(self, d: int, h: int):
        super().__init__()
        self.h = h
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Unmasked MHA(x, y) with x [..., Tq, d], y [..., Tk, d] (same leading dims)."""
        q, k, v = split_heads(self.q(x), self.h), split_heads(self.k(y), self.h), split_heads(self.v(y), self.h)
        w = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
        return self.o(merge_heads(w @ v))


def ffn(d: int, f: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, f), nn.ReLU(), nn.Linear(f, d))


def mlp(a: int, b: int, c: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(a, b), nn.ReLU(), nn.Linear(b, c))


class PoseNorm(nn.Module):
    """README §2 normalisation with the manifest's constants (not part of the state_dict)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.register_buffer("offset", torch.tensor(cfg.pose_offset, dtype=torch.float64), persistent=False)
        self.register_buffer("scale", torch.tensor(cfg.pose_scale, dtype=torch.float64), persistent=False)

    def norm(self, v):
        return 2 * (v + self.offset.to(v.dtype)) / self.scale.to(v.dtype) - 1

    def denorm(self, u):
        return (u + 1) * self.scale.to(u.dtype) / 2 - self.offset.to(u.dtype)


class AnchorInit(nn.Module):
    """A0[n,p] = (mlp([pose_embed(norm(a[n,p])) ; ego_embed(ego)]) + time_embed[p]) + c_t,
    c_t = pref_embed(wbar) + round_embed[t]: one model serves every preference and round."""

    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.pose_embed = nn.Linear(3, d)
        self.ego_embed = nn.Linear(cfg.d_ego, d)
        self.mlp = mlp(2 * d, d, d)
        self.time_embed = nn.Parameter(torch.zeros(cfg.n_poses, d))
        self.pref_embed = nn.Linear(len(cfg.objectives), d)
        self.round_embed = nn.Parameter(torch.zeros(cfg.max_iterations, d))

    def forward(self, anchors_norm, ego, wbar, t) -> torch.Tensor:
        """anchors_norm [B, N, P, 3] (normalised), ego [B, E], wbar [B, 5], t: round index (int
        or [B] long) -> A0 [B, N, P, d]."""
        pe = self.pose_embed(anchors_norm)
        ee = self.ego_embed(ego)[:, None, None, :].expand_as(pe)
        c = self.pref_embed(wbar) + self.round_embed[t]                     # [B, d]
        return (self.mlp(torch.cat([pe, ee], dim=-1)) + self.time_embed) + c[:, None, None, :]


class PreNormLayer(nn.Module):
    """The parameters of a pre-norm attention + FFN layer (norm1, attn, norm2, ffn)."""

    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.norm1 = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.attn = Attention(d, cfg.n_heads)
        self.norm2 = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.ffn = ffn(d, cfg.d_ffn)


class Stage1Layer(PreNormLayer):
    """X <- X + MHA(norm1(X), [A0[n]; H'; F'], causal), X <- X + FFN(norm2(X))."""

    def scene_kv(self, scene: torch.Tensor):
        """Keys/values of the shared memory rows [H'; F'] -> 2 x [B, h, M_h + L, d_h]."""
        return split_heads(self.attn.k(scene), self.attn.h), split_heads(self.attn.v(scene), self.attn.h)

    def forward(self, x, a0, kv, causal):
        """x, a0 [B, N, P, d]; kv from scene_kv; causal [P, P] bool (True = visible)."""
        B, N, P, d = x.shape
        h = self.attn.h
        q = split_heads(self.attn.q(self.norm1(x)), h).transpose(1, 2)     # [B, h, N, P, dh]
        ka = split_heads(self.attn.k(a0), h).transpose(1, 2)               # [B, h, N, P, dh]
        va = split_heads(self.attn.v(a0), h).transpose(1, 2)
        ks, vs = kv                                                       # [B, h, S, dh]
        scale = 1.0 / math.sqrt(q.shape[-1])
        s_anchor = (q @ ka.transpose(-1, -2)) * scale                     # [B, h, N, P, P]
        s_anchor = s_anchor.masked_fill(~causal, float("-inf"))           # weight exactly 0
        s_scene = (q.reshape(B, h, N * P, -1) @ ks.transpose(-1, -2)) * scale  # [B, h, NP, S]
        w = torch.softmax(torch.cat([s_anchor.reshape(B, h, N * P, P), s_scene], -1), dim=-1)
        o = (w[..., :P].reshape(B, h, N, P, P) @ va).reshape(B, h, N * P, -1) + w[..., P:] @ vs
        o = o.transpose(1, 2).reshape(B, N, P, d)                        # heads -> columns
        x = x + self.attn.o(o)
        return x + self.ffn(self.norm2(x))


class StageI(nn.Module):
    """Autoregressive intent (MHCA_T): A_AR = norm(layers(A0)), Y1 = pose_head(A_AR)."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.layers = nn.ModuleList(Stage1Layer(cfg) for _ in range(cfg.n_stage1_layers))
        self.norm = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.pose_head = nn.Linear(cfg.d_model, 3)
        P = cfg.n_poses
        # query p sees anchor rows p' <= p (history and image rows are always visible)
        self.register_buffer("causal", torch.ones(P, P, dtype=torch.bool).tril(), persistent=False)

    def forward(self, a0, scene_kv):
        x = a0
        for layer, kv in zip(self.layers, scene_kv):
            x = layer(x, a0, kv, self.causal)
        a_ar = self.norm(x)
        return a_ar, self.pose_head(a_ar)


class CrossBlock(nn.Module):
    """MHCA_S: Z <- Z + MHA(norm(Z), F')."""

    def __init__(self, cfg: Config):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.d_model, eps=cfg.layer_norm_eps)
        self.attn = Attention(cfg.d_model, cfg.n_heads)

    def scene_kv(self, image_tokens):
        return split_heads(self.attn.k(image_tokens), self.attn.h), split_heads(self.attn.v(image_tokens), self.attn.h)

    def forward(self, z, kv):
        B, N, P, d = z.shape
        ks, vs = kv                                                      # [B, h, L, dh]
        q = split_heads(self.attn.q(self.norm(z)).reshape(B, N * P, d), self.attn.h)
        w = torch.softmax(q @ ks.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)
        return z + self.attn.o(merge_heads(w @ vs).reshape(B, N, P, d))


class DecoderLayer(PreNormLayer):
    """Self-attention over one candidate's P tokens, then FFN."""

    def forward(self, z):
        u = self.norm1(z)
        z = z + self.attn(u, u)
        return z + self.ffn(self.norm2(z))


def timestep_embedding(t: int, d: int) -> torch.Tensor:
    """[sin(t f_i), cos(t f_i)], f_i = exp(-ln(10000) i / (d/2)), in float64."""
    i = torch.arange(d // 2, dtype=torch.float64)
    f = torch.exp(-math.log(10000.0) * i / (d // 2))
    return torch.cat([torch.sin(t * f), torch.cos(t * f)])


class StageII(nn.Module):
    """One-step x0-prediction refiner: embed x_t, MHCA_S, decoder, output MLP."""

    def __init__(self, cfg: Config):
        super().__init__()
        d = cfg.d_model
        self.time_mlp = mlp(d, d, d)
        self.pose_embed = nn.Linear(3, d)
        self.pose_pos = nn.Parameter(torch.zeros(cfg.n_poses, d))
        self.cross = CrossBlock(cfg)
        self.decoder = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.n_decoder_layers))
        self.norm = nn.LayerNorm(d, eps=cfg.layer_norm_eps)
        self.head = mlp(d, d, 3)
        self.c_a = float(cfg.diffusion["c_a"])
        self.c_s = float(cfg.diffusion["c_s"])
        self.register_buffer("temb", timestep_embedding(cfg.diffusion["step"], d), persistent=False)

    def forward(self, a_ar, y1, eps, image_kv):
        """-> (A_hat [B, N, P, d], o [B, N, P, 3] normalised output)."""
        x_t = self.c_a * y1 + self.c_s * eps
        tvec = self.time_mlp(self.temb.to(a_ar.dtype))
        z = self.pose_embed(x_t) + tvec + self.pose_pos + a_ar
        z = self.cross(z, image_kv)
        for layer in self.decoder:
            z = layer(z)
        a_hat = self.norm(z)
        return a_hat, self.head(a_hat)


@dataclass
class SceneCache:
    """Per-scene tensors reused by every round (leading dim B)."""
    ego: torch.Tensor
    wbar: torch.Tensor            # [B, 5] normalised preference (README §6)
    stage1_kv: list
    image_kv: tuple

    def select(self, idx: torch.Tensor) -> "SceneCache":
        pick = lambda t: t.index_select(0, idx)  # noqa: E731
        return SceneCache(pick(self.ego), pick(self.wbar), [(pick(k), pick(v)) for k, v in self.stage1_kv],
                          (pick(self.image_kv[0]), pick(self.image_kv[1])))


class Actor(nn.Module):
    def __init__(self, cfg: Config):
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.image_proj = nn.Linear(cfg.d_image, d)
        self.image_pos = nn.Parameter(torch.zeros(cfg.n_image_tokens, d))
        self.history_embed = nn.Linear(3, d)
        self.history_pos = nn.Parameter(torch.zeros(cfg.n_history, d))
        self.anchor_init = AnchorInit(cfg)
        self.stage1 = StageI(cfg)
        self.stage2 = StageII(cfg)
        self.poses = PoseNorm(cfg)
        self.register_buffer("anchors", torch.zeros(cfg.n_candidates, cfg.n_poses, 3))

    def encode_scene(self, ego, history, image_features, wbar) -> SceneCache:
        """ego [B, E], history [B, M_h, 3] (metric), image_features [B, L, D_f], wbar [B, 5]."""
        f_img = self.image_proj(image_features) + self.image_pos
        h_hist = self.history_embed(self.poses.norm(history)) + self.history_pos
        memory = torch.cat([h_hist, f_img], dim=1)             # [H'; F'], not normalised
        return SceneCache(ego, wbar, [layer.scene_kv(memory) for layer in self.stage1.layers],
                          self.stage2.cross.scene_kv(f_img))

    def propose(self, cache: SceneCache, anchors, eps, t=0):
        """anchors [B, N, P, 3] metric, eps [B, N, P, 3], round t -> (Y1, T_pred, A_hat)."""
        a0 = self.anchor_init(self.poses.norm(anchors), cache.ego, cache.wbar, t)
        a_ar, y1 = self.stage1(a0, cache.stage1_kv)
        a_hat, o = self.stage2(a_ar, y1, eps, cache.image_kv)
        xy = self.poses.denorm(o)[..., :2]
        heading = math.pi * torch.tanh(o[..., 2:3])
        return y1, torch.cat([xy, heading], dim=-1), a_hat

    def forward(self, ego, history, image_features, wbar, anchors, eps, t=0):
        return self.propose(self.encode_scene(ego, history, image_features, wbar), anchors, eps, t)
