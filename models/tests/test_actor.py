"""Actor structure: state_dict keys, the rectangular causal mask (README §4). Needs torch."""
import numpy as np
import pytest

import torch  # noqa: E402  (a required dependency: missing it must fail, not skip)

from evadrive.contract.actor import Actor  # noqa: E402
from evadrive.contract.config import PAPER, TINY  # noqa: E402
from evadrive.contract.critic import Critic  # noqa: E402
from evadrive.contract.export import load  # noqa: E402
from conftest import MODELS  # noqa: E402


@pytest.fixture(scope="module")
def tiny():
    actor, critic, cfg = load(MODELS / "tiny", dtype=torch.float64)
    return actor, critic, cfg


def inputs(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    ego = torch.randn(B, cfg.d_ego, generator=g, dtype=torch.float64)
    hist = torch.randn(B, cfg.n_history, 3, generator=g, dtype=torch.float64)
    img = torch.rand(B, cfg.n_image_tokens, cfg.d_image, generator=g, dtype=torch.float64)
    anchors = torch.randn(B, cfg.n_candidates, cfg.n_poses, 3, generator=g, dtype=torch.float64) * 5
    eps = torch.randn(B, cfg.n_candidates, cfg.n_poses, 3, generator=g, dtype=torch.float64)
    return ego, hist, img, anchors, eps


def wbar(B=2, w=(0.2, 0.2, 0.2, 0.2, 0.2)):
    return torch.tensor([w] * B, dtype=torch.float64)


def test_state_dict_keys():
    keys = set(Actor(PAPER).state_dict())
    for k in ["image_proj.weight", "image_pos", "history_embed.bias", "history_pos", "anchors",
              "anchor_init.mlp.0.weight", "anchor_init.mlp.2.bias", "anchor_init.pose_embed.weight",
              "anchor_init.ego_embed.weight", "anchor_init.time_embed", "anchor_init.pref_embed.weight",
              "anchor_init.pref_embed.bias", "anchor_init.round_embed",
              "stage1.layers.1.attn.q.weight", "stage1.layers.0.norm1.weight", "stage1.layers.0.ffn.0.weight",
              "stage1.norm.weight", "stage1.pose_head.weight", "stage2.time_mlp.0.weight", "stage2.pose_pos",
              "stage2.pose_embed.weight", "stage2.cross.norm.weight", "stage2.cross.attn.o.bias",
              "stage2.decoder.1.norm1.weight", "stage2.decoder.0.attn.q.weight", "stage2.decoder.0.ffn.2.bias",
              "stage2.norm.weight", "stage2.head.0.weight", "stage2.head.2.weight"]:
        assert k in keys, k
    assert not any("temb" in k or "causal" in k or "offset" in k for k in keys)
    assert set(Critic(TINY).state_dict()) == {"mlp.0.weight", "mlp.0.bias", "mlp.2.weight", "mlp.2.bias",
                                              "pref_embed.weight", "pref_embed.bias"}
    n = sum(p.numel() for p in Actor(PAPER).parameters()) + sum(p.numel() for p in Critic(PAPER).parameters())
    assert 4e6 < n < 5e6


def stage1(actor, ego, hist, img, anchors):
    cache = actor.encode_scene(ego, hist, img, wbar(len(ego)))
    a0 = actor.anchor_init(actor.poses.norm(anchors), cache.ego, cache.wbar, 0)
    return actor.stage1(a0, cache.stage1_kv)


def test_causal_mask(tiny):
    actor, _, cfg = tiny
    ego, hist, img, anchors, _ = inputs(cfg)
    with torch.no_grad():
        a_ar, y1 = stage1(actor, ego, hist, img, anchors)
        for p in range(cfg.n_poses):
            changed = anchors.clone()
            changed[:, :, p] += torch.tensor([3.0, -2.0, 0.5], dtype=torch.float64)
            b_ar, _ = stage1(actor, ego, hist, img, changed)
            assert torch.equal(b_ar[:, :, :p], a_ar[:, :, :p]), p      # earlier queries untouched
            assert (b_ar[:, :, p:] - a_ar[:, :, p:]).abs().amax(-1).min() > 1e-6
        img2 = img.clone()
        img2[:, 3] += 1.0
        c_ar, _ = stage1(actor, ego, hist, img2, anchors)
        assert (c_ar - a_ar).abs().amax(-1).min() > 1e-9                  # every query sees the image
        hist2 = hist.clone()
        hist2[:, 0] += 1.0
        d_ar, _ = stage1(actor, ego, hist2, img, anchors)
        assert (d_ar - a_ar).abs().amax(-1).min() > 1e-9                  # ... and the history


def test_candidates_independent_within_scene(tiny):
    actor, _, cfg = tiny
    ego, hist, img, anchors, eps = inputs(cfg)
    with torch.no_grad():
        _, t1, _ = actor(ego, hist, img, wbar(), anchors, eps)
        anchors2, eps2 = anchors.clone(), eps.clone()
        anchors2[:, 5] += 1.0
        eps2[:, 5] += 1.0
        _, t2, _ = actor(ego, hist, img, wbar(), anchors2, eps2)
    others = [n for n in range(cfg.n_candidates) if n != 5]
    torch.testing.assert_close(t1[:, others], t2[:, others], rtol=1e-13, atol=1e-13)
    assert not torch.equal(t1[:, 5], t2[:, 5])


def test_heading_bounded_and_rewards_in_unit_interval(tiny):
    actor, critic, cfg = tiny
    ego, hist, img, anchors, eps = inputs(cfg)
    with torch.no_grad():
        _, traj, a_hat = actor(ego, hist, img, wbar(), anchors * 100, eps * 100)
        r = critic(a_hat, wbar())
    assert traj[..., 2].abs().max() <= np.pi
    assert r.shape == (2, cfg.n_candidates, 5) and (r >= 0).all() and (r <= 1).all()


def test_preference_and_round_condition_both_networks(tiny):
    """README §4, §5: wbar enters the actor (anchor tokens) and the critic; t enters the actor."""
    actor, critic, cfg = tiny
    ego, hist, img, anchors, eps = inputs(cfg)
    with torch.no_grad():
        _, t_bal, a_bal = actor(ego, hist, img, wbar(), anchors, eps)
        _, t_agg, a_agg = actor(ego, hist, img, wbar(w=(0.1, 0.2, 0.4, 0.1, 0.2)), anchors, eps)
        _, t_r1, _ = actor(ego, hist, img, wbar(), anchors, eps, 1)
        r_bal, r_other = critic(a_bal, wbar()), critic(a_bal, wbar(w=(0.4, 0.2, 0.1, 0.2, 0.1)))
    assert (t_bal - t_agg).abs().amax() > 1e-6 and (t_bal - t_r1).abs().amax() > 1e-6
    assert (r_bal - r_other).abs().amax() > 1e-6
