"""Slow and idle clients on every listener (server/src/listen/) against the real binary, with
short limits (--header-timeout-s 1, --body-timeout-s 1, --idle-timeout-s 2): stalled headers, a
stalled body and an idle keep-alive connection are closed within their limits on gRPC, KServe
HTTP and the metrics port, and counted; at --max-connections a new connection is refused while
the open ones keep being served; a good caller is answered throughout."""
import socket
import struct
import threading
import time

import h2.config
import h2.connection
import h2.events
import pytest

from harness import Server
from harness.scenes import golden, request, scene_arrays

HEADER_S, BODY_S, IDLE_S = 1, 1, 2
LIMITS = ("--header-timeout-s", str(HEADER_S), "--body-timeout-s", str(BODY_S), "--idle-timeout-s", str(IDLE_S))
# Time allowed past a limit before the close must have been seen (a loaded 2-core runner).
SLACK = 1.5


def tiny_request(seed=0):
    return request(*scene_arrays(golden("tiny"), 0), seed=seed)


def connect(addr):
    host, port = addr.rsplit(":", 1)
    return socket.create_connection((host, int(port)), timeout=30)


def get(sock, path):
    """One HTTP/1.1 GET on a keep-alive connection -> (status line, body)."""
    sock.sendall(b"GET " + path + b" HTTP/1.1\r\nHost: x\r\n\r\n")
    got = b""
    while b"\r\n\r\n" not in got:
        chunk = sock.recv(65536)
        assert chunk, f"closed after {got[:200]!r}"
        got += chunk
    head, body = got.split(b"\r\n\r\n", 1)
    length = int([ln for ln in head.split(b"\r\n") if ln.lower().startswith(b"content-length:")][0].split(b":")[1])
    while len(body) < length:
        body += sock.recv(65536)
    return head.split(b"\r\n")[0], body


def metric_on(sock, name, **labels):
    """A metric read over an open keep-alive connection to the metrics port."""
    import re
    _, body = get(sock, b"/metrics")
    total = 0.0
    for line in body.decode().splitlines():
        m = re.match(r"^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{[^}]*\})? (\S+)$", line)
        if m and m.group(1) == name and all(dict(re.findall(r'(\w+)="([^"]*)"', m.group(2) or "")).get(k) == v
                                            for k, v in labels.items()):
            total += float(m.group(3))
    return total


def closed_after(sock, limit):
    """Seconds until the server closes `sock` (reading and dropping what it sends), at most
    `limit` + 10."""
    t0 = time.time()
    sock.settimeout(limit + 10)
    try:
        while sock.recv(65536):
            pass
    except (ConnectionResetError, socket.timeout):
        pass
    dt = time.time() - t0
    sock.close()
    return dt


class GoodCaller:
    """Plans every 50 ms on its own connection (gRPC) while a test runs; every call must succeed."""

    def __init__(self, server):
        self.server, self.ok, self.errors, self.stop = server, 0, [], threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self):
        while not self.stop.is_set():
            try:
                assert self.server.planner.Plan(tiny_request(self.ok), timeout=10).trajectory.poses
                self.ok += 1
            except Exception as e:  # noqa: BLE001 - reported by done()
                self.errors.append(repr(e))
            self.stop.wait(0.05)

    def done(self):
        self.stop.set()
        self.thread.join(30)
        assert not self.errors, self.errors[:3]
        assert self.ok > 0
        return self.ok


@pytest.fixture(scope="module")
def srv():
    s = Server(*LIMITS, http=True)
    yield s
    assert s.stop() == 0, s.logs()


def metrics_addr(s):
    return f"127.0.0.1:{s.metrics_port}"


@pytest.mark.parametrize("listener", ["http", "metrics"])
def test_http1_stalled_headers_are_closed_within_the_header_limit(srv, listener):
    good = GoodCaller(srv)
    addr = srv.http_addr if listener == "http" else metrics_addr(srv)
    before = srv.metric("evadrive_connection_timeouts_total", listener=listener, limit="header")
    silent, half = connect(addr), connect(addr)
    half.sendall(b"GET /v2/health/live HTTP/1.1\r\nHost: x\r\nUser-Agent: slow")   # never ends
    assert 0.5 * HEADER_S < closed_after(half, HEADER_S) < HEADER_S + SLACK
    assert closed_after(silent, HEADER_S) < HEADER_S + SLACK
    assert srv.metric("evadrive_connection_timeouts_total", listener=listener, limit="header") >= before + 2
    good.done()


