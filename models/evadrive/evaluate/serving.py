"""The server side of the evaluation (evadrive/evaluate/run.py, evadrive/evaluate/precision.py): the release server binary
on loopback (or a running one), and the plans and latencies asked of it over gRPC.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]


def server_binary() -> Path:
    """target/release/evadrive-server, or $EVADRIVE_SERVER_BIN (as the tests' harness); exits
    with what to build when it is missing."""
    binary = Path(os.environ.get("EVADRIVE_SERVER_BIN", ROOT / "target" / "release" / "evadrive-server"))
    if not binary.exists():
        sys.exit(f"{binary} is missing: run `cargo build --release -p evadrive-server` first")
    return binary


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """The release server binary on loopback, until close()."""

    def __init__(self, model: Path, log: Path):
        """`model` None: the binary's embedded default model. The binary is
        target/release/evadrive-server, or $EVADRIVE_SERVER_BIN (as the tests' harness)."""
        binary = server_binary()
        self.addr = f"127.0.0.1:{_free_port()}"
        self.log = open(log, "w")
        self.proc = subprocess.Popen(
            [str(binary), *(["--model", str(model)] if model is not None else []), "--addr", self.addr,
             "--metrics-addr", f"127.0.0.1:{_free_port()}"],
            stdout=self.log, stderr=subprocess.STDOUT)

    def wait_serving(self, timeout: float = 120.0):
        import grpc
        from grpc_health.v1 import health_pb2, health_pb2_grpc
        ch = grpc.insecure_channel(self.addr)
        stub = health_pb2_grpc.HealthStub(ch)
        end = time.time() + timeout
        while time.time() < end:
            if self.proc.poll() is not None:
                sys.exit(f"the server exited ({self.proc.returncode}); see {self.log.name}")
            try:
                if stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1).status == 1:
                    ch.close()
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.2)
        sys.exit(f"the server did not become SERVING in {timeout} s; see {self.log.name}")

    def close(self):
        self.proc.terminate()
        self.proc.wait(timeout=30)
        self.log.close()


class serving:
    """`with serving(model, addr) as a`: a running server's address, or the release binary on
    loopback for `model` while the block runs."""

    def __init__(self, model: Path, addr):
        self.model, self.addr, self.server = model, addr, None

    def __enter__(self):
        if self.addr:
            return self.addr
        self.server = Server(self.model, Path(tempfile.gettempdir()) / f"evadrive-evaluate-{self.model.name}.log")
        self.server.wait_serving()
        return self.server.addr

    def __exit__(self, *exc):
        if self.server is not None:
            self.server.close()


CUSTOM = "custom"     # halfway between conservative and aggressive (README §17)


def custom_weights() -> list:
    from evadrive.contract.config import PRESETS as W
    return [(a + b) / 2 for a, b in zip(W["conservative"], W["aggressive"])]


def plan_all(addr: str, items, jobs, workers: int):
    """{job: Plan} for jobs (i, seed, preference, K); the preference is a preset name or CUSTOM."""
    from evadrive_client import Planner

    from evadrive.world.features import for_model
    planner = Planner(addr, timeout=120.0)
    d_image = planner.info().d_image          # a coarse model reads the fine features' first 32

    def call(job):
        i, seed, pref, k = job
        f = items[i][1]
        kw = {"weights": custom_weights()} if pref == CUSTOM else {"preset": pref}
        return job, planner.plan(f["ego_status"], f["history"], for_model(f["image_features"], d_image),
                                 iterations=k, seed=seed, candidates=True, **kw)

    t0 = time.time()
    with ThreadPoolExecutor(workers) as pool:
        plans = dict(pool.map(call, jobs))
    return plans, time.time() - t0, planner.info()


def latency(addr: str, items, ks, n: int) -> dict:
    """Per-scene latency against K: n sequential single-scene calls per K (batch size 1), ms."""
    from evadrive_client import Planner

    from evadrive.world.features import for_model
    planner = Planner(addr, timeout=120.0)
    d_image = planner.info().d_image
    out = {}
    for k in ks:
        ms = []
        for i in range(n):
            f = items[i % len(items)][1]
            t0 = time.perf_counter()
            planner.plan(f["ego_status"], f["history"], for_model(f["image_features"], d_image), preset="balanced",
                         iterations=k, seed=i)
            ms.append(1e3 * (time.perf_counter() - t0))
        out[k] = {"p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
                  "mean_ms": float(np.mean(ms))}
    return out
