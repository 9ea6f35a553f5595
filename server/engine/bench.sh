#!/usr/bin/env bash
# Reproduces server/engine/BENCH.md: the PyTorch reference (float32, 2 threads), then the Rust engine.
set -euo pipefail
cd "$(dirname "$0")/../.." && mkdir -p bench-out && (cd models && ../.venv/bin/python -m evadrive.bench_reference --model paper --threads 2 --batches 1,8,32 --iterations 1,2,3,4 --warmup 1 --reps 3 --min-time 0.5 --json ../bench-out/torch.json) && CARGO_BUILD_JOBS=2 cargo run --release -p evadrive-engine --bin engine-bench -- --model models/paper --torch bench-out/torch.json --json bench-out/rust.json --markdown server/engine/BENCH.md
