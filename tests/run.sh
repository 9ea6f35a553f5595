#!/usr/bin/env bash
# The project's test command: builds the workspace, then runs the model contract tests (Python),
# the Rust tests, and the service tests that drive the real server binary over loopback
# (tests/api, tests/model, tests/tools, tests/recording, tests/readme, tests/deploy; tests/harness is
# their package).
set -euo pipefail
cd "$(dirname "$0")/.."
# What the tests need from Debian, installed when missing (as root, or through sudo): python3-venv
# for .venv, promtool (prometheus) for the metric and alert checks, openssl for the TLS tests,
# lavapipe (mesa-vulkan-drivers, libvulkan1) so the wgpu backend runs on a real Vulkan driver.
bash tests/setup-system.sh
# Where lavapipe (or a GPU) is installed the wgpu tests must run, not skip.
if ls /usr/share/vulkan/icd.d/*.json >/dev/null 2>&1; then export EVADRIVE_REQUIRE_WGPU="${EVADRIVE_REQUIRE_WGPU:-1}"; fi
# Mesa's Vulkan loader complains on every adapter query when there is no runtime dir (CI runs
# headless as root); give it a private one so real errors stand out in the log.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "$XDG_RUNTIME_DIR" ]; then
  XDG_RUNTIME_DIR=$(mktemp -d) && chmod 700 "$XDG_RUNTIME_DIR" && export XDG_RUNTIME_DIR
fi
bash tests/setup-python.sh
cargo build --release --workspace --all-targets
.venv/bin/python -m pytest -q models/tests
cargo test --workspace --release
.venv/bin/python -m pytest -q tests/api tests/model
# tests/readme: the README's commands as written, on its fixed ports (50051, 9090, 8000), serially.
.venv/bin/python -m pytest -q tests/tools tests/recording tests/readme
.venv/bin/python -m pytest -q tests/deploy
