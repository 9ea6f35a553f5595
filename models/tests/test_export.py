"""Export/load round trip and every refusal of the loader (README §8). Needs torch."""
import json
import shutil

import numpy as np
import pytest

import torch  # noqa: E402  (a required dependency: missing it must fail, not skip)

from evadrive.contract import export  # noqa: E402
from evadrive.contract import st_io
from evadrive.contract.export import ModelFormatError, load, save  # noqa: E402
from evadrive.golden.readme import README, render  # noqa: E402
from conftest import MODELS  # noqa: E402


@pytest.fixture
def folder(tmp_path):
    dst = tmp_path / "tiny"
    shutil.copytree(MODELS / "tiny", dst)
    return dst


def tensors(path):
    from safetensors.numpy import load_file
    return load_file(str(path))


def test_round_trip(folder, tmp_path):
    actor, critic, cfg = load(folder)
    save(actor, critic, cfg, tmp_path / "again")
    for f in ("manifest.json", "actor.safetensors", "critic.safetensors"):
        assert (tmp_path / "again" / f).read_bytes() == (folder / f).read_bytes(), f
    a2, c2, cfg2 = load(tmp_path / "again")
    assert cfg2 == cfg
    for (k, v), (k2, v2) in zip(actor.state_dict().items(), a2.state_dict().items()):
        assert k == k2 and v.dtype == torch.float32 and torch.equal(v, v2)
    assert all(torch.equal(critic.state_dict()[k], v) for k, v in c2.state_dict().items())


def test_st_io_readable_by_safetensors(tmp_path):
    data = {"b": np.arange(6, dtype=np.float64).reshape(2, 3), "a": np.array([1, 2], dtype=np.int64),
            "c": np.array([2 ** 63 + 1], dtype=np.uint64), "d": np.ones((0, 3), dtype=np.float32)}
    st_io.save(data, tmp_path / "x.safetensors", metadata={"z": "1", "y": "2"})
    from safetensors import safe_open
    with safe_open(str(tmp_path / "x.safetensors"), framework="numpy") as f:
        assert f.metadata() == {"z": "1", "y": "2"}
        for k, v in data.items():
            got = f.get_tensor(k)
            assert got.dtype == v.dtype and np.array_equal(got, v)


def refuse(folder, match):
    with pytest.raises(ModelFormatError, match=match):
        load(folder)


@pytest.mark.parametrize("fname", ["manifest.json", "actor.safetensors", "critic.safetensors"])
def test_refuses_missing_file(folder, fname):
    (folder / fname).unlink()
    refuse(folder, rf"{fname}: missing file")


@pytest.mark.parametrize("key,value,match", [("format", "onnx", "unknown format"),
                                             ("format_version", 1, "format_version 1, this loader reads 2")])
def test_refuses_unknown_format(folder, key, value, match):
    m = json.loads((folder / "manifest.json").read_text())
    m[key] = value
    (folder / "manifest.json").write_text(json.dumps(m))
    refuse(folder, rf"manifest.json: {match}")


def rewrite(folder, fname, edit):
    t = tensors(folder / fname)
    edit(t)
    st_io.save(t, folder / fname)


def test_refuses_missing_tensor(folder):
    rewrite(folder, "actor.safetensors", lambda t: t.pop("stage1.layers.1.ffn.2.bias"))
    refuse(folder, r"actor.safetensors: missing tensor stage1.layers.1.ffn.2.bias")


def test_refuses_extra_tensor(folder):
    rewrite(folder, "critic.safetensors", lambda t: t.update({"mlp.4.weight": np.zeros(3, np.float32)}))
    refuse(folder, r"critic.safetensors: unexpected tensor mlp.4.weight")


def test_refuses_wrong_shape(folder):
    rewrite(folder, "actor.safetensors", lambda t: t.update({"image_pos": np.zeros((11, 32), np.float32)}))
    refuse(folder, r"actor.safetensors: tensor image_pos has shape \[11, 32\], expected \[10, 32\]")


def test_refuses_wrong_dtype(folder):
    rewrite(folder, "critic.safetensors", lambda t: t.update({"mlp.0.bias": t["mlp.0.bias"].astype(np.float64)}))
    refuse(folder, r"critic.safetensors: tensor mlp.0.bias has dtype F64")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_refuses_non_finite(folder, bad):
    def edit(t):
        t["stage2.head.2.weight"][1, 2] = bad
    rewrite(folder, "actor.safetensors", edit)
    refuse(folder, r"actor.safetensors: tensor stage2.head.2.weight has a non-finite value")


def test_refuses_garbage(folder):
    (folder / "actor.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00not json")
    refuse(folder, r"actor.safetensors: not a safetensors file")


def test_readme_tables_in_sync():
    assert README.read_text() == render(README.read_text()), "run python -m evadrive.readme"


def test_list_cli(capsys):
    export.main(["--list", "tiny"])
    out = capsys.readouterr().out
    assert "stage2.decoder.0.ffn.2.bias" in out and "[16, 6, 3]" in out


def test_content_version_covers_the_steps_of_a_format_3_manifest(tmp_path):
    """README §8: the same weights under other steps answer differently, so their version differs;
    a format-2 manifest's version is its weights' alone (every earlier version stands)."""
    import json
    import shutil
    from evadrive.contract.export import content_version
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(MODELS / "stepped", a)
    shutil.copytree(MODELS / "stepped", b)
    m = json.loads((b / "manifest.json").read_text())
    (b / "manifest.json").write_text(json.dumps(dict(m, elite_step=0.3)))
    assert content_version(a) != content_version(b)
    (b / "manifest.json").write_text(json.dumps(dict(m, name="renamed")))
    assert content_version(a) == content_version(b)
    two = {k: v for k, v in m.items() if k not in ("elite_step", "offspring_step")}
    (b / "manifest.json").write_text(json.dumps(dict(two, format_version=2)))
    import hashlib
    h = hashlib.sha256((b / "actor.safetensors").read_bytes())
    h.update((b / "critic.safetensors").read_bytes())
    assert content_version(b) == "sha256-" + h.hexdigest()[:16]
