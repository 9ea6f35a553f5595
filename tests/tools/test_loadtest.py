"""evadrive-loadtest against the real server: bounded runs, open and closed loop, outputs."""
import csv
import json
import subprocess
import xml.etree.ElementTree as ET

from harness.paths import LOADTEST
from harness import Server

SVG = "{http://www.w3.org/2000/svg}"


def run(*args, check=True):
    r = subprocess.run([str(LOADTEST), *map(str, args)], capture_output=True, text=True, timeout=120)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def test_open_and_closed_loop_sweeps(tmp_path):
    s = Server()
    try:
        common = ["--addr", s.addr, "--metrics-addr", f"127.0.0.1:{s.metrics_port}", "--warmup", "0.2"]
        run(*common, "--mode", "open", "--arrivals", "poisson", "--rates", "40,80", "--ks", "1,2",
            "--duration", "1.5", "--max-requests", "50", "--out", tmp_path / "open")
        doc = json.loads((tmp_path / "open/results.json").read_text())
        assert doc["model"] == "tiny" and doc["latency_from"] == "intended send time"
        assert [(p["k"], p["load"]) for p in doc["points"]] == [(1, 40), (1, 80), (2, 40), (2, 80)]
        for p in doc["points"]:
            assert p["sent"] <= 50 and p["ok"] == p["sent"] and not p["errors"]
            lat = p["latency_ms"]
            assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["p99.9"] <= lat["max"]
            assert p["server"]["batches"] >= 1 and p["server"]["batch_size_mean"] >= 1
        rows = list(csv.DictReader((tmp_path / "open/results.csv").open()))
        assert len(rows) == 4 and "p99_9_ms" in rows[0]
        svg = (tmp_path / "open/plot.svg").read_text()
        assert svg.startswith("<svg")
        texts = [t.text.strip() for t in ET.fromstring(svg).iter(SVG + "text") if t.text]
        for label in ["latency vs K at offered rate (req/s) 40", "latency vs K at offered rate (req/s) 80",
                      "throughput vs offered rate (req/s)", "latency (ms, log scale)", "iterations K",
                      "answers/s", "p50", "p99", "K=1", "K=2", "all answered"]:
            assert label in texts, (label, texts)
        # --replot draws the same plot from results.json alone, and leaves the data as it was.
        before = {f: (tmp_path / "open" / f).read_bytes() for f in ["results.json", "results.csv"]}
        (tmp_path / "open/plot.svg").unlink()
        run("--replot", tmp_path / "open")
        assert (tmp_path / "open/plot.svg").read_text() == svg
        assert before == {f: (tmp_path / "open" / f).read_bytes() for f in before}
        run(*common, "--mode", "closed", "--concurrency", "1,4", "--ks", "4", "--duration", "1",
            "--max-requests", "40", "--out", tmp_path / "closed")
        doc = json.loads((tmp_path / "closed/results.json").read_text())
        assert [p["load"] for p in doc["points"]] == [1, 4]
        assert all(p["ok"] == p["sent"] <= 40 for p in doc["points"])
    finally:
        s.stop()


def test_only_loopback_unless_allowed():
    r = run("--addr", "192.0.2.1:50051", check=False)
    assert r.returncode == 2 and "not a loopback address" in r.stderr