def test_http1_stalled_chunked_body_is_answered_408_within_the_body_limit(srv):
    good = GoodCaller(srv)
    before = srv.metric("evadrive_connection_timeouts_total", listener="http", limit="body")
    s = connect(srv.http_addr)
    s.sendall(b"POST /v2/models/evadrive/infer HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
              b"Transfer-Encoding: chunked\r\n\r\n5\r\n{\"inp\r\n")     # then nothing
    t0 = time.time()
    s.settimeout(BODY_S + 10)
    head = s.recv(65536)
    assert head.startswith(b"HTTP/1.1 408"), head
    assert b"body-timeout-s" in head or b"body timed out" in head
    assert BODY_S * 0.5 < time.time() - t0 < BODY_S + SLACK
    assert closed_after(s, 5) < 5                                    # and the connection is closed
    assert srv.metric("evadrive_connection_timeouts_total", listener="http", limit="body") == before + 1
    good.done()


@pytest.mark.parametrize("listener", ["http", "metrics"])
def test_http1_idle_keepalive_is_closed_after_the_idle_limit_not_the_header_limit(srv, listener):
    addr = srv.http_addr if listener == "http" else metrics_addr(srv)
    path = b"/v2/health/live" if listener == "http" else b"/metrics"
    s = connect(addr)
    for _ in range(2):                                   # keep-alive: two requests on one connection
        status, _ = get(s, path)
        assert status == b"HTTP/1.1 200 OK", status
    before = srv.metric("evadrive_connection_timeouts_total", listener=listener, limit="idle")
    dt = closed_after(s, IDLE_S)
    assert IDLE_S - 0.3 < dt < IDLE_S + SLACK, dt        # idle 2 s, not header 1 s
    assert srv.metric("evadrive_connection_timeouts_total", listener=listener, limit="idle") == before + 1


def test_grpc_stalled_preface_is_closed_within_the_header_limit(srv):
    good = GoodCaller(srv)
    before = srv.metric("evadrive_connection_timeouts_total", listener="grpc", limit="header")
    silent, half = connect(srv.addr), connect(srv.addr)
    half.sendall(b"PRI * HTTP/2.0\r\n")                                # half the preface
    assert 0.5 * HEADER_S < closed_after(half, HEADER_S) < HEADER_S + SLACK
    assert closed_after(silent, HEADER_S) < HEADER_S + SLACK
    assert srv.metric("evadrive_connection_timeouts_total", listener="grpc", limit="header") >= before + 2
    good.done()


def h2_connection(addr):
    sock = connect(addr)
    conn = h2.connection.H2Connection(h2.config.H2Configuration(client_side=True, header_encoding="utf-8"))
    conn.initiate_connection()
    sock.sendall(conn.data_to_send())
    return sock, conn


def test_grpc_idle_connection_is_closed_after_the_idle_limit_and_clients_reconnect(srv):
    before = srv.metric("evadrive_connection_timeouts_total", listener="grpc", limit="idle")
    sock, conn = h2_connection(srv.addr)                  # preface and SETTINGS, then no call
    t0, ended = time.time(), False
    sock.settimeout(IDLE_S + 10)
    while not ended:
        try:
            data = sock.recv(65536)
        except ConnectionResetError:
            data = b""
        ended = not data
        if data:
            conn.receive_data(data)
            sock.sendall(conn.data_to_send())             # SETTINGS ack, PING answers: not a call
    dt = time.time() - t0
    sock.close()
    assert IDLE_S - 0.3 < dt < IDLE_S + SLACK, dt
    assert srv.metric("evadrive_connection_timeouts_total", listener="grpc", limit="idle") >= before + 1
    # A channel whose connection was closed while idle reconnects on its next call.
    assert srv.planner.Plan(tiny_request(1), timeout=30).trajectory.poses
    time.sleep(IDLE_S + 1)
    assert srv.planner.Plan(tiny_request(2), timeout=30).trajectory.poses


