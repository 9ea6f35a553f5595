"""Every binary of the workspace answers --help with exit 0 and a usage text (issue 35): the
list comes from `cargo metadata`, so a new binary is covered without touching this file."""
import json
import subprocess

import pytest

from harness import ROOT


def binaries():
    meta = json.loads(subprocess.run(["cargo", "metadata", "--no-deps", "--format-version", "1"], cwd=ROOT,
                                     check=True, capture_output=True, text=True).stdout)
    return sorted(t["name"] for p in meta["packages"] for t in p["targets"] if "bin" in t["kind"])


def test_the_workspace_has_its_binaries():
    assert {"evadrive-server", "server-bench", "engine-bench", "gpu-bench", "evadrive-client",
            "evadrive-loadtest"} <= set(binaries())


@pytest.mark.parametrize("name", binaries())
def test_help_exits_0(name):
    out = subprocess.run([str(ROOT / "target" / "release" / name), "--help"], capture_output=True, text=True,
                         timeout=30)
    assert out.returncode == 0, (name, out.returncode, out.stderr[-2000:])
    assert "usage" in out.stdout.lower(), (name, out.stdout[:500])
    assert "panicked" not in out.stderr


@pytest.mark.parametrize("name", ["engine-bench", "gpu-bench"])
def test_a_bad_flag_is_a_usage_error_not_a_panic(name):
    out = subprocess.run([str(ROOT / "target" / "release" / name), "--no-such-flag", "x"], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 2 and "unknown flag --no-such-flag" in out.stderr and "panicked" not in out.stderr
