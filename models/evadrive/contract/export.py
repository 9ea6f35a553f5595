"""Model folders (README §8): save(actor, critic, cfg, folder) and a strict load(folder).

`python -m evadrive.export --list tiny` prints the tensor table of README §10.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from evadrive.contract import st_io
from evadrive.contract.config import CONFIGS, GATHER_FORMAT_VERSION, STEPPED_FORMAT_VERSION, Config

ACTOR_FILE, CRITIC_FILE, MANIFEST_FILE = "actor.safetensors", "critic.safetensors", "manifest.json"


class ModelFormatError(ValueError):
    """A model folder the loader refuses; the message names the file and the tensor."""


def _save_file(tensors: dict, path: Path) -> None:
    # float32 little-endian, written deterministically (st_io) so folders regenerate bit for bit
    st_io.save({k: np.asarray(v, dtype="<f4") for k, v in tensors.items()}, path)


def state_numpy(module) -> dict:
    return {k: v.detach().to("cpu").float().numpy() for k, v in module.state_dict().items()}


def save_state(actor_state: dict, critic_state: dict, cfg: Config, folder) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cfg.write(folder / MANIFEST_FILE)
    _save_file(actor_state, folder / ACTOR_FILE)
    _save_file(critic_state, folder / CRITIC_FILE)


def save(actor, critic, cfg: Config, folder) -> None:
    save_state(state_numpy(actor), state_numpy(critic), cfg, folder)


def model_version(folder) -> str:
    """The manifest's `version`, else the content version (README §8, `content_version`)."""
    folder = Path(folder)
    explicit = json.loads((folder / MANIFEST_FILE).read_text()).get("version", "")
    return explicit or content_version(folder)


def content_version(folder) -> str:
    """`sha256-` and the first 16 hex digits of SHA-256 over the folder's actor.safetensors then
    critic.safetensors, then a format-3 or 4 manifest's elite_step and offspring_step as
    little-endian float64, then a format-4 manifest's `critic` as canonical JSON (sorted keys,
    no spaces): the identity of the weights and the loop, whatever the folder is called."""
    import hashlib
    import struct
    folder = Path(folder)
    h = hashlib.sha256((folder / ACTOR_FILE).read_bytes())
    h.update((folder / CRITIC_FILE).read_bytes())
    m = json.loads((folder / MANIFEST_FILE).read_text())
    if m.get("format_version") in (STEPPED_FORMAT_VERSION, GATHER_FORMAT_VERSION):
        h.update(struct.pack("<dd", float(m["elite_step"]), float(m["offspring_step"])))
    if m.get("format_version") == GATHER_FORMAT_VERSION:   # the critic's declaration, canonical JSON
        h.update(json.dumps(m["critic"], sort_keys=True, separators=(",", ":")).encode())
    return "sha256-" + h.hexdigest()[:16]


def upgrade_v1(src, dst) -> None:
    """A format-1 folder as format 2 with the same answers: the preference and round embeddings
    are zero (they add nothing) and the loop is the paper's (v1's only loop)."""
    import json
    from safetensors.numpy import load_file
    src, dst = Path(src), Path(dst)
    m = json.loads((src / MANIFEST_FILE).read_text())
    if m.get("format_version") != 1:
        raise ModelFormatError(f"{src / MANIFEST_FILE}: format_version {m.get('format_version')!r}, expected 1")
    m.update(format_version=2, loop="paper", n_elite=0, tau_preference=0.05)
    cfg = Config.from_manifest(m, str(src / MANIFEST_FILE))
    actor, critic = load_file(str(src / ACTOR_FILE)), load_file(str(src / CRITIC_FILE))
    d, O = cfg.d_model, len(cfg.objectives)
    actor.update({"anchor_init.pref_embed.weight": np.zeros((d, O)), "anchor_init.pref_embed.bias": np.zeros(d),
                  "anchor_init.round_embed": np.zeros((cfg.max_iterations, d))})
    critic.update({"pref_embed.weight": np.zeros((cfg.d_critic, O)), "pref_embed.bias": np.zeros(cfg.d_critic)})
    save_state(actor, critic, cfg, dst)


