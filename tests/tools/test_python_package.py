"""The Python client as a package (client/python): `pip install ./client/python` into a fresh venv
plans against the real server from outside the checkout, with Planner and AsyncPlanner agreeing;
the wheel and the sdist carry stubs generated at build time and py.typed; the versions and the
presets are the repository's and the server's."""
import hashlib
import importlib.util
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from harness.paths import ROOT
from harness import Server
from harness.scenes import golden, scene_arrays

import evadrive_client
from evadrive_client import API_VERSION, PRESETS, SERVICE, Planner, __version__
from evadrive_client import _codegen

PKG = ROOT / "client" / "python"
PROTO = ROOT / "proto" / "evadrive" / "v1" / "planner.proto"

# Run by the fresh venv's python, from a folder outside the checkout: plans scene 1 of the tiny
# golden set with both flavours and prints what the test compares.
SCRIPT = r'''
import asyncio, importlib.metadata as md, importlib.resources, json, sys, typing
import numpy as np
import evadrive_client as ec
from evadrive_client import AsyncPlanner, Planner
addr, scene = sys.argv[1], np.load(sys.argv[2])
ego, hist, img = scene["ego"], scene["hist"], scene["img"]
kw = dict(preset="aggressive", iterations=3, seed=5, candidates=True)
try:
    import grpc_tools  # noqa: F401
    has_tools = True
except ImportError:
    has_tools = False
for f in [Planner.plan, AsyncPlanner.plan, Planner.plan_many, AsyncPlanner.plan_stream, ec.Plan, ec.Round]:
    typing.get_type_hints(f)

def answer(plan):
    return {"trajectory": plan.trajectory.tobytes().hex(), "dtype": str(plan.trajectory.dtype),
            "shape": list(plan.trajectory.shape), "final_index": plan.final_index,
            "final_rewards": plan.final_rewards.tobytes().hex(), "rewards_dtype": str(plan.final_rewards.dtype),
            "fronts": [r.front.tolist() for r in plan.rounds],
            "candidates": plan.rounds[0].candidates.tobytes().hex() if plan.rounds[0].candidates is not None else ""}

with Planner(addr) as p:
    sync = {"plan": answer(p.plan(ego, hist, img, **kw)),
            "many": [answer(x) for x in p.plan_many([(ego, hist, img)] * 3, **kw)],
            "health": p.health(), "service_health": p.health(ec.SERVICE), "presets": p.info().presets}

async def run():
    async with AsyncPlanner(addr) as p:
        one, many = await asyncio.gather(p.plan(ego, hist, img, **kw), p.plan_many([(ego, hist, img)] * 3, **kw))
        return {"plan": answer(one), "many": [answer(x) for x in many], "health": await p.health(),
                "service_health": await p.health(ec.SERVICE), "presets": (await p.info()).presets}

import evadrive_client._gen as gen
print(json.dumps({
    "file": ec.__file__, "pb_file": ec.pb.__file__, "has_grpc_tools": has_tools,
    "version": ec.__version__, "dist_version": md.version("evadrive-client"), "api_version": ec.API_VERSION,
    "service": ec.SERVICE, "requires": md.requires("evadrive-client"),
    "py_typed": importlib.resources.files("evadrive_client").joinpath("py.typed").is_file(),
    "py_typed_recorded": any(str(f).endswith("evadrive_client/py.typed") for f in md.files("evadrive-client")),
    "proto_sha256": gen.PROTO_SHA256, "grpcio_tools": gen.GRPCIO_TOOLS_VERSION, "gencode": gen.PROTOBUF_GENCODE_VERSION,
    "sync": sync, "async": asyncio.run(run())}))
'''


def _clean_env():
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PIP_DISABLE_PIP_VERSION_CHECK"] = "1"
    return env


def cargo_version():
    m = re.search(r'^\[workspace\.package\][^\[]*?^version\s*=\s*"([^"]+)"', (ROOT / "Cargo.toml").read_text(), re.M | re.S)
    assert m, "no [workspace.package] version in Cargo.toml"
    return m.group(1)


def proto_package():
    return re.search(r"^package\s+([\w.]+)\s*;", PROTO.read_text(), re.M).group(1)


