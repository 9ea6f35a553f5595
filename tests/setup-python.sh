#!/usr/bin/env bash
# Creates .venv with everything the Python tests need (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
reqs=(-r models/requirements.txt -r tests/requirements.txt -r tests/deploy/requirements.txt -r tests/recording/requirements.txt)
stamp=.venv/.requirements.sha
want=$(cat models/requirements.txt tests/requirements.txt tests/deploy/requirements.txt tests/recording/requirements.txt | sha256sum)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  .venv/bin/pip install -q --disable-pip-version-check "${reqs[@]}"
  echo "$want" > "$stamp"
fi
.venv/bin/pip install -q --disable-pip-version-check --no-deps -e models >/dev/null
.venv/bin/pip install -q --disable-pip-version-check --no-deps -e client/python >/dev/null
