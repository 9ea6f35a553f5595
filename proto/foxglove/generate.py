#!/usr/bin/env python3
"""Writes proto/foxglove/*.proto (SceneUpdate and what it imports) from the descriptors of PyPI's
foxglove-schemas-protobuf, so the field numbers are the published ones. Run from the repo root:
    .venv/bin/python proto/foxglove/generate.py
tests/recording/test_foxglove_schema.py checks the committed files still match the package."""
import sys, importlib
from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FieldDescriptor as F
mod = importlib.import_module("foxglove_schemas_protobuf.SceneUpdate_pb2")
seen = {}
def walk(fd):
    if fd.name in seen: return
    for d in fd.dependencies: walk(d)
    seen[fd.name] = fd
walk(mod.DESCRIPTOR)
TYPES = dict(enumerate("_ double float int64 uint64 int32 fixed64 fixed32 bool string group message bytes uint32 enum sfixed32 sfixed64 sint32 sint64".split()))
for name, fd in seen.items():
    if name.startswith("google/"): continue
    p = descriptor_pb2.FileDescriptorProto(); fd.CopyToProto(p)
    out = [f"// Generated from PyPI foxglove-schemas-protobuf 0.4.0 descriptors (MIT); do not edit.", f"// {name}: the Foxglove schema, field numbers as published.", 'syntax = "proto3";', ""]
    for d in p.dependency: out.append(f'import "{d}";')
    if p.dependency: out.append("")
    out.append(f"package {p.package};"); out.append("")
    def msg(m, ind):
        out.append(f"{ind}message {m.name} {{")
        for e in m.enum_type:
            out.append(f"{ind}  enum {e.name} {{")
            for v in e.value: out.append(f"{ind}    {v.name} = {v.number};")
            out.append(f"{ind}  }}")
        for n in m.nested_type: msg(n, ind + "  ")
        for f in m.field:
            t = f.type_name.lstrip(".") if f.type_name else TYPES[f.type]
            if f.type_name and t.startswith(p.package + "."): t = t[len(p.package)+1:]
            lab = "repeated " if f.label == 3 else ""
            out.append(f"{ind}  {lab}{t} {f.name} = {f.number};")
        out.append(f"{ind}}}")
    for e in p.enum_type:
        out.append(f"enum {e.name} {{")
        for v in e.value: out.append(f"  {v.name} = {v.number};")
        out.append("}")
    for m in p.message_type: msg(m, "")
    path = f"proto/{name}"
    import os; os.makedirs(os.path.dirname(path), exist_ok=True)
    open(path, "w").write("\n".join(out) + "\n")
    print(path, [d for d in p.dependency])
