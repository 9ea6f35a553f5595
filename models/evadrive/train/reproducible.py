"""One numeric code path for the training chain on every x86-64 machine with AVX2 (issue 18;
README §16a, "Reproducible").

Why: torch, MKL, oneDNN, OpenBLAS and numpy each pick their SIMD kernels by the CPU they find,
and kernels of different widths round differently; the chain's training amplifies a last-bit
difference into another model. Measured (stop 31, AMD EPYC, 20 steps of stage 1): torch's
kernels alone, forced from AVX2 to the scalar path (ATEN_CPU_CAPABILITY=default), move the
imitation loss from 31.57468 to 31.57125; the same setting twice gives the same bits.

`PINS` caps every library at AVX2, so a VM whose CPU has AVX-512 runs the kernels one without it
runs. On the AMD EPYC dev VM (no AVX-512) they change nothing: the same 20 steps give the same
bits with and without them. What made two runs of the chain differ until stop 31 was not this
but highway-env's IDM parameters leaking from intersection episodes into the others
(highway.env._idm_shipped); the pins only keep the CPU from becoming the next cause. Not pinned:
the server's faer kernels (highway.select's tuning episodes run through it).
"""
from __future__ import annotations

import os
import sys

PINS = {
    "ATEN_CPU_CAPABILITY": "avx2",                   # torch's vectorised element-wise kernels
    "MKL_CBWR": "AVX2,STRICT",                       # MKL's conditional numerical reproducibility
    "ONEDNN_MAX_CPU_ISA": "AVX2",                    # oneDNN (torch's fused CPU primitives)
    "OPENBLAS_CORETYPE": "Haswell",                  # numpy's and scipy's OpenBLAS (DYNAMIC_ARCH)
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",   # numpy's dispatched ufuncs
}
OFF = "EVADRIVE_UNPINNED"       # set to 1 to run with each library's own choice


def pinned() -> dict:
    """The pins in effect in this process (recorded in highway_run.json)."""
    return {k: os.environ.get(k) for k in PINS}


def ensure(module: str):
    """Re-run `python -m module` with the pins unless they are all set (or OFF is): they must be
    in the environment before numpy and torch load, and the worker processes inherit them."""
    if os.environ.get(OFF) == "1" or all(os.environ.get(k) == v for k, v in PINS.items()):
        return
    os.execve(sys.executable, [sys.executable, "-m", module, *sys.argv[1:]], {**os.environ, **PINS})
