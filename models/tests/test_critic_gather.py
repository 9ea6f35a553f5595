"""The gather critic of README §5b: its reads, its raster layout, its manifest checks."""
import copy
import json
import shutil

import numpy as np
import pytest
import torch

from evadrive.contract import critic as critic_mod
from evadrive.contract import export
from evadrive.world import features
from evadrive.world import labelled
from evadrive.contract.config import CONFIGS, Config
from conftest import MODELS


def test_reads_are_grid_sample_bilinear_zeros():
    """§5b's taps, weights and zero padding are exactly PyTorch's grid_sample (align_corners=False)."""
    cfg = CONFIGS["gathered"]
    r = cfg.raster
    g = torch.Generator().manual_seed(0)
    raster = torch.rand(2, r["channels"], r["rows"], r["cols"], generator=g, dtype=torch.float64)
    traj = torch.rand(2, 5, cfg.n_poses, 3, generator=g, dtype=torch.float64)
    traj[..., 0] = traj[..., 0] * 60 - 10            # beyond the raster on both sides
    traj[..., 1] = traj[..., 1] * 30 - 22
    traj[..., 2] = (traj[..., 2] - 0.5) * 6
    got = critic_mod.gather(cfg, raster, traj)       # [B, N, P, Q C]
    pts = torch.tensor(cfg.critic["points"], dtype=torch.float64)
    c, s = torch.cos(traj[..., 2:3]), torch.sin(traj[..., 2:3])
    px = traj[..., 0:1] + c * pts[:, 0] - s * pts[:, 1]
    py = traj[..., 1:2] + s * pts[:, 0] + c * pts[:, 1]
    gx = (py - r["origin"][1]) / (r["cell"] * r["cols"]) * 2 - 1     # grid_sample's x is the column
    gy = (px - r["origin"][0]) / (r["cell"] * r["rows"]) * 2 - 1
    want = torch.nn.functional.grid_sample(raster, torch.stack([gx, gy], -1).reshape(2, -1, 1, 2),
                                           mode="bilinear", padding_mode="zeros", align_corners=False)
    want = want[..., 0].reshape(2, r["channels"], 5, cfg.n_poses, len(pts)).permute(0, 2, 3, 4, 1)
    assert torch.allclose(got, want.reshape(got.shape), atol=1e-12)
    assert (got == 0).any() and (got != 0).mean(dtype=torch.float64) > 0.2     # both cases exercised


def test_fine_features_extend_the_coarse_ones_and_carry_the_raster():
    sc = next(s for s in (labelled.generate("val", i) for i in range(50))
              if (~s.agent_static).any() and np.abs(s.agents[~s.agent_static, 0, :2]).max() < 30)
    fine = features.encode(sc, fine=True)["image_features"]
    cfg = CONFIGS["demo"]
    assert fine.shape == (cfg.n_image_tokens, cfg.d_image) == (32, features.D_FINE)
    assert np.array_equal(fine[:, :32], features.encode(sc)["image_features"])
    assert np.array_equal(features.for_model(fine, 32), fine[:, :32])
    raster = critic_mod.raster_of(cfg, torch.from_numpy(fine)[None])[0].numpy()
    assert np.array_equal(raster, features.fine_bev(sc))
    r = cfg.raster        # the declaration agrees with the encoder
    assert (r["channels"], r["rows"], r["cols"], tuple(r["patch"]), r["cell"]) == (
        len(features.FINE_CHANNELS), 64, 32, features.FINE_PATCH, features.FINE_RES)
    assert r["origin"] == [features.EXTENT[0][0], features.EXTENT[1][0]] and r["feature_offset"] == features.D_FEATURE
    # the others' occupancy moves over the plan's times (the coarse tokens stop at 2 s)
    movers = raster[2:10]
    assert movers.sum() > 0 and not np.array_equal(movers[0], movers[-1])


def _manifest(**change):
    m = json.loads((MODELS / "gathered" / "manifest.json").read_text())
    m["critic"] = copy.deepcopy(m["critic"])
    for k, v in change.items():
        if k.startswith("raster_"):
            m["critic"]["raster"][k[7:]] = v
        elif k.startswith("critic_"):
            m["critic"][k[7:]] = v
        else:
            m[k] = v
    return m


@pytest.mark.parametrize("change,match", [
    ({"raster_patch": [3, 2]}, "tile"),
    ({"raster_rows": 12}, "tile"),
    ({"raster_feature_offset": 9}, "exceeds d_image"),
    ({"raster_cell": 0.0}, "cell positive"),
    ({"raster_channels": 0}, "positive integers"),
    ({"critic_kind": "attention"}, "critic.kind"),
    ({"critic_points": []}, "critic.points"),
    ({"critic_extra": 1}, "exactly kind, raster and points"),
])
def test_format_4_refusals_name_the_file(change, match):
    with pytest.raises(ValueError, match=match) as e:
        Config.from_manifest(_manifest(**change), "x/manifest.json")
    assert str(e.value).startswith("x/manifest.json: ")


def test_format_3_with_a_critic_and_format_4_without_are_refused():
    m = _manifest(format_version=3)
    with pytest.raises(ValueError, match="unknown field"):
        Config.from_manifest(m, "m.json")
    m = _manifest()
    del m["critic"]
    with pytest.raises(ValueError, match="missing field"):
        Config.from_manifest(m, "m.json")


def test_content_version_covers_the_critic_declaration(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(MODELS / "gathered", a)
    shutil.copytree(MODELS / "gathered", b)
    (b / "manifest.json").write_text(json.dumps(_manifest(raster_cell=3.0), indent=2) + "\n")
    assert export.content_version(a) != export.content_version(b)
    assert export.content_version(a) == export.content_version(MODELS / "gathered")
