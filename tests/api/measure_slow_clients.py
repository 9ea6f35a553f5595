"""Measures a good caller's latency with N slow connections open vs. unloaded (issue 35).

    .venv/bin/python tests/api/measure_slow_clients.py [--slow 2000] [--calls 1000]

Starts target/release/evadrive-server (the embedded demo model) on loopback with
--max-connections above N and limits longer than the run (so the slow connections stay open),
then, alternating unloaded and loaded rounds: one gRPC caller plans `--calls` times in a row
(K = 2, one scene) and its p50/p99 are taken. Loaded: N connections held open without finishing
a request, split over the listeners: half on gRPC (half the HTTP/2 preface sent), a quarter on
KServe HTTP with half a request head, a quarter on KServe HTTP with a chunked body that stops.
The file-descriptor soft limit is raised to the hard one. Prints one JSON line per round and a
summary; not part of the test suite (tests/api/test_slow_clients.py is).
"""
import argparse
import json
import resource
import socket
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from harness import Server, planner_pb2  # noqa: E402
from harness.scenes import request  # noqa: E402


def demo_scene(srv):
    info = srv.planner.ModelInfo(planner_pb2.ModelInfoRequest(), timeout=10)
    rng = np.random.default_rng(0)
    ego = np.array([0, 1, 0, 0, 8.0, 0, 0, 0], np.float32)
    hist = np.array([[4.0 * (t + 1 - info.n_history), 0, 0] for t in range(info.n_history)], np.float32)
    img = np.maximum(rng.normal(size=(info.n_image_tokens, info.d_image)), 0).astype(np.float32)
    return ego, hist, img


def latencies(srv, scene, calls):
    out = []
    for i in range(calls):
        t0 = time.perf_counter()
        r = srv.planner.Plan(request(*scene, seed=i, k=2), timeout=30)
        out.append(time.perf_counter() - t0)
        assert r.trajectory.poses
    return np.array(out) * 1e3


def hold_slow(srv, n):
    socks = []
    host = "127.0.0.1"
    gport = srv.port
    hport = int(srv.http_addr.rsplit(":", 1)[1])
    for i in range(n):
        if i % 4 < 2:
            s = socket.create_connection((host, gport))
            s.sendall(b"PRI * HTTP/2.0\r\n")
        elif i % 4 == 2:
            s = socket.create_connection((host, hport))
            s.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\nUser-Agent: sl")
        else:
            s = socket.create_connection((host, hport))
            s.sendall(b"POST /v2/models/evadrive/infer HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n"
                      b"Content-Type: application/json\r\n\r\n3\r\n{\"i\r\n")
        socks.append(s)
    return socks


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--slow", type=int, default=2000)
    ap.add_argument("--calls", type=int, default=1000)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args()
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    assert hard > a.slow + 200, f"fd hard limit {hard} too low for {a.slow} connections"
    long = str(3600)
    srv = Server("--max-connections", str(a.slow + 100), "--header-timeout-s", long, "--body-timeout-s", long,
                 "--idle-timeout-s", long, model=None, http=True)
    try:
        scene = demo_scene(srv)
        latencies(srv, scene, 100)  # warm the caller's connection and the engine
        res = {"unloaded": [], "loaded": []}
        for rnd in range(a.rounds):
            for kind in ["unloaded", "loaded"]:
                socks = hold_slow(srv, a.slow) if kind == "loaded" else []
                if socks:
                    deadline = time.time() + 30
                    want = a.slow
                    while time.time() < deadline:
                        open_ = sum(srv.metric("evadrive_open_connections", listener=x) for x in ["grpc", "http"])
                        if open_ >= want:
                            break
                        time.sleep(0.1)
                    assert open_ >= want, f"only {open_} of {want} slow connections open"
                lat = latencies(srv, scene, a.calls)
                row = {"round": rnd, "kind": kind, "slow_open": len(socks), "calls": a.calls,
                       "p50_ms": round(float(np.percentile(lat, 50)), 3),
                       "p99_ms": round(float(np.percentile(lat, 99)), 3),
                       "max_ms": round(float(lat.max()), 3)}
                print(json.dumps(row), flush=True)
                res[kind].append(lat)
                for s in socks:
                    s.close()
                time.sleep(1)
        un, lo = np.concatenate(res["unloaded"]), np.concatenate(res["loaded"])
        cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")), "?")
        summary = {"cpu": cpu, "cores": len(__import__("os").sched_getaffinity(0)), "slow_connections": a.slow,
                   "unloaded_p50_ms": round(float(np.percentile(un, 50)), 3),
                   "unloaded_p99_ms": round(float(np.percentile(un, 99)), 3),
                   "loaded_p50_ms": round(float(np.percentile(lo, 50)), 3),
                   "loaded_p99_ms": round(float(np.percentile(lo, 99)), 3)}
        summary["p99_ratio"] = round(summary["loaded_p99_ms"] / summary["unloaded_p99_ms"], 3)
        summary["timeouts"] = {x: srv.metric("evadrive_connection_timeouts_total", listener=x) for x in ["grpc", "http"]}
        summary["refused"] = srv.metric("evadrive_refused_connections_total")
        print(json.dumps(summary), flush=True)
    finally:
        assert srv.stop() == 0, srv.logs()


if __name__ == "__main__":
    main()