@pytest.fixture(scope="module")
def srv():
    s = Server()
    yield s
    s.stop()


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    """A fresh venv with `pip install <repo>/client/python` (not editable; pip's default isolated
    build, as a user runs it): its python and how long the venv and the install took."""
    d = tmp_path_factory.mktemp("fresh-venv")
    t0 = time.time()
    subprocess.run([sys.executable, "-m", "venv", str(d / "venv")], check=True, env=_clean_env(), timeout=120)
    py = d / "venv" / "bin" / "python"
    t1 = time.time()
    r = subprocess.run([str(py), "-m", "pip", "install", "-q", str(PKG)], capture_output=True, text=True,
                       env=_clean_env(), cwd=d, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    print(f"fresh venv {t1 - t0:.1f} s, pip install ./client/python {time.time() - t1:.1f} s")
    return py


def test_pip_install_into_a_fresh_venv_plans_sync_and_async_alike(srv, installed, tmp_path):
    ego, hist, img = scene_arrays(golden("tiny"), 1)
    np.savez(tmp_path / "scene.npz", ego=ego, hist=hist, img=img)
    (tmp_path / "plan.py").write_text(SCRIPT)
    # -I: no PYTHONPATH, user site or script folder; cwd outside the checkout.
    r = subprocess.run([str(installed), "-I", str(tmp_path / "plan.py"), srv.addr, str(tmp_path / "scene.npz")],
                       capture_output=True, text=True, env=_clean_env(), cwd=tmp_path, timeout=120)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    site = installed.parent.parent / "lib"
    assert Path(out["file"]).is_relative_to(site) and Path(out["pb_file"]).is_relative_to(site), out["file"]
    # Stubs built at build time: the installed package has them and no compiler to make them.
    assert not out["has_grpc_tools"]
    assert out["proto_sha256"] == _codegen.proto_sha256(ROOT / "proto")
    assert out["py_typed"] and out["py_typed_recorded"]

    sync, aio = out["sync"], out["async"]
    assert sync == aio, "Planner and AsyncPlanner disagree"
    assert sync["plan"]["dtype"] == "float32" and sync["plan"]["shape"] == [6, 3]
    assert sync["plan"]["rewards_dtype"] == "float32"
    assert all(m == sync["plan"] for m in sync["many"])     # a scene's answer never depends on its batch
    assert sync["health"] == sync["service_health"] == "SERVING"
    # ... and the checkout's client gives the same answer.
    with Planner(srv.addr) as p:
        here = p.plan(ego, hist, img, preset="aggressive", iterations=3, seed=5, candidates=True)
    assert bytes.fromhex(sync["plan"]["trajectory"]) == here.trajectory.tobytes()
    assert sync["plan"]["final_index"] == here.final_index

    # Versions: the distribution's is Cargo.toml's, the API's the proto package's.
    assert out["version"] == out["dist_version"] == __version__ == cargo_version()
    assert out["api_version"] == API_VERSION == proto_package() == "evadrive.v1"
    assert out["service"] == SERVICE == f"{proto_package()}.Planner"
    # The runtime floors are those of the grpcio-tools that generated the stubs.
    req = {re.split(r"[<>=!~ ;\[]", x, maxsplit=1)[0]: x for x in out["requires"]}
    assert req["grpcio"] == f"grpcio>={out['grpcio_tools']}" and "grpcio-tools" not in req
    assert req["protobuf"] == f"protobuf>={out['gencode']}"
    assert {"numpy", "grpcio-health-checking"} <= set(req)


def test_wheel_and_sdist_carry_generated_stubs(tmp_path):
    """`pip wheel ./client/python`, and an sdist of it built into a wheel away from the checkout
    (the sdist carries the .proto): both wheels hold the stubs of proto/, py.typed and the .proto."""
    env = _clean_env()
    # The isolated build is exercised by the fresh-venv install; here .venv's setuptools and
    # grpcio-tools build (no index needed).
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        str(PKG), "-w", str(tmp_path / "w1")], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-c", f"from setuptools import build_meta as b; print(b.build_sdist({str(tmp_path / 'sd')!r}))"],
                       capture_output=True, text=True, env=env, cwd=PKG, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    sdist = tmp_path / "sd" / r.stdout.split()[-1]
    with tarfile.open(sdist) as t:
        names = t.getnames()
        root = names[0].split("/")[0]
        assert f"{root}/evadrive_client/proto/evadrive/v1/planner.proto" in names
        assert f"{root}/evadrive_client/py.typed" in names
        assert not any("/_gen/" in n for n in names), "the sdist ships sources, not generated code"
        t.extractall(tmp_path / "unpacked")
    assert (tmp_path / "unpacked" / root / "evadrive_client/proto/evadrive/v1/planner.proto").read_bytes() == PROTO.read_bytes()
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                        str(sdist), "-w", str(tmp_path / "w2")], capture_output=True, text=True, env=env,
                       cwd=tmp_path, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    want = _codegen.proto_sha256(ROOT / "proto")
    for wheel in [*(tmp_path / "w1").glob("*.whl"), *(tmp_path / "w2").glob("*.whl")]:
        assert wheel.name == f"evadrive_client-{__version__}-py3-none-any.whl"
        with zipfile.ZipFile(wheel) as z:
            names = set(z.namelist())
            for f in ["py.typed", "_gen/__init__.py", "_gen/planner_pb2.py", "_gen/planner_pb2.pyi",
                      "_gen/planner_pb2_grpc.py", "proto/evadrive/v1/planner.proto"]:
                assert f"evadrive_client/{f}" in names, (wheel, f)
            assert f"PROTO_SHA256 = {want!r}" in z.read("evadrive_client/_gen/__init__.py").decode()
            grpc_py = z.read("evadrive_client/_gen/planner_pb2_grpc.py").decode()
            assert "from . import planner_pb2" in grpc_py and "from evadrive.v1" not in grpc_py


