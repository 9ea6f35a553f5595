"""The READMEs' commands work as written: every code block a user would paste is read out of
README.md and the crate READMEs it points to for the detail (server/, client/, loadtest/: DOCS;
never copied here) and run verbatim from the repository root, against the servers the README's
own commands start on its fixed ports (gRPC 127.0.0.1:50051, metrics :9090, HTTP :8000).

How a block is run:
- The README's first command (`cargo run --release -p evadrive-server`) is started as written, in
  its own process group, and the blocks that say "with the server running (first command above)"
  (README.md's and the crate READMEs' sections in DEFAULT_HEADINGS) run against it once it is
  SERVING (gRPC health on 127.0.0.1:50051).
- A block whose first command ends in ` &` starts its own server: that command is started as
  written (without the `&`, in its own process group, so the test can stop it), the rest of the
  block runs once it is SERVING, then the group is stopped (SIGTERM, then SIGKILL).
- Each command (a line, `\\` continuations and `<<EOF` here-documents joined) runs in
  `bash -o pipefail -c` and must exit 0; a few outputs are checked for what the README says they
  print (OUTPUT below, keyed by a piece of the command).
- Bare `pip` and `python` are an activated virtual environment's: PATH starts with a fresh venv's
  bin (made here, so `pip install ./client/python` installs into it, not into .venv or the
  system), then .venv/bin (grpcurl).
- The fenced ```python block after "From Python, generate stubs" runs with .venv/bin/python
  after the block before it (which makes its stubs).
- Substitutions, the only ones: long load-test and soak runs are shortened by APPENDING flags
  (SHORTEN below; `evadrive-loadtest` takes a flag's last value, `args_override_self`), and
  `--scene-file scene.json`'s file is written by the test (the README describes its fields).
- Blocks that are not run are in EXCLUDED with the reason (remote addresses, placeholders, the
  container/cluster commands tests/deploy covers, hour-long training). A block that is neither run
  nor excluded fails the test, so a new README block is classified when it is added.

The ports are fixed, so these tests run serially and expect nothing else on 50051/9090/8000.
"""
import os
import re
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from harness.paths import ROOT

README = ROOT / "README.md"
# The READMEs whose blocks are run, and per README the sections whose blocks run against the
# first command's server (a block elsewhere must start its own server or be EXCLUDED).
DEFAULT_HEADINGS = {
    README: ("Calling it", "From any language", "Tools: client, recording, replay, load test"),
    ROOT / "server" / "README.md": (),
    ROOT / "client" / "README.md": ("Commands", "Python"),
    ROOT / "loadtest" / "README.md": ("Open and closed loop", "Soak"),
}
DOCS = list(DEFAULT_HEADINGS)
PORTS = (50051, 9090, 8000)
GRPC = "127.0.0.1:50051"

# Appended to a command containing the key (the only substitution of durations and counts).
SHORTEN = {
    "evadrive-loadtest --rates": "--duration 1",
    "evadrive-loadtest --mode closed": "--duration 1",
    # 6 windows of 1 s, 5 after the warm-up (the slopes need 4); the saturation point 1 s.
    "evadrive-loadtest --mode paced": "--soak-seconds 6 --window-seconds 1 --drift-warmup-seconds 1 "
                                      "--prime-seconds 1 --duration 1",
}

# Blocks not run, by a piece of their first command, and why.
EXCLUDED = {
    "--addr 10.0.0.5:50051": "remote TLS servers (10.0.0.5, planner.example.com); tests/tools/test_client_tls.py "
                             "runs the TLS options against a local server",
    "kill -HUP <pid>": "placeholders (<pid>, /models/m); tests/api/test_reload.py covers the triggers",
    "docker build -f deploy/Dockerfile": "container and cluster commands: tests/deploy",
    "cargo build --release -p evadrive-server && .venv/bin/python -m evadrive.evaluate":
        "the full evaluation (minutes to hours on 2 cores): tests/model",
    ".venv/bin/python -m evadrive.train_highway": "hours of training and closed-loop evaluation",
    "from evadrive_client import Planner": "a fragment: ego_status, history and image_features are the caller's",
}
# Lines of the first block that are not the server command.
NOT_RUN_LINES = {"bash tests/run.sh": "the whole test suite (this test is part of it)"}

