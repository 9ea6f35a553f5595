#!/usr/bin/env bash
# Creates .venv with the model package's requirements (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
if ! .venv/bin/python -c 'import numpy, safetensors, pymoo, pytest, torch' 2>/dev/null; then
  .venv/bin/pip install -q --disable-pip-version-check -r models/requirements.txt
fi
.venv/bin/pip install -q --disable-pip-version-check --no-deps -e models >/dev/null
