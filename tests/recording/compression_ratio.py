"""Measures --record-compression on the demo and paper scene sets, through the real server:
bytes on disk of each setting over the uncompressed recording of the same requests, the
recorder thread's CPU time per uncompressed MiB, and (re-writing the uncompressed recording
with PyPI's mcap writer) how the ratio moves with the chunk size.

    cd tests && ../.venv/bin/python -m recording.compression_ratio [--paper-requests 60]

Every request carries a different scene (the same features twice in one chunk would compress
away and flatter the ratio): demo, the 100 held-out scenes of models/scenes/demo.safetensors;
paper, the 3 golden scenes of models/golden/paper.safetensors and then scenes drawn as those
were (ReLU of N(0, 1) features, the golden ego status and history).
"""
import argparse
import io
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import ROOT, Server, planner_pb2 as pb
from harness.scenes import demo_scenes, golden, request, scene_arrays

PRESETS = [pb.PRESET_BALANCED, pb.PRESET_AGGRESSIVE, pb.PRESET_CONSERVATIVE, pb.PRESET_COMFORT]


def demo_requests():
    g = demo_scenes()
    n = sum(k.endswith(".ego_status") for k in g)
    return None, [request(*scene_arrays(g, s), preset=PRESETS[s % 4], seed=s, request_id=f"demo-{s}")
                  for s in range(n)]


def paper_requests(n):
    g = golden("paper")
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        ego, hist, img = scene_arrays(g, i % 3)
        if i >= 3:
            img = np.maximum(rng.normal(0, 1, img.shape), 0).astype(np.float32)
        out.append(request(ego, hist, img, preset=PRESETS[i % 4], seed=i, request_id=f"paper-{i}"))
    return ROOT / "models" / "paper", out


def writer_cpu_s(pid):
    """User + system CPU seconds of the server's recording thread (`evadrive-record`)."""
    tick = os.sysconf("SC_CLK_TCK")
    for t in Path(f"/proc/{pid}/task").iterdir():
        if (t / "comm").read_text().strip() == "evadrive-record":
            f = (t / "stat").read_text().rsplit(")", 1)[1].split()
            return (int(f[11]) + int(f[12])) / tick
    raise RuntimeError("no evadrive-record thread")


def record(model, reqs, compression, d):
    # model None: the embedded demo model.
    s = Server("--record", d, "--record-compression", compression, model=model)
    try:
        for r in reqs:
            s.planner.Plan(r, timeout=120)
        # The writer drains its queue within a second once the calls are answered.
        deadline = time.time() + 30
        while s.metric("evadrive_recorded_total") < len(reqs) and time.time() < deadline:
            time.sleep(0.1)
        cpu = writer_cpu_s(s.proc.pid)
    finally:
        assert s.stop() == 0, s.logs()
    files = sorted(Path(d).glob("*.mcap"))
    return sum(f.stat().st_size for f in files), cpu, files


def check_readable(files, n, compression):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    want = {"zstd": "zstd", "lz4": "lz4", "none": ""}[compression]
    count = 0
    for f in files:
        with open(f, "rb") as fh:
            r = make_reader(fh, decoder_factories=[DecoderFactory()])
            assert {c.compression for c in r.get_summary().chunk_indexes} == {want}
            count += sum(1 for _, ch, _, _ in r.iter_decoded_messages() if ch.topic == "/evadrive/request")
    assert count == n, (count, n)


def rewrite(files, compression, chunk_size):
    """Bytes of the same messages re-written by PyPI's mcap writer."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    out = io.BytesIO()
    w = Writer(out, chunk_size=chunk_size, compression=CompressionType[compression.upper()])
    w.start()
    ids = {}
    for f in files:
        with open(f, "rb") as fh:
            r = make_reader(fh)
            for sch, ch, m in r.iter_messages():
                if ch.topic not in ids:
                    sid = w.register_schema(sch.name, sch.encoding, sch.data)
                    ids[ch.topic] = w.register_channel(ch.topic, ch.message_encoding, sid)
                w.add_message(ids[ch.topic], m.log_time, m.data, m.publish_time, m.sequence)
    w.finish()
    return out.tell()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--paper-requests", type=int, default=60)
    a = ap.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, {platform.processor() or platform.node()}")
    rows, sweeps = [], []
    for name, (model, reqs) in [("demo", demo_requests()), ("paper", paper_requests(a.paper_requests))]:
        sizes = {}
        for c in ["none", "zstd", "lz4"]:
            with tempfile.TemporaryDirectory() as d:
                size, cpu, files = record(model, reqs, c, d)
                check_readable(files, len(reqs), c)
                sizes[c] = size
                rows.append((name, len(reqs), c, size, size / sizes["none"], cpu))
                if c == "none":
                    for cs in [1 << 18, 1 << 20, 4 << 20, 16 << 20]:
                        sweeps.append((name, cs, rewrite(files, "zstd", cs) / size,
                                       rewrite(files, "lz4", cs) / size))
    raw = {n: s for n, _, c, s, _, _ in rows if c == "none"}
    print("\n| scenes | requests | --record-compression | bytes on disk | on disk / uncompressed "
          "| recorder CPU s | recorder CPU ms per uncompressed MiB |")
    print("|---|---|---|---|---|---|---|")
    for n, k, c, s, ratio, cpu in rows:
        print(f"| {n} | {k} | {c} | {s} | {ratio:.3f} | {cpu:.2f} | {1e3 * cpu / (raw[n] / 2**20):.1f} |")
    print("\nchunk size (PyPI mcap writer re-writing the uncompressed recording; on disk / uncompressed)")
    print("| scenes | chunk | zstd | lz4 |\n|---|---|---|---|")
    for n, cs, z, l in sweeps:
        print(f"| {n} | {cs >> 10} KiB | {z:.3f} | {l:.3f} |")


if __name__ == "__main__":
    main()
