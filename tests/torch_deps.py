"""Prints the installed torch's dependencies for this machine, one per line, for
tests/setup-python.sh to install one pip call at a time (the peak disk use stays low).

    python tests/torch_deps.py --skip triton
"""

import argparse
import importlib.metadata

from packaging.requirements import Requirement


def dependencies(dist, skip=()):
    """The requirements of `dist` whose markers hold here, no extras, minus the names in `skip`."""
    out = []
    for line in importlib.metadata.requires(dist) or []:
        req = Requirement(line)
        if req.name in skip or (req.marker and not req.marker.evaluate({"extra": ""})):
            continue
        out.append(str(req).split(";")[0].replace(" ", ""))
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dist", default="torch")
    ap.add_argument("--skip", action="append", default=[], help="a dependency to leave out")
    args = ap.parse_args()
    print("\n".join(dependencies(args.dist, set(args.skip))))
