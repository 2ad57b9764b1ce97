#!/usr/bin/env bash
# The figures README "Running on a real GPU" asks for, in one go on a machine whose GPU wgpu
# sees: the machine and adapter, `bench kernels`, and `bench sample` of `small` (one and 16
# interactions) and `paper` (one), each on the GPU and then on that machine's CPU. Every step
# has a time limit, so that the whole run ends within about 7 minutes even where a step hangs
# or runs on a software adapter; each step's output goes to a log of its own in OUT.
#
#   scripts/gpu-figures.sh [BENCH] [OUT]
#
# BENCH is the bench binary (default target/release/bench; a stripped copy built elsewhere
# serves on a machine without Rust), OUT the folder of logs (default runs/gpu-figures).
set -uo pipefail

bench=${1:-target/release/bench}
out=${2:-runs/gpu-figures}
[ -x "$bench" ] || { echo "gpu-figures: no bench binary at $bench (cargo build --release -p bench)" >&2; exit 2; }
mkdir -p "$out"

{
    date -u
    lscpu | grep -E '^Model name|^CPU\(s\)' || true
    nvidia-smi -L 2>/dev/null || true
    vulkaninfo --summary 2>/dev/null | grep -E 'deviceName|driverName|driverInfo|apiVersion' || true
} > "$out/machine.txt"
cat "$out/machine.txt"

# step NAME LIMIT COMMAND...: runs COMMAND under LIMIT seconds into OUT/NAME.txt.
step() {
    local name=$1 limit=$2
    shift 2
    local start=$SECONDS
    timeout "$limit" "$@" > "$out/$name.txt" 2>&1
    local rc=$?
    local note="exit $rc"
    [ $rc -eq 124 ] && note="stopped at its limit of $limit s"
    echo "$name: $note after $((SECONDS - start)) s ($*)" | tee -a "$out/summary.txt"
}

step kernels 150 "$bench" kernels --rounds 3
step sample-small-1 60 "$bench" sample --backend both --config small --rounds 3
step sample-small-16 90 "$bench" sample --backend both --config small --count 16 --rounds 3 --measure 32
step sample-paper-1 120 "$bench" sample --backend both --config paper --rounds 3 --measure 32
echo "logs in $out"
