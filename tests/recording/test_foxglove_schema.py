"""proto/foxglove/*.proto are Foxglove's published schemas: every message the recorder uses
has the same fields (name, number, type, label, type) as PyPI's foxglove-schemas-protobuf."""
import importlib
import tempfile
from pathlib import Path

from google.protobuf import descriptor_pb2

from harness.paths import ROOT


def _ours():
    from grpc_tools import protoc
    out = Path(tempfile.mkdtemp()) / "fds.bin"
    include = Path(protoc.__file__).parent / "_proto"
    rc = protoc.main(["protoc", f"-I{ROOT / 'proto'}", f"-I{include}", "--include_imports",
                      f"--descriptor_set_out={out}", "foxglove/SceneUpdate.proto"])
    assert rc == 0
    return descriptor_pb2.FileDescriptorSet.FromString(out.read_bytes())


def _fields(msg, prefix=""):
    out = {}
    for f in msg.field:
        out[prefix + msg.name + "." + f.name] = (f.number, f.type, f.label, f.type_name)
    for e in msg.enum_type:
        out[prefix + msg.name + "." + e.name] = tuple((v.name, v.number) for v in e.value)
    for n in msg.nested_type:
        out.update(_fields(n, prefix + msg.name + "."))
    return out


def test_committed_foxglove_schemas_match_the_published_package():
    ours = {f.name: f for f in _ours().file if f.name.startswith("foxglove/")}
    assert "foxglove/SceneUpdate.proto" in ours and len(ours) >= 15
    for name, f in ours.items():
        mod = importlib.import_module("foxglove_schemas_protobuf." + Path(name).stem + "_pb2")
        theirs = descriptor_pb2.FileDescriptorProto()
        mod.DESCRIPTOR.CopyToProto(theirs)
        assert f.package == theirs.package == "foxglove"
        assert list(f.dependency) == list(theirs.dependency), name
        mine, published = {}, {}
        for m in f.message_type:
            mine.update(_fields(m))
        for m in theirs.message_type:
            published.update(_fields(m))
        assert mine == published, name
