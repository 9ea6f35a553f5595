"""The README's "From any language" lines for KServe over HTTP, gRPC and the Python client, run
as written (only the address swapped) against the embedded demo model."""
import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np

from harness import ROOT, Server
from harness.kserve_http import grpc_answer, same


def readme_section():
    text = (ROOT / "README.md").read_text()
    m = re.search(r"^## From any language\n(.*?)(?=^## )", text, re.S | re.M)
    assert m, "README.md has no '## From any language' section"
    return m.group(1)


def readme_blocks():
    """The section's indented shell blocks, each a list of lines."""
    blocks, cur = [], None
    for line in readme_section().splitlines():
        if line.startswith("    "):
            cur = cur if cur is not None else []
            cur.append(line[4:])
        elif line.strip() and cur is not None:
            blocks.append(cur)
            cur = None
    return blocks + ([cur] if cur else [])


def test_the_readme_curl_lines_work_as_written():
    """The README's shell lines, run by bash as written, against the embedded demo model (what
    the README's server serves), with only the address swapped; the answer is the gRPC one."""
    (block,) = [b for b in readme_blocks() if any(l.startswith("curl ") for l in b)]
    script = "\n".join(l for l in block if not l.startswith("cargo "))
    assert "curl" in script and "/infer" in script, script
    s = Server(model=None, http=True)
    try:
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", script.replace("127.0.0.1:8000", s.http_addr)],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        docs, text, at = [], out.stdout, 0
        while text[at:].strip():                         # curl's answers follow one another
            doc, at = json.JSONDecoder().raw_decode(text, at + len(text[at:]) - len(text[at:].lstrip()))
            docs.append(doc)
        meta, answer = docs[0], docs[-1]
        assert meta["name"] == "evadrive" and meta["inputs"][0]["name"] == "ego_status"
        # The same request over gRPC.
        sent = json.loads(re.search(r"<<EOF\n(.*?)\nEOF", script, re.S).group(1)
                          .replace("$(printf '0,%.0s' {1..25599})0", ",".join(["0"] * 25600)))
        tensors = [(i["name"], np.array(i["data"], {"FP32": np.float32, "INT32": np.int32}[i["datatype"]])
                    .reshape(i["shape"]), i["datatype"]) for i in sent["inputs"]]
        want = grpc_answer(s, tensors)
        got = {o["name"]: np.array(o["data"], np.float32).reshape(o["shape"]) for o in answer["outputs"]}
        assert set(got) == {o["name"] for o in sent["outputs"]}
        for n, a in got.items():
            assert same(a, want[n]), n
    finally:
        assert s.stop() == 0, s.logs()


def test_the_readme_python_and_grpcurl_lines_work_as_written():
    """The section's Python line (the client package, installed editable in .venv; the fresh
    `pip install` is tested in tests/tools/test_python_package.py) and grpcurl line, run as
    written with only the address swapped, against the embedded demo model."""
    import sys
    (block,) = [b for b in readme_blocks() if any(l.startswith("grpcurl ") for l in b)]
    assert block[0] == "pip install ./client/python"
    s = Server(model=None)
    try:
        venv = Path(sys.executable).parent
        script = "\n".join(block[1:]).replace("127.0.0.1:50051", s.addr)
        env = {**os.environ, "PATH": f"{venv}:{os.environ['PATH']}"}
        out = subprocess.run(["bash", "-euo", "pipefail", "-c", script], capture_output=True, text=True,
                             timeout=60, env=env)
        assert out.returncode == 0, out.stderr
        traj_text, info_text = out.stdout.split("{", 1)
        traj = np.array([float(x) for x in re.findall(r"-?\d+\.\d*(?:e[-+]?\d+)?", traj_text)])
        info = json.loads("{" + info_text)
        assert info["name"] == "demo" and info["modelVersion"].startswith("sha256-")
        assert traj.size == 3 * info["nPoses"] and np.isfinite(traj).all() and np.abs(traj).max() > 0.1
    finally:
        assert s.stop() == 0, s.logs()