# What a command prints, by a piece of the command (regexes over stdout).
OUTPUT = {
    "grpcurl -plaintext 127.0.0.1:50051 list": r"evadrive\.v1\.Planner",
    "Planner/ModelInfo": r'"name":\s*"demo"',
    "Health/Check": r'"status":\s*"SERVING"',
    "curl -s 127.0.0.1:8000/v2/models/evadrive ": r'"name":\s*"evadrive"',
    "/v2/models/evadrive/infer": r'"name":\s*"trajectory"',
    "evadrive-client health": r"SERVING",
    "plan_golden.py": r"model demo: final candidate",
    "print([(p.x, p.y, p.heading)": r"^\[\(",
    "e.Planner(": r"\[\[",
}


def blocks(doc=README):
    """[(heading, kind, text)] of one README: kind "indented" (4-space code block) or "python"
    (fenced)."""
    out, heading, lines = [], "", doc.read_text().splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.startswith("#") and not line.startswith("    "):
            heading = line.lstrip("# ").strip()
        if line.startswith("```"):
            j = lines.index("```", i + 1)
            if line == "```python":
                out.append((heading, "python", "\n".join(lines[i + 1:j]) + "\n"))
            i = j + 1  # other fences (mermaid) are not commands
            continue
        if line.startswith("    ") and (i == 0 or not lines[i - 1].strip()):
            j = i
            while j < len(lines) and lines[j].startswith("    "):
                j += 1
            out.append((heading, "indented", "\n".join(x[4:] for x in lines[i:j]) + "\n"))
            i = j
            continue
        i += 1
    return out


def commands(text):
    """The block's commands: continuation lines and here-documents joined, comment lines left out."""
    out, lines, i = [], text.splitlines(), 0
    while i < len(lines):
        cmd = lines[i]
        i += 1
        if not cmd.strip() or cmd.lstrip().startswith("#"):
            continue
        while cmd.endswith("\\") and i < len(lines):
            cmd += "\n" + lines[i]
            i += 1
        m = re.search(r"<<-?\s*'?(\w+)'?", cmd)
        if m:
            end = m.group(1)
            while i < len(lines):
                cmd += "\n" + lines[i]
                i += 1
                if lines[i - 1].strip() == end:
                    break
        out.append(cmd)
    return out


def first_command():
    """The README's first command: the first line of its first block, as written (comment off)."""
    heading, kind, text = blocks()[0]
    return commands(text)[0].split("  #")[0].strip()


def port_open(port):
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def wait_ports_free(timeout=30):
    end = time.time() + timeout
    while any(port_open(p) for p in PORTS):
        if time.time() > end:
            busy = [p for p in PORTS if port_open(p)]
            pytest.fail(f"ports {busy} are in use: the README's commands need 127.0.0.1:50051, :9090 and :8000")
        time.sleep(0.5)


