"""The deployment checks (tests/deploy) read the repository's files; their paths and tools are in
tests/harness (paths.py, deploy.py).

The image the podman tests run (test_container.py, test_kube_play.py) is built once per session
here: the Dockerfile's `prebuilt` target around target/release/evadrive-server, on the
debian:bookworm-slim stand-in of deploy/offline-base.sh (no registry is reachable here).
"""
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from harness.paths import BINARY, DEPLOY, ROOT

IMAGE = "localhost/evadrive-server:test"
BASE = "docker.io/library/debian:bookworm-slim"
# vfs storage: no overlayfs in this sandbox's user namespace (runtime flags: see the tests).
PODMAN = ["podman", "--storage-driver", "vfs"]


def _podman(*args, timeout=300):
    out = subprocess.run([*PODMAN, *args], capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, f"podman {' '.join(args)}: {out.stdout}{out.stderr}"
    return out


def _podman_unusable():
    if not shutil.which("podman"):
        return "podman is not installed (tests/setup-system.sh installs it as root)"
    out = subprocess.run([*PODMAN, "info"], capture_output=True, text=True)
    if out.returncode != 0:
        return f"podman cannot run here: {out.stderr.strip()[-300:]}"
    return None


def require_podman():
    """Skips, saying why, where podman cannot run; EVADRIVE_REQUIRE_CONTAINER=1 (CI) makes that
    a failure."""
    why = _podman_unusable()
    if why:
        if os.environ.get("EVADRIVE_REQUIRE_CONTAINER") == "1":
            pytest.fail(f"EVADRIVE_REQUIRE_CONTAINER=1 but {why}")
        pytest.skip(why)


def _base_is_current():
    out = subprocess.run([*PODMAN, "image", "inspect", "--format", "{{.Config.Env}}", BASE],
                         capture_output=True, text=True)
    # A stand-in made before offline-base.sh set the official image's PATH is made again.
    return out.returncode == 0 and "PATH=" in out.stdout


@pytest.fixture(scope="session")
def image():
    require_podman()
    assert BINARY.exists(), "build first: cargo build --release"
    if not _base_is_current():
        env = {**os.environ, "PODMAN": " ".join(PODMAN)}
        out = subprocess.run([str(DEPLOY / "offline-base.sh")], env=env, capture_output=True, text=True,
                             timeout=600)
        assert out.returncode == 0, out.stdout + out.stderr
    with tempfile.TemporaryDirectory() as dist:
        shutil.copy(BINARY, Path(dist) / "evadrive-server")
        _podman("build", "--isolation", "chroot", "--network", "host", "--pull=never", "--format", "docker",
                "--build-context", f"dist={dist}", "--target", "prebuilt", "-f", str(DEPLOY / "Dockerfile"),
                "-t", IMAGE, str(ROOT))
    yield IMAGE
    subprocess.run([*PODMAN, "rmi", "-f", IMAGE], capture_output=True)
