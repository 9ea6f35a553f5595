#!/usr/bin/env bash
# The wgpu backend's benchmark; it writes its results into server/engine/BENCH-GPU.md itself.
#   bash server/engine/bench-gpu.sh              # GPU machine: paper configuration, K = 1..4, batch 1..256
#   bash server/engine/bench-gpu.sh --lavapipe   # no GPU: tiny configuration on lavapipe, small batches (--allow-software)
# Each run replaces its own section of BENCH-GPU.md (between the "bench-gpu.sh gpu" or
# "bench-gpu.sh lavapipe" markers): the adapter, `uptime`, the timing table, then the host side
# per call with the dispatches, passes and copies per round (gpu-bench --host-compute), and on a
# GPU the A/B runs of the kernel switches (attention by candidate, the 64 GEMM tile everywhere,
# naga's loop bounding on, the FFN's product unsplit, scalar GEMM loads) at K = 2, batch 1 and 256.
# Under 5 minutes on a GPU once built (lavapipe on a loaded 2-core VM: up to ~8): every
# gpu-bench run has a timeout (a hung device is an error, not a hang); on a GPU they sum to 290 s
# (150 + 40 + 5 x 20), so even a run that hangs everywhere ends inside 5 minutes. CPU=1 adds the CPU backend's time; BIN=PATH uses a prebuilt gpu-bench (no cargo);
# EVADRIVE_WGPU_GEMM=64|128 forces one GEMM tile kernel (A/B the size threshold in ops::gemm_tile).
set -euo pipefail
cd "$(dirname "$0")/../.."
bin=${BIN:-target/release/gpu-bench}
[ -n "${BIN:-}" ] || cargo build --release -p evadrive-engine --bin gpu-bench
note=server/engine/BENCH-GPU.md
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,clocks.max.sm,memory.total --format=csv || true
cpu=(); [ "${CPU:-0}" = 1 ] && cpu=(--cpu)
if [ "${1:-}" = "--lavapipe" ]; then
  section=lavapipe
  timeout 420 "$bin" --allow-software --model models/tiny --batches 1,8,32 --iterations 1,2,3,4 \
    --min-time 0.3 --cpu --markdown "$tmp/table.md"
  timeout 60 "$bin" --allow-software --model models/paper --host --batches 1,32,256 --iterations 2 \
    --min-time 1 --markdown "$tmp/host.md"
else
  section=gpu
  timeout 150 "$bin" --model models/paper --batches 1,8,32,64,128,256 --iterations 1,2,3,4 \
    --min-time 1 "${cpu[@]}" --markdown "$tmp/table.md"
  timeout 40 "$bin" --model models/paper --host-compute --batches 1,32,256 --iterations 2 \
    --min-time 1 --markdown "$tmp/host.md"
  # Issue #20's A/B switches on the same build: each kernel choice against the default.
  for v in EVADRIVE_WGPU_ATTENTION=candidate EVADRIVE_WGPU_GEMM=64 EVADRIVE_WGPU_LOOP_BOUNDING=1 \
      EVADRIVE_WGPU_SPLIT_K=1 EVADRIVE_WGPU_SCALAR_LOADS=1; do
    printf "A/B, K = 2, with \`%s\` (the table above is the default):\n\n" "$v" >> "$tmp/ab.md"
    env "$v" timeout 20 "$bin" --model models/paper --batches 1,256 --iterations 2 --min-time 1 \
      --markdown "$tmp/ab1.md" && cat "$tmp/ab1.md" >> "$tmp/ab.md" || echo "(failed or timed out)" >> "$tmp/ab.md"
    echo >> "$tmp/ab.md"
  done
fi
{
  echo "<!-- bench-gpu.sh $section: begin (written by the script; edits here are replaced) -->"
  echo
  echo "Run of $(date -u +%Y-%m-%dT%H:%MZ), commit $(git rev-parse --short HEAD 2>/dev/null || echo '?'); \`uptime\`: $(uptime)"
  echo
  cat "$tmp/table.md"
  echo
  cat "$tmp/host.md"
  [ -f "$tmp/ab.md" ] && { echo; cat "$tmp/ab.md"; }
  echo
  echo "<!-- bench-gpu.sh $section: end -->"
} > "$tmp/section.md"
python3 - "$note" "$section" "$tmp/section.md" <<'EOF'
import sys
path, section, new = sys.argv[1], sys.argv[2], open(sys.argv[3]).read().rstrip("\n")
text = open(path).read()
begin, end = f"<!-- bench-gpu.sh {section}: begin", f"<!-- bench-gpu.sh {section}: end -->"
if begin in text and end in text:
    i, j = text.index(begin), text.index(end) + len(end)
    text = text[:i] + new + text[j:]
else:
    text = text.rstrip("\n") + "\n\n" + new + "\n"
open(path, "w").write(text)
EOF
echo "wrote the $section section of $note"
