"""Manifest schema (README §8) and the configurations (§13). No torch."""
import json

import numpy as np
import pytest

from evadrive.contract import config
from evadrive.contract.config import CONFIGS, PAPER, TINY, Config


def test_sizes():
    assert (TINY.d_model, TINY.n_heads, TINY.d_ffn, TINY.n_candidates, TINY.n_poses, TINY.n_history,
            TINY.n_image_tokens, TINY.d_image, TINY.n_stage1_layers, TINY.n_decoder_layers,
            TINY.d_critic, TINY.default_guidance, TINY.tau) == (32, 4, 48, 16, 6, 3, 10, 20, 2, 1, 24, 4, 0.5)
    assert (PAPER.d_model, PAPER.n_heads, PAPER.d_ffn, PAPER.n_candidates, PAPER.n_poses, PAPER.n_history,
            PAPER.n_image_tokens, PAPER.d_image, PAPER.n_stage1_layers, PAPER.n_decoder_layers,
            PAPER.d_critic, PAPER.default_guidance, PAPER.tau) == (256, 8, 1024, 64, 8, 4, 256, 512, 2, 2, 256, 8, 0.5)
    assert PAPER.presets["aggressive"] == [0.1, 0.2, 0.4, 0.1, 0.2]


def test_diffusion_coefficients():
    betas = np.linspace(1e-2, np.sqrt(0.02), 1000) ** 2
    abar = np.prod(1 - betas[:9])
    c = TINY.diffusion
    assert c["step"] == 8 and c["c_a"] == pytest.approx(np.sqrt(abar), rel=1e-14)
    assert c["c_s"] == pytest.approx(np.sqrt(1 - abar), rel=1e-10)
    assert c["c_a"] ** 2 + c["c_s"] ** 2 == pytest.approx(1.0, abs=1e-15)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_manifest_round_trip(name, tmp_path):
    cfg = CONFIGS[name]
    cfg.write(tmp_path / "m.json")
    m = json.loads((tmp_path / "m.json").read_text())
    assert list(m)[:3] == ["format", "format_version", "name"]
    # format 3 only where the loop's steps differ from format 2's (README §6 step 2); format 4
    # exactly where the critic is the gather critic (§5b), and it always holds the steps
    assert m["format"] == "evadrive-model"
    assert m["format_version"] == (4 if cfg.gather else 3 if cfg.stepped else 2)
    assert ("elite_step" in m) == (cfg.stepped or cfg.gather)
    assert ("critic" in m) == cfg.gather
    assert Config.read(tmp_path / "m.json") == cfg
    folder = {"demo-coarse": "previous/demo-v4"}.get(name, name)     # the coarse demo ships as the previous one
    assert (tmp_path / "m.json").read_text() == (config.Path(__file__).parents[1] / folder / "manifest.json").read_text()


@pytest.mark.parametrize("change,match", [({"format": "other"}, "format"), ({"format_version": 1}, "format_version 1, this loader reads 2, 3 and 4"), ({"loop": "greedy"}, "loop"), ({"n_elite": 0}, "n_elite"),
                                          ({"tau": None, "__drop": "tau"}, "missing"), ({"extra": 1}, "unknown field")])
def test_manifest_refusals(change, match):
    m = TINY.to_manifest()
    drop = change.pop("__drop", None)
    m.update(change)
    if drop:
        del m[drop]
    with pytest.raises(ValueError, match=match):
        Config.from_manifest(m)


@pytest.mark.parametrize("change,match", [
    ({"elite_step": 0.2, "offspring_step": 0.2}, "unknown field"),                  # steps need format 3
    ({"format_version": 3}, "missing field"),
    ({"format_version": 3, "elite_step": 0.0, "offspring_step": 1.0}, "write 2"),
    ({"format_version": 3, "elite_step": -0.1, "offspring_step": 1.0}, r"\[0, 1\]"),
    ({"format_version": 3, "elite_step": 0.2, "offspring_step": 1.5}, r"\[0, 1\]"),
    ({"format_version": 3, "elite_step": 0.2, "offspring_step": 0.2, "loop": "paper", "n_elite": 0}, "no steps"),
])
def test_step_refusals(change, match):
    m = TINY.to_manifest()
    m.update(change)
    with pytest.raises(ValueError, match=match):
        Config.from_manifest(m)


def test_paper_loop_of_a_stepped_manifest_reads_as_format_2():
    m = config.paper_loop(config.DEMO_COARSE.to_manifest())
    cfg = Config.from_manifest(m)
    assert m["format_version"] == 2 and cfg.loop == "paper" and not cfg.stepped


def test_paper_loop_of_a_gather_manifest_keeps_its_critic():
    m = config.paper_loop(config.DEMO.to_manifest())
    cfg = Config.from_manifest(m)
    assert m["format_version"] == 4 and cfg.loop == "paper" and not cfg.stepped and cfg.critic == config.DEMO.critic