def test_grpc_call_in_flight_is_not_idle(srv):
    """A call longer than the idle limit (a PlanStream whose caller pauses) keeps its connection."""
    def scenes():
        yield request(*scene_arrays(golden("tiny"), 0), seed=3, request_id="a")
        time.sleep(IDLE_S + 1.5)
        yield request(*scene_arrays(golden("tiny"), 0), seed=4, request_id="b")

    got = [r.response.request_id for r in srv.planner.PlanStream(scenes(), timeout=30)]
    assert got == ["a", "b"]


def test_grpc_stalled_request_body_fails_within_the_body_limit(srv):
    good = GoodCaller(srv)
    before = srv.metric("evadrive_connection_timeouts_total", listener="grpc", limit="body")
    sock, conn = h2_connection(srv.addr)
    sid = conn.get_next_available_stream_id()
    conn.send_headers(sid, [(":method", "POST"), (":scheme", "http"), (":authority", srv.addr),
                            (":path", "/evadrive.v1.Planner/Plan"), ("content-type", "application/grpc"),
                            ("te", "trailers")])
    conn.send_data(sid, b"\x00" + struct.pack(">I", 1000) + b"\x0a\x05")   # 2 of 1000 bytes
    sock.sendall(conn.data_to_send())
    t0, got, reset = time.time(), {}, False
    sock.settimeout(BODY_S + 10)
    while "grpc-status" not in got and not reset:
        data = sock.recv(65536)
        assert data, "closed without a status"
        for ev in conn.receive_data(data):
            if isinstance(ev, (h2.events.ResponseReceived, h2.events.TrailersReceived)):
                got.update(dict(ev.headers))
            elif isinstance(ev, h2.events.StreamReset):
                reset = True
        sock.sendall(conn.data_to_send())
    dt = time.time() - t0
    sock.close()
    assert reset or got["grpc-status"] != "0", got
    assert BODY_S * 0.5 < dt < BODY_S + SLACK, dt
    assert srv.metric("evadrive_connection_timeouts_total", listener="grpc", limit="body") == before + 1
    good.done()


@pytest.mark.parametrize("listener", ["grpc", "http", "metrics"])
def test_at_the_connection_cap_new_connections_are_refused_and_open_ones_served(listener):
    """--max-connections 6: with 6 open (one a good caller's), a 7th is closed at once, counted
    and logged; the good caller keeps being answered; a closed slot is reusable."""
    cap = 6
    s = Server("--max-connections", str(cap), "--header-timeout-s", "60", http=True)
    try:
        addr = {"grpc": s.addr, "http": s.http_addr, "metrics": metrics_addr(s)}[listener]
        # Metrics are read on a keep-alive connection opened first (on the metrics port's cap
        # when that is the one under test: it is then the caller being served).
        scrape = connect(metrics_addr(s))
        if listener == "grpc":
            good = GoodCaller(s)                           # its channel: one connection
            time.sleep(0.3)
        elif listener == "http":
            keep = connect(addr)                           # an HTTP/1.1 keep-alive caller
        else:
            keep = scrape
        held = [connect(addr) for _ in range(cap - 1)]
        deadline = time.time() + 10
        while metric_on(scrape, "evadrive_open_connections", listener=listener) < cap and time.time() < deadline:
            time.sleep(0.05)
        assert metric_on(scrape, "evadrive_open_connections", listener=listener) == cap
        extra = connect(addr)
        assert closed_after(extra, 1) < 1.0                # refused: closed without a byte
        assert metric_on(scrape, "evadrive_refused_connections_total", listener=listener) == 1
        assert "connection cap reached" in s.logs()
        if listener == "grpc":
            time.sleep(0.5)
            assert good.done() > 0
        else:
            path = b"/v2/health/ready" if listener == "http" else b"/metrics"
            for _ in range(3):
                assert get(keep, path)[0] == b"HTTP/1.1 200 OK"
                time.sleep(0.1)
        held.pop().close()
        time.sleep(0.3)
        again = connect(addr)
        again.settimeout(0.5)
        if listener == "grpc":
            assert again.recv(9)                           # accepted: the server's SETTINGS frame
        else:
            with pytest.raises(socket.timeout):            # accepted: held open, waiting for a request
                again.recv(1)
        again.close()
        for h in held:
            h.close()
        scrape.close()
    finally:
        assert s.stop() == 0, s.logs()
