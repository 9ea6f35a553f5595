"""The pickled scene caches under models/.cache (ignored by git): `load(path)` also reads a cache
pickled before the package was cut into subpackages (issue 37), whose classes are named by the
old flat modules (`evadrive.world.Scene`, `evadrive.highway.SimScene`)."""
from __future__ import annotations

import pickle
from pathlib import Path

_MOVED = {"evadrive.world": "evadrive.world.world", "evadrive.highway": "evadrive.highway.adapter",
          "evadrive.labelled": "evadrive.world.labelled", "evadrive.expert": "evadrive.world.expert"}


class _Unpickler(pickle.Unpickler):
    def find_class(self, module, name):
        return super().find_class(_MOVED.get(module, module), name)


def load(path: Path):
    with open(path, "rb") as f:
        return _Unpickler(f).load()
