"""tests/torch_deps.py, which setup-python.sh uses to install torch's dependencies one at a time
and then to check them (the muted pip warnings must not hide a dependency left unmet)."""
import importlib.metadata
import subprocess
import sys
from pathlib import Path

import torch_deps

SCRIPT = Path(__file__).resolve().parents[1] / "torch_deps.py"


def test_a_met_requirement_passes_and_an_unmet_one_is_named():
    have = importlib.metadata.version("packaging")
    assert torch_deps.unmet([f"packaging=={have}", "packaging>=1"]) == []
    assert torch_deps.unmet(["packaging>=9999"]) == [f"packaging>=9999 (installed {have})"]
    assert torch_deps.unmet(["no-such-dist-evadrive"]) == ["no-such-dist-evadrive (not installed)"]


def test_the_skipped_and_the_foreign_markers_are_left_out():
    deps = torch_deps.dependencies("torch", {"triton"})
    assert deps and not any(d.startswith("triton") for d in deps)
    assert any(d.startswith("triton") for d in torch_deps.dependencies("torch"))
    assert all(";" not in d for d in deps)


def test_the_check_passes_on_this_venv_and_fails_with_triton_required():
    run = [sys.executable, str(SCRIPT), "--check"]
    subprocess.run(run + ["--skip", "triton"], check=True)
    failed = subprocess.run(run, capture_output=True, text=True)
    assert failed.returncode == 1 and "triton" in failed.stderr