def test_a_checkout_regenerates_its_stubs_when_the_proto_changes(tmp_path):
    """Imported from a checkout, the package compiles proto/ again once it changed (here a copy of
    the checkout with one comment added to the .proto)."""
    repo = tmp_path / "repo"
    shutil.copytree(PKG, repo / "client" / "python", ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    (repo / "proto" / "evadrive" / "v1").mkdir(parents=True)
    changed = PROTO.read_text() + "\n// a comment\n"
    (repo / "proto" / "evadrive" / "v1" / "planner.proto").write_text(changed)
    code = "import evadrive_client, evadrive_client._gen as g; print(evadrive_client.__file__, g.PROTO_SHA256)"
    env = {**_clean_env(), "PYTHONPATH": str(repo / "client" / "python")}
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    file, sha = r.stdout.split()
    assert Path(file).is_relative_to(repo)
    assert sha == hashlib.sha256(b"evadrive/v1/planner.proto\0" + changed.encode() + b"\0").hexdigest()
    assert (repo / "client/python/evadrive_client/proto/evadrive/v1/planner.proto").read_text() == changed


def test_versions_are_the_repository_s():
    assert __version__ == cargo_version()
    assert API_VERSION == proto_package() and SERVICE == f"{API_VERSION}.Planner"
    assert evadrive_client.pb.DESCRIPTOR.name == "evadrive/v1/planner.proto"
    assert evadrive_client._stubs.PROTO_SHA256 == _codegen.proto_sha256(ROOT / "proto")
    assert (Path(evadrive_client.__file__).parent / "py.typed").is_file()


def _reference_presets():
    """models/evadrive/contract/config.py's PRESETS, loaded by path (the stubs' `evadrive` package of the
    server tests' harness may shadow the reference package's name)."""
    spec = importlib.util.spec_from_file_location("_evadrive_reference_config", ROOT / "models" / "evadrive" / "contract" / "config.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                            # its dataclasses look themselves up
    try:
        spec.loader.exec_module(mod)
    finally:
        del sys.modules[spec.name]
    return mod.PRESETS


def _proto_documented_presets():
    """The weights planner.proto's Preset enum documents (`// 0.4:0.2:...`, `// 0.2 each`)."""
    out = {}
    for name, doc in re.findall(r"PRESET_(\w+)\s*=\s*\d+;\s*//\s*(.+)", PROTO.read_text()):
        m = re.fullmatch(r"([\d.]+) each", doc.strip())
        out[name.lower()] = [float(m.group(1))] * 5 if m else [float(x) for x in doc.split(":")]
    return out


@pytest.mark.parametrize("model", ["tiny", "demo"])
def test_presets_are_the_server_s(srv, model):
    """The client's preset names are the proto enum's; the weights the server reports for them
    (ModelInfo) are the reference's and the ones the proto documents."""
    s = srv if model == "tiny" else Server(model=None)       # demo: the embedded default model
    try:
        with Planner(s.addr) as p:
            info = p.info()
            assert info.name == model
            ref = _reference_presets()
            doc = _proto_documented_presets()
            assert sorted(info.presets) == sorted(PRESETS) == sorted(doc) == sorted(ref)
            for name, w in info.presets.items():
                assert np.array(w, np.float32).tobytes() == np.array(ref[name], np.float32).tobytes(), name
                assert np.array(w, np.float32).tobytes() == np.array(doc[name], np.float32).tobytes(), name
            # Each name plans as the weights the server reports for it.
            ego, hist, img = scene_arrays(golden("tiny"), 0) if model == "tiny" else (None, None, None)
            if ego is None:
                ego = np.array([0, 1, 0, 0, 8.0, 0, 0, 0], np.float32)
                hist = np.array([[4.0 * (t + 1 - info.n_history), 0, 0] for t in range(info.n_history)], np.float32)
                img = np.maximum(np.random.default_rng(0).normal(size=(info.n_image_tokens, info.d_image)), 0).astype(np.float32)
            for name, w in info.presets.items():
                a = p.plan(ego, hist, img, preset=name, seed=3)
                b = p.plan(ego, hist, img, weights=w, seed=3)
                assert a.trajectory.tobytes() == b.trajectory.tobytes(), name
    finally:
        if s is not srv:
            s.stop()
