#!/usr/bin/env bash
# Reproduces server/engine/BENCH.md: the PyTorch reference in float32 and under bfloat16 autocast
# (2 threads), the Rust engine in its f32 and bf16 modes, PyTorch again at K=2 (both dtypes),
# then scaling-bench's section (batch, K, N; the elite copies).
set -euo pipefail
cd "$(dirname "$0")/../.." && mkdir -p bench-out
echo "machine: $(lscpu | sed -n 's/^Model name: *//p'); load: $(cut -d' ' -f1-3 /proc/loadavg)"
T="../.venv/bin/python -m evadrive.bench_reference --model paper --threads 2 --batches 1,8,32 --warmup 1 --reps 3 --min-time 0.3"
(cd models && $T --iterations 1,2,3,4 --json ../bench-out/torch.json)
(cd models && $T --iterations 1,2,3,4 --dtype bfloat16 --json ../bench-out/torch-bf16.json)
CARGO_BUILD_JOBS=2 cargo build --release -p evadrive-engine --bin engine-bench --bin scaling-bench
(cd models && $T --iterations 2 --json ../bench-out/torch-k2.json >/dev/null)
(cd models && $T --iterations 2 --dtype bfloat16 --json ../bench-out/torch-bf16-k2.json >/dev/null)
target/release/engine-bench --model models/paper --precision f32,bf16 \
  --torch bench-out/torch.json --torch bench-out/torch-k2.json \
  --torch bench-out/torch-bf16.json --torch bench-out/torch-bf16-k2.json \
  --json bench-out/rust.json --markdown server/engine/BENCH.md
# How cost grows (batch 1-64, K 1-4, the demo's and the paper's N) and the elite copies' saving,
# appended to BENCH.md with its plot.
target/release/scaling-bench --models models/demo,models/paper --markdown bench-out/scaling.md \
  --svg server/engine/bench-scaling.svg --json server/engine/bench-scaling.json
cat bench-out/scaling.md >> server/engine/BENCH.md
