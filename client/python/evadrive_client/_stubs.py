"""gRPC stubs compiled from the repository's proto/ with grpcio-tools, on first import and
again whenever a .proto is newer than them, so they never drift from the API (nothing
generated is committed). `EVADRIVE_PROTO` points at another proto/ folder."""
import importlib.util
import os
import sys
from pathlib import Path

PROTO = Path(os.environ.get("EVADRIVE_PROTO", Path(__file__).resolve().parents[3] / "proto"))
GEN = Path(__file__).resolve().parent / "_gen"
FILES = ["evadrive/v1/planner.proto"]


def _stale():
    out = GEN / "evadrive" / "v1" / "planner_pb2_grpc.py"
    if not out.exists():
        return True
    return any((PROTO / f).stat().st_mtime > out.stat().st_mtime for f in FILES)


def _generate():
    from grpc_tools import protoc

    if not (PROTO / FILES[0]).exists():
        raise ImportError(f"evadrive_client: {PROTO / FILES[0]} not found (set EVADRIVE_PROTO)")
    GEN.mkdir(parents=True, exist_ok=True)
    include = Path(protoc.__file__).parent / "_proto"
    rc = protoc.main(["protoc", f"-I{PROTO}", f"-I{include}", f"--python_out={GEN}",
                      f"--grpc_python_out={GEN}", *FILES])
    if rc != 0:
        raise ImportError(f"evadrive_client: protoc failed on {PROTO}")
    for d in ["evadrive", "evadrive/v1"]:
        (GEN / d / "__init__.py").touch()


if _stale():
    _generate()
# The proto package `evadrive.v1` shares its top name with the reference package `evadrive`
# (models/): when that one is importable, graft the stubs onto it rather than shadow it.
if "evadrive" in sys.modules or importlib.util.find_spec("evadrive") is not None:
    import evadrive

    if str(GEN / "evadrive") not in evadrive.__path__:
        evadrive.__path__.append(str(GEN / "evadrive"))
elif str(GEN) not in sys.path:
    sys.path.insert(0, str(GEN))

from evadrive.v1 import planner_pb2, planner_pb2_grpc  # noqa: E402,F401
