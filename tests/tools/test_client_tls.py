"""evadrive-client over TLS: every command against a server started with --tls-cert, trusting a
test CA with --tls-ca; clear failures for an unknown CA, a wrong --tls-domain and a plaintext
client; mutual TLS (--tls-client-ca on the server, --tls-cert/--tls-key on the client)."""
import json
import subprocess
import time
import urllib.request

import pytest

from harness import BINARY, Server
from harness import recording as rh


def _openssl(*args):
    subprocess.run(["openssl", *map(str, args)], check=True, capture_output=True)


EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def _ca(d, name):
    key, cert = d / f"{name}.key", d / f"{name}.pem"
    _openssl("req", "-x509", *EC, "-keyout", key, "-out", cert, "-days", "1", "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    return cert, key


def _leaf(d, name, ca, ext, serial):
    key, csr, cert, extfile = (d / f"{name}{s}" for s in (".key", ".csr", ".pem", ".ext"))
    _openssl("req", *EC, "-keyout", key, "-out", csr, "-subj", f"/CN={name}")
    extfile.write_text(ext)
    _openssl("x509", "-req", "-in", csr, "-CA", ca[0], "-CAkey", ca[1], "-set_serial", serial, "-out", cert,
             "-days", "1", "-extfile", extfile)
    return cert, key


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    ca, other = _ca(d, "test-ca"), _ca(d, "other-ca")
    return dict(
        ca=ca[0], other_ca=other[0],
        server=_leaf(d, "server", ca, "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\n", 2),
        client=_leaf(d, "client", ca, "extendedKeyUsage=clientAuth\n", 3),
        stranger=_leaf(d, "stranger", other, "extendedKeyUsage=clientAuth\n", 4),
    )


def _tls_server(pki, *flags):
    """A TLS server, ready (asked over the plaintext /readyz: its gRPC port speaks TLS only)."""
    s = Server("--tls-cert", pki["server"][0], "--tls-key", pki["server"][1], *flags, wait_ready=False)
    deadline = time.time() + 60
    while True:
        assert s.proc.poll() is None, s.logs()
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{s.metrics_port}/readyz", timeout=1) as r:
                if r.status == 200:
                    return s
        except OSError:
            pass
        assert time.time() < deadline, s.logs()
        time.sleep(0.05)


@pytest.fixture(scope="module")
def tls_server(pki, tmp_path_factory):
    d = tmp_path_factory.mktemp("tls-rec")
    s = _tls_server(pki, "--record", d)
    yield s, d
    s.stop()


def test_every_command_over_tls(tls_server, pki):
    s, d = tls_server
    port = s.addr.rsplit(":", 1)[1]
    ca = ["--tls-ca", pki["ca"]]
    # https:// with the address's IP (the certificate names it), and a plain host:port, which
    # any --tls-* option turns into TLS, verified as localhost.
    for addr in [f"https://{s.addr}", s.addr]:
        assert rh.client("--addr", addr, *ca, "health").stdout.strip() == "server: SERVING"
    tls = ["--addr", f"127.0.0.1:{port}", *ca, "--tls-domain", "localhost"]
    assert json.loads(rh.client(*tls, "info", "--json").stdout)["name"] == "tiny"
    plans = [json.loads(rh.client(*tls, "plan", "--index", i, "-k", 2, "--seed", i, "--json").stdout)
             for i in range(3)]
    assert all(len(p["trajectory"]) == 6 for p in plans)
    time.sleep(1.5)  # the writer flushes within a second
    r = rh.client(*tls, "replay", d, "--limit", 3)
    assert "3 match, 0 differ, 0 failed" in r.stdout, r.stdout


def test_unknown_ca_wrong_name_and_plaintext_fail_clearly(tls_server, pki):
    s, _ = tls_server
    # No --tls-ca: the system's roots do not hold the test CA.
    r = rh.client("--addr", f"https://{s.addr}", "info", check=False)
    assert r.returncode == 2 and "cannot reach the server" in r.stderr and "UnknownIssuer" in r.stderr, r.stderr
    assert "--tls-ca" in r.stderr
    r = rh.client("--addr", s.addr, "--tls-ca", pki["other_ca"], "info", check=False)
    assert r.returncode == 2 and "UnknownIssuer" in r.stderr, r.stderr
    r = rh.client("--addr", s.addr, "--tls-ca", pki["ca"], "--tls-domain", "evil.example", "info", check=False)
    assert r.returncode == 2 and 'not valid for name "evil.example"' in r.stderr, r.stderr
    r = rh.client("--addr", s.addr, "info", check=False)                     # plaintext
    assert r.returncode == 2 and "https://" in r.stderr, r.stderr
    r = rh.client("--addr", f"http://{s.addr}", "--tls-ca", pki["ca"], "info", check=False)
    assert r.returncode == 2 and "use https://" in r.stderr, r.stderr
    r = rh.client("--addr", s.addr, "--tls-ca", pki["server"][1], "info", check=False)  # a key, not a CA
    assert r.returncode == 2 and "holds no PEM certificate" in r.stderr, r.stderr
    r = rh.client("--addr", s.addr, "--tls-cert", pki["client"][0], "info", check=False)
    assert r.returncode == 2 and "--tls-key" in r.stderr, r.stderr


def test_mutual_tls(pki):
    s = _tls_server(pki, "--tls-client-ca", pki["ca"])
    try:
        base = ["--addr", s.addr, "--tls-ca", pki["ca"]]
        ok = rh.client(*base, "--tls-cert", pki["client"][0], "--tls-key", pki["client"][1], "plan", "-k", 1)
        assert "final: candidate #" in ok.stdout
        # Without a certificate, or with one from another CA: refused in the handshake.
        for who in [[], ["--tls-cert", pki["stranger"][0], "--tls-key", pki["stranger"][1]]]:
            r = rh.client(*base, *who, "plan", "-k", 1, check=False)
            assert r.returncode == 2 and "final: candidate" not in r.stdout, (who, r.stdout, r.stderr)
            assert "--tls-cert and --tls-key" in r.stderr, (who, r.stderr)
    finally:
        assert s.stop() == 0, s.logs()
    # The HTTP front end does not check client certificates: the two cannot be combined.
    r = subprocess.run([str(BINARY), "--tls-cert", pki["server"][0],
                        "--tls-key", pki["server"][1], "--tls-client-ca", pki["ca"],
                        "--http-addr", "127.0.0.1:0"], capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "--http-addr" in r.stderr, r.stderr
