"""Prints the installed torch's dependencies for this machine, one per line, for
tests/setup-python.sh to install one pip call at a time (the peak disk use stays low).

    python tests/torch_deps.py --skip triton
    python tests/torch_deps.py --skip triton --check   # exit 1 naming any unmet one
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


def unmet(requirements):
    """Those of `requirements` not installed at a version their specifier allows."""
    out = []
    for line in requirements:
        req = Requirement(line)
        try:
            version = importlib.metadata.version(req.name)
        except importlib.metadata.PackageNotFoundError:
            out.append(f"{line} (not installed)")
            continue
        if not req.specifier.contains(version, prereleases=True):
            out.append(f"{line} (installed {version})")
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dist", default="torch")
    ap.add_argument("--skip", action="append", default=[], help="a dependency to leave out")
    ap.add_argument("--check", action="store_true", help="check them instead of printing them")
    args = ap.parse_args()
    deps = dependencies(args.dist, set(args.skip))
    if not args.check:
        print("\n".join(deps))
    elif bad := unmet(deps):
        raise SystemExit(f"{args.dist}'s dependencies not met: " + ", ".join(bad))
