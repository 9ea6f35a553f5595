"""The training chain's numeric pins (evadrive.train.reproducible): `ensure` re-runs the module with
every pin in its environment, once, before numpy and torch load; the pins take effect."""
import json
import os
import subprocess
import sys
from pathlib import Path

from evadrive.train import reproducible

PROBE = """
import json, sys
from evadrive.train import reproducible
reproducible.ensure("probe_pins")
import numpy, torch
from numpy._core._multiarray_umath import __cpu_features__ as f
print(json.dumps({"env": reproducible.pinned(), "argv": sys.argv[1:], "torch": torch.backends.cpu.get_cpu_capability(),
                  "numpy_v4": bool(f.get("X86_V4"))}))
"""


def _run(tmp_path, env):
    (tmp_path / "probe_pins.py").write_text(PROBE)
    env = {k: v for k, v in {**os.environ, **env}.items() if k not in reproducible.PINS or k in env}
    pp = os.pathsep.join([str(tmp_path), str(Path(reproducible.__file__).parents[1])])
    r = subprocess.run([sys.executable, "-m", "probe_pins", "--flag", "a b"], env={**env, "PYTHONPATH": pp},
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def test_ensure_reexecs_with_every_pin_and_keeps_the_arguments(tmp_path):
    out = _run(tmp_path, {})
    assert out["env"] == reproducible.PINS
    assert out["argv"] == ["--flag", "a b"]
    assert out["torch"] in ("AVX2", "DEFAULT")          # never AVX512, whatever the CPU has
    assert not out["numpy_v4"]


def test_unpinned_runs_as_it_is(tmp_path):
    out = _run(tmp_path, {reproducible.OFF: "1"})
    assert all(v is None for v in out["env"].values())
