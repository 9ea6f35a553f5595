"""The real evadrive-server binary on loopback, and gRPC stubs generated from proto/."""
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from .paths import BINARY, ROOT


def _generate_stubs():
    """Compiles proto/ with grpcio-tools at test time, so the stubs are the repo's."""
    from grpc_tools import protoc

    out = Path(tempfile.mkdtemp(prefix="evadrive-stubs-"))
    # Only the native API: tritonclient brings its own `inference` descriptors, and one
    # process cannot hold both.
    protos = ["evadrive/v1/planner.proto"]
    include = Path(protoc.__file__).parent / "_proto"
    rc = protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"-I{include}", f"--python_out={out}",
                      f"--grpc_python_out={out}", *protos])
    assert rc == 0, "protoc failed"
    for d in ["evadrive", "evadrive/v1"]:
        (out / d / "__init__.py").touch()
    sys.path.insert(0, str(out))


_generate_stubs()
from evadrive.v1 import planner_pb2, planner_pb2_grpc  # noqa: E402


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self, *flags, model=ROOT / "models" / "tiny", wait_ready=True, env=None, http=False):
        self.port, self.metrics_port = free_port(), free_port()
        self.addr = f"127.0.0.1:{self.port}"
        args = [str(BINARY), "--addr", self.addr, "--metrics-addr", f"127.0.0.1:{self.metrics_port}"]
        # KServe v2 HTTP/JSON (--http-addr) on its own free port: self.http_addr.
        self.http_addr = f"127.0.0.1:{free_port()}" if http else None
        if http:
            args += ["--http-addr", self.http_addr]
        if model is not None:
            args += ["--model", str(model)]
        self.log = tempfile.NamedTemporaryFile(prefix="evadrive-server-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(args + list(flags), stdout=self.log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "RUST_LOG": "info", **(env or {})})
        self.channel = grpc.insecure_channel(self.addr, options=[
            ("grpc.max_send_message_length", 256 << 20), ("grpc.max_receive_message_length", 256 << 20)])
        self.planner = planner_pb2_grpc.PlannerStub(self.channel)
        self.health = health_pb2_grpc.HealthStub(self.channel)
        if wait_ready:
            self.wait_ready()

    @staticmethod
    def paper_model():
        return ROOT / "models" / "paper"

    def wait_ready(self, timeout=60):
        end = time.time() + timeout
        while time.time() < end:
            assert self.proc.poll() is None, f"server exited: {self.logs()}"
            try:
                st = self.health.Check(health_pb2.HealthCheckRequest(service=""), timeout=1).status
                if st == health_pb2.HealthCheckResponse.SERVING:
                    return
            except grpc.RpcError:
                pass
            time.sleep(0.05)
        raise TimeoutError(f"server not ready: {self.logs()}")

    def metrics(self):
        import urllib.request
        with urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5) as r:
            return r.read().decode()

    def metric(self, name, **labels):
        """Sum of the samples called `name` whose labels include `labels`."""
        total = 0.0
        for line in self.metrics().splitlines():
            m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})? (\S+)$", line)
            if not m or m.group(1) != name:
                continue
            got = dict(re.findall(r'(\w+)="([^"]*)"', m.group(2) or ""))
            if all(got.get(k) == v for k, v in labels.items()):
                total += float(m.group(3))
        return total

    def logs(self):
        self.log.flush()
        return Path(self.log.name).read_text()[-4000:]

    def stop(self, sig=signal.SIGTERM, timeout=60):
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=timeout)
        self.channel.close()
        return self.proc.returncode


