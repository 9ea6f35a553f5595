"""evadrive-loadtest --mode paced against the real server: a short soak (1 s of priming at the
saturating rate, 40 s in 2 s windows of 10 vehicles x 10 Hz at K = 2, then a 2 s saturating
point) with every request answered, the per-window series (p50/p99, RSS, queue depth), the
drift statistics and the plot written.
It checks what a short run can check without flaking: zero errors, the exact paced rate, and
an RSS slope far below what a per-request leak would give; not "no drift" itself, which needs
the 30-minute soak of loadtest/REPORT.md."""
import csv
import json
import subprocess
import time
import xml.etree.ElementTree as ET

from harness.paths import LOADTEST
from harness import Server

VEHICLES, HZ, SOAK, WINDOW, WARM = 10, 10, 40, 2, 6
MIB = 1024 * 1024


def test_paced_soak_windows_drift_and_plot(tmp_path):
    s = Server()
    try:
        out = tmp_path / "soak"
        t0 = time.time()
        args = [LOADTEST, "--addr", s.addr, "--metrics-addr", f"127.0.0.1:{s.metrics_port}",
                "--mode", "paced", "--vehicles", VEHICLES, "--hz", HZ, "--ks", "2",
                "--soak-seconds", SOAK, "--window-seconds", WINDOW, "--drift-warmup-seconds", WARM,
                "--deadline", "5", "--warmup", "0.3", "--saturate-rate", "3000", "--saturate-seconds", "2",
                "--prime-seconds", "1",
                "--out", out]
        r = subprocess.run(list(map(str, args)), capture_output=True, text=True, timeout=85)
        took = time.time() - t0
        assert r.returncode == 0, r.stderr
        assert took < 85
        doc = json.loads((out / "soak.json").read_text())
    finally:
        s.stop()
    assert doc["mode"] == "paced" and doc["model"] == "tiny" and doc["k"] == 2
    assert doc["latency_from"] == "intended send time"
    assert len(doc["phases_s"]) == VEHICLES and all(0 <= p < 1 / HZ for p in doc["phases_s"])

    # Every request answered OK, at the paced rate exactly (a phase in one period gives each
    # vehicle HZ * SOAK ticks); within 5 % is what the issue asks.
    t = doc["totals"]
    target = VEHICLES * HZ
    assert t["sent"] == target * SOAK and t["ok"] == t["sent"], t
    assert not t["errors"] and t["late_answers"] == 0
    assert abs(t["achieved_rps"] / target - 1) <= 0.05
    lat = t["latency_ms_after_warmup"]
    assert 0 < lat["p50"] <= lat["p99"] <= lat["p99.9"] <= lat["max"] < 5000

    # The windows: p50/p99, RSS and queue depth in each.
    ws = doc["windows"]
    assert len(ws) == SOAK // WINDOW
    assert [w["warmup"] for w in ws] == [i < WARM // WINDOW for i in range(len(ws))]
    for w in ws:
        assert w["ok"] == w["sent"] == target * WINDOW and not w["errors"], w
        assert 0 < w["latency_ms"]["p50"] <= w["latency_ms"]["p99"] <= w["latency_ms"]["max"]
        srv = w["server"]
        assert srv["samples"] >= 5, w
        assert 1 < srv["rss_mib"] <= srv["rss_max_mib"] < 4096, w
        assert srv["queue_depth_mean"] is not None and 0 <= srv["queue_depth_mean"] <= srv["queue_depth_max"]
        assert srv["batch_size_mean"] >= 1 and 0 < srv["engine_busy_fraction"] < 1.5
        assert srv["open_fds"] > 0 and srv["threads"] > 0

    # The slopes, with intervals around them, and a bound that can fail: a leak of even 1 KiB
    # per request (100 req/s) would be ~350 MiB/h; after the warm-up RSS must stay well below.
    d = doc["drift"]
    assert set(d) == {"p50_ms", "p99_ms", "rss_mib"}
    for name, x in d.items():
        assert x["windows"] == len(ws) - WARM // WINDOW
        lo, hi = x["ci95_per_h"]
        assert lo <= x["slope_per_h"] <= hi, (name, x)
        assert x["ci95_t_per_h"][0] >= lo and x["ci95_block_bootstrap_per_h"][1] <= hi
        assert x["verdict"] in ("no drift", "drift up", "drift down") and x["threshold_per_h"] > 0
        assert x["theil_sen_slope_per_h"] is not None
    assert abs(d["rss_mib"]["slope_per_h"]) < 200, d["rss_mib"]
    measured = [w["server"]["rss_mib"] for w in ws if not w["warmup"]]
    assert max(measured) - min(measured) < 16, measured

    # Primed before the soak: one unmeasured second at the saturating rate, all of it answered
    # (OK or shed).
    prime = doc["prime"]
    # (3000 intended sends in 1 s; the nanosecond rounding of 1/3000 s may fit one more in.)
    assert abs(prime["sent"] - 3000) <= 1
    assert prime["ok"] + sum(prime["errors"].values()) == prime["sent"]
    assert prime["rss_mib_after"] > 1

    # The saturating point next to it: offered far above capacity, so it sheds or queues.
    c = doc["comparison"]
    sat = c["saturating"]
    assert sat["offered_rps"] == 3000 and 0 < c["capacity_rps"] < 3000
    assert sat["server"]["queue_depth_max"] > doc["totals"]["server_after_warmup"]["queue_depth_max"]
    assert c["utilisation"] < 1
    assert doc["saturating"]["sent"] > 0

    rows = list(csv.DictReader((out / "soak.csv").open()))
    assert len(rows) == len(ws)
    for col in ["p50_ms", "p99_ms", "rss_mib", "queue_depth_mean", "queue_depth_max", "achieved_rps"]:
        assert all(float(row[col]) >= 0 for row in rows), col
    svg = (out / "soak.svg").read_text()
    assert svg.startswith("<svg") and svg.rstrip().endswith("</svg>")
    for title in ["p50 latency", "p99 latency", "server RSS", "queue depth", "least-squares fit"]:
        assert title in svg, title
    assert svg.count("<polyline") >= 8
    texts = [t.text.strip() for t in ET.fromstring(svg).iter("{http://www.w3.org/2000/svg}text") if t.text]
    for label in ["p50 latency (ms, log scale)", "p99 latency (ms, log scale)", "p50 per window",
                  "RSS (window mean)", "minutes since the start"]:
        assert label in texts, (label, texts)
    assert "window 0 [0-2 s]" in r.stderr and "rss_mib: slope" in r.stderr


def test_paced_takes_one_k():
    s = Server()
    try:
        r = subprocess.run([str(LOADTEST), "--addr", s.addr, "--metrics-addr", f"127.0.0.1:{s.metrics_port}",
                            "--mode", "paced", "--ks", "1,2"], capture_output=True, text=True, timeout=60)
    finally:
        s.stop()
    assert r.returncode == 2 and "takes one K" in r.stderr
