#!/usr/bin/env bash
# Reproduces server/engine/BENCH.md: PyTorch reference (float32, 2 threads), the Rust engine, PyTorch again at K=2.
set -euo pipefail
cd "$(dirname "$0")/../.." && mkdir -p bench-out && T="../.venv/bin/python -m evadrive.bench_reference --model paper --threads 2 --batches 1,8,32 --warmup 1 --reps 3 --min-time 0.3" && (cd models && $T --iterations 1,2,3,4 --json ../bench-out/torch.json) && CARGO_BUILD_JOBS=2 cargo build --release -p evadrive-engine --bin engine-bench && (cd models && $T --iterations 2 --json ../bench-out/torch-k2.json >/dev/null) && target/release/engine-bench --model models/paper --torch bench-out/torch.json --torch bench-out/torch-k2.json --json bench-out/rust.json --markdown server/engine/BENCH.md