class Background:
    """A README command started as written, in its own process group."""

    def __init__(self, cmd, env):
        self.cmd = cmd
        self.log = open(f"/tmp/evadrive-readme-{os.getpid()}-{abs(hash(cmd))}.log", "w+")
        self.proc = subprocess.Popen(["bash", "-c", cmd], cwd=ROOT, env=env, stdout=self.log,
                                     stderr=subprocess.STDOUT, start_new_session=True)

    def logs(self):
        self.log.flush()
        return Path(self.log.name).read_text()[-3000:]

    def wait_serving(self, timeout=300):
        """SERVING on 127.0.0.1:50051 (the cached build starts in seconds; a stale one builds)."""
        end = time.time() + timeout
        with grpc.insecure_channel(GRPC) as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            while time.time() < end:
                assert self.proc.poll() is None, f"`{self.cmd}` exited {self.proc.returncode}:\n{self.logs()}"
                try:
                    if stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status == health_pb2.HealthCheckResponse.SERVING:
                        return
                except grpc.RpcError:
                    pass
                time.sleep(0.2)
        pytest.fail(f"`{self.cmd}` not SERVING on {GRPC} within {timeout} s:\n{self.logs()}")

    def stop(self):
        if self.proc.poll() is None:
            for sig, wait in [(signal.SIGTERM, 30), (signal.SIGKILL, 10)]:
                try:
                    os.killpg(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                try:
                    self.proc.wait(timeout=wait)
                    break
                except subprocess.TimeoutExpired:
                    continue
        # The server (cargo's child) is in the same group; make sure the group is gone.
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        self.log.close()


def run(cmd, env, timeout=240, source=None):
    """Runs one README command (`source`: the README text it stands for, when it is a script)."""
    for key, extra in SHORTEN.items():
        if key in cmd:
            cmd = f"{cmd} {extra}"
    t0 = time.time()
    r = subprocess.run(["bash", "-o", "pipefail", "-c", cmd], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=timeout, start_new_session=True)
    print(f"{time.time() - t0:6.1f} s  {cmd.splitlines()[0][:100]}")
    assert r.returncode == 0, f"README command failed (exit {r.returncode}):\n{cmd}\n--- stdout\n" \
                              f"{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"
    for key, want in OUTPUT.items():
        if key in (source or cmd):
            assert re.search(want, r.stdout, re.M), f"{cmd}\nprinted\n{r.stdout[-3000:]}\nnot matching {want!r}"
    return r


def all_blocks():
    """[(doc, heading, kind, text)]: every README's blocks, README.md's first (the server command
    and the test command) left out."""
    return [(doc, *b) for doc in DOCS for b in blocks(doc)[1 if doc == README else 0:]]


def classify():
    """{"default": [...], "background": [...], "excluded": [...]} of (heading, kind, text), over
    every README of DOCS in order."""
    found = {"default": [], "background": [], "excluded": []}
    unclassified = []
    for doc, heading, kind, text in all_blocks():
        b = (heading, kind, text)
        cmds = commands(text)
        first = cmds[0] if cmds else ""
        if any(k in first for k in EXCLUDED):
            found["excluded"].append(b)
        elif first.rstrip().endswith("&"):
            found["background"].append(b)
        elif kind == "python" or heading in DEFAULT_HEADINGS[doc]:
            found["default"].append(b)
        else:
            unclassified.append((doc.relative_to(ROOT), heading, text))
    assert not unclassified, "README blocks neither run nor excluded (classify them in tests/readme):\n" + \
        "\n".join(f"{d} [{h}] {t}" for d, h, t in unclassified)
    return found


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    venv = tmp_path_factory.mktemp("user-venv") / "venv"
    e = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, env=e, timeout=120)
    e["PATH"] = os.pathsep.join([str(venv / "bin"), str(ROOT / ".venv" / "bin"), e["PATH"]])
    e["VIRTUAL_ENV"] = str(venv)
    e["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return e


@pytest.fixture
def scene_file():
    """The file `--scene-file scene.json` reads, in the repository root for the command's run."""
    path = ROOT / "scene.json"
    assert not path.exists(), f"{path} exists; the README test writes its own"
    from safetensors.numpy import load_file
    import json
    t = load_file(str(ROOT / "models" / "scenes" / "demo.safetensors"))
    path.write_text(json.dumps({k: t[f"scene.0.{k}"].astype(float).tolist()
                                for k in ["ego_status", "history", "image_features"]}))
    yield path
    path.unlink()


def test_the_blocks_are_found_and_classified():
    found = classify()
    first_block = commands(blocks()[0][2])
    assert first_command() == "cargo run --release -p evadrive-server", first_command()
    assert all(any(k in c for k in NOT_RUN_LINES) for c in first_block[1:]), first_block
    assert len(found["default"]) >= 6 and len(found["background"]) >= 3, {k: len(v) for k, v in found.items()}
    for key in list(SHORTEN) + list(OUTPUT):
        assert any(key in t for *_, t in all_blocks()), f"{key!r} is no longer in the READMEs: update tests/readme"


def test_readme_commands_against_the_first_command(env, scene_file):
    """The first command as written, SERVING on 127.0.0.1:50051, then every block that runs
    against it, in README order."""
    wait_ports_free()
    server = Background(first_command(), env)
    try:
        server.wait_serving()
        t0 = time.time()
        for heading, kind, text in classify()["default"]:
            if kind == "python":
                script = Path(env["VIRTUAL_ENV"]).parent / "readme_block.py"
                script.write_text(text)
                run(f"{shlex.quote(str(ROOT / '.venv' / 'bin' / 'python'))} {shlex.quote(str(script))}", env,
                    source=text)
                continue
            for cmd in commands(text):
                run(cmd, env)
        print(f"default-server blocks: {time.time() - t0:.1f} s")
    finally:
        server.stop()


def test_readme_blocks_that_start_their_own_server(env):
    """Each block whose first command ends in `&`: that server as written, SERVING, then the rest."""
    for heading, kind, text in classify()["background"]:
        cmds = commands(text)
        wait_ports_free()
        if "--record /tmp/rec" in cmds[0]:
            # The README's own folder: an earlier run's files would be replayed too.
            subprocess.run(["rm", "-rf", "/tmp/rec"], check=True)
        server = Background(cmds[0].rstrip().rstrip("&").strip(), env)
        try:
            server.wait_serving()
            for cmd in cmds[1:]:
                run(cmd, env)
        finally:
            server.stop()
