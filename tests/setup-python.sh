#!/usr/bin/env bash
# Creates .venv with everything the Python tests need (idempotent).
#
# Disk matters here: PyPI's torch is the CUDA build, about 5 GB installed, and CI once ran out
# of space in this step. So no wheel is cached (a cache would keep a second, compressed copy),
# torch's dependencies go in one pip call each (the peak is what is installed plus one download,
# not plus all of them), and triton (1 GB, used only by torch.compile on a GPU) is left out.
set -euo pipefail
cd "$(dirname "$0")/.."
export PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
files=(models/requirements.txt tests/requirements.txt tests/deploy/requirements.txt tests/recording/requirements.txt)
[ -x .venv/bin/python ] || python3 -m venv .venv
pip=(.venv/bin/pip install -q)
# Each partial torch install makes pip report the dependencies still missing or not yet
# upgraded (the venv's old setuptools); only that is muted, and torch_deps.py --check checks them.
missing="^ERROR: pip's dependency resolver does not|^torch [^ ]+ requires .*(, which is not installed|which is incompatible)\.?$"
pip_torch() { "${pip[@]}" "$@" 2> >(grep -vE "$missing" >&2); }
stamp=.venv/.requirements.sha
want=$(cat "${files[@]}" tests/torch_deps.py | sha256sum)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  df -h . | tail -1 | awk '{print "tests/setup-python.sh: " $4 " free on " $6 " before the install (it needs about 7 GB)"}'
  "${pip[@]}" packaging
  pip_torch --no-deps "$(grep -E '^torch[=<>~ ]' models/requirements.txt)"
  deps=$(.venv/bin/python tests/torch_deps.py --skip triton)
  mapfile -t deps <<<"$deps" # not `for dep in $deps`: cuda-toolkit[cudart,...] is a glob
  for dep in "${deps[@]}"; do pip_torch "$dep"; done
  # The rest, torch left out: named again, pip would resolve its dependencies and add triton.
  rest=$(mktemp)
  trap 'rm -f "$rest"' EXIT
  grep -hvE '^torch[=<>~ ]' "${files[@]}" > "$rest"
  pip_torch -r "$rest"
  .venv/bin/python tests/torch_deps.py --skip triton --check
  .venv/bin/python -c 'import torch; torch.ones(1)' # the CUDA build must import without triton
  echo "$want" > "$stamp"
fi
"${pip[@]}" --no-deps -e models >/dev/null
"${pip[@]}" --no-deps -e client/python >/dev/null
