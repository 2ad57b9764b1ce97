#!/usr/bin/env bash
# The motion-quality measurement of the README: train `small` on the demo's data set for
# DUET_QUALITY_STEPS steps (default 10000; about 40 minutes on 2 idle cores) and measure it with
# `engine-cli quality` (100 test items, DDIM 50). Resumable: run it again after an interruption
# and training continues from the last checkpoint. Writes runs/quality-STEPS/ and prints the
# table (also in runs/quality-STEPS/quality.txt). Run scripts/setup.sh first.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${DUET_QUALITY_STEPS:-10000}
CLI=target/release/engine-cli
[ -x "$CLI" ] || cargo build --release -q -p model --bin engine-cli
if [ -f data/demo/manifest.json ] && ! grep -q '"duet-interactions/3"' data/demo/manifest.json; then
  rm -rf data/demo runs/demo
fi
[ -f data/demo/manifest.json ] || "$CLI" data synth --out data/demo --train 1000 --val 100 --test 100 --seed 1
RUN=runs/quality-$STEPS
# Statistics from before the pair frame are computed again; a run trained with them starts over.
if ! grep -q '"pair_frame": true' data/demo/norm.json; then
  "$CLI" data normalize --data data/demo
  rm -rf "$RUN"
fi
# A run from before today's training defaults (the twins' person embedding, the weight average)
# would not resume: start over.
if [ -f "$RUN"/latest ] && ! "$CLI" info --checkpoint "$RUN" | grep -q '^train.ema: '; then
  echo "quality-run: $RUN was trained with older defaults (no weight average); training it again"
  rm -rf "$RUN"
fi
resume=()
[ -f "$RUN/latest" ] && resume=(--resume)
"$CLI" train --data data/demo --config small --out "$RUN" --steps "$STEPS" --batch 16 --backend cpu \
  --val-every 1000 --ckpt-every 500 "${resume[@]}"
"$CLI" quality --checkpoint "$RUN" --data data/demo --samples 100 | tee "$RUN/quality.txt"
