#!/usr/bin/env bash
# The project's test command: Python model contract tests, then the Rust workspace.
set -euo pipefail
cd "$(dirname "$0")/.."
bash tests/setup-python.sh
.venv/bin/python -m pytest -q models/tests
cargo test --workspace --release