def read_tensors(path: Path, expected: dict) -> dict:
    """Read a safetensors file and check it holds exactly `expected` {name: shape}, float32, finite."""
    from safetensors import safe_open
    if not path.is_file():
        raise ModelFormatError(f"{path}: missing file")
    try:
        f = safe_open(str(path), framework="numpy")
        names = set(f.keys())
    except Exception as e:  # noqa: BLE001 - any parse failure is a refusal
        raise ModelFormatError(f"{path}: not a safetensors file ({e})") from e
    missing = sorted(set(expected) - names)
    if missing:
        raise ModelFormatError(f"{path}: missing tensor {missing[0]}" + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""))
    extra = sorted(names - set(expected))
    if extra:
        raise ModelFormatError(f"{path}: unexpected tensor {extra[0]}")
    out = {}
    for name, shape in expected.items():
        sl = f.get_slice(name)
        dtype = sl.get_dtype()
        if dtype != "F32":
            raise ModelFormatError(f"{path}: tensor {name} has dtype {dtype}, expected F32")
        got = tuple(sl.get_shape())
        if got != tuple(shape):
            raise ModelFormatError(f"{path}: tensor {name} has shape {list(got)}, expected {list(shape)}")
        a = f.get_tensor(name)
        if not np.isfinite(a).all():
            raise ModelFormatError(f"{path}: tensor {name} has a non-finite value")
        out[name] = a
    return out


def load(folder, dtype=None):
    """folder -> (actor, critic, cfg); modules in eval mode, float32 unless dtype is given."""
    import torch
    from evadrive.contract.actor import Actor
    from evadrive.contract.critic import Critic
    folder = Path(folder)
    try:
        cfg = Config.read(folder / MANIFEST_FILE)
    except FileNotFoundError as e:
        raise ModelFormatError(f"{folder / MANIFEST_FILE}: missing file") from e
    except (ValueError, TypeError) as e:
        raise ModelFormatError(str(e)) from e
    actor, critic = Actor(cfg), Critic(cfg)
    for module, fname in ((actor, ACTOR_FILE), (critic, CRITIC_FILE)):
        expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
        tensors = read_tensors(folder / fname, expected)
        module.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in tensors.items()})
    actor.eval(), critic.eval()
    if dtype is not None:
        actor.to(dtype), critic.to(dtype)
    return actor, critic, cfg


# --- README §10 tensor table ------------------------------------------------------------

def tensor_shapes(cfg: Config):
    from evadrive.contract.actor import Actor
    from evadrive.contract.critic import Critic
    return ([(k, tuple(v.shape)) for k, v in Actor(cfg).state_dict().items()],
            [(k, tuple(v.shape)) for k, v in Critic(cfg).state_dict().items()])


def tensor_table() -> str:
    """Markdown table: every tensor with its symbolic shape and its tiny and paper shapes.

    Layer indices are collapsed to {i}. Symbolic shapes come from a probe configuration whose
    sizes are all distinct, so each number maps back to one symbol.
    """
    import dataclasses
    import re
    tiny, paper = CONFIGS["tiny"], CONFIGS["paper"]
    probe = dataclasses.replace(tiny, name="probe", d_model=40, n_heads=4, d_ffn=72, n_candidates=11,
                                n_poses=7, n_history=13, n_image_tokens=17, d_image=19, d_critic=23,
                                max_iterations=6, default_iterations=2)
    symbol = {40: "d", 80: "2d", 72: "F", 11: "N", 7: "P", 13: "M_h", 17: "L", 19: "D_f", 8: "E",
              23: "d_critic", 3: "3", 5: "5", 6: "K_max"}
    collapse = lambda n: re.sub(r"\.(layers|decoder)\.\d+\.", r".\1.{i}.", n)  # noqa: E731
    rows = ["| file | tensor | shape | `tiny` | `paper` |", "|---|---|---|---|---|"]
    shapes = {c.name: tensor_shapes(c) for c in (tiny, paper, probe)}
    for f, fname in enumerate((ACTOR_FILE, CRITIC_FILE)):
        seen = set()
        as_dict = {c: {collapse(k): v for k, v in shapes[c][f]} for c in shapes}
        for name, ps in shapes["probe"][f]:
            key = collapse(name)
            if key in seen:
                continue
            seen.add(key)
            sym = ", ".join(symbol[x] for x in ps)
            rows.append(f"| `{fname}` | `{key}` | `[{sym}]` | `{list(as_dict['tiny'][key])}` | "
                        f"`{list(as_dict['paper'][key])}` |")
    rows.append("")
    rows.append("`{i}` runs over `0..n_stage1_layers` for `stage1.layers`, `0..n_decoder_layers` "
                "for `stage2.decoder`. All tensors float32.")
    return "\n".join(rows)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--list", metavar="CONFIG", help="print the tensor name/shape table of a config")
    ap.add_argument("--table", action="store_true", help="print the README §10 table (both configs)")
    args = ap.parse_args(argv)
    if args.table:
        print(tensor_table())
    elif args.list:
        actor, critic = tensor_shapes(CONFIGS[args.list])
        n = 0
        for fname, items in ((ACTOR_FILE, actor), (CRITIC_FILE, critic)):
            for name, shape in items:
                print(f"{fname:20s} {name:40s} {list(shape)}")
                n += int(np.prod(shape))
        print(f"total {n} values")
    else:
        ap.print_help()


if __name__ == "__main__":
    main()
