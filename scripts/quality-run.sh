#!/usr/bin/env bash
# The motion-quality measurement of the README: train `small` on the demo's data set for
# DUET_QUALITY_STEPS steps (default 10000, at least 1500; about 70 minutes on 2 idle cores) with
# `train`'s defaults and measure it with `engine-cli quality`: the demo's own test split (100
# items, DDIM 50; a table) and the held-out set (data/heldout, 50 test items a class, all 1300
# generated) at 1500 steps and at the last step, whose figures are checked against the goals
# (scripts/quality_goals.py; the script exits 1 when one is missed; 20 minutes more). Resumable: run it again
# after an interruption and training continues from the last checkpoint, a finished measurement
# is kept. Writes runs/quality-STEPS/ (quality.txt, heldout-STEP.json, goals.txt). Run
# scripts/setup.sh first.
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${DUET_QUALITY_STEPS:-10000}
[ "$STEPS" -ge 1500 ] || { echo "quality-run: DUET_QUALITY_STEPS must be at least 1500 (the goals are at 1500 steps and at the last)" >&2; exit 2; }
CLI=target/release/engine-cli
[ -x "$CLI" ] || cargo build --release -q -p model --bin engine-cli
if [ -f data/demo/manifest.json ] && ! grep -q '"duet-interactions/3"' data/demo/manifest.json; then
  rm -rf data/demo runs/demo
fi
[ -f data/demo/manifest.json ] || "$CLI" data synth --out data/demo --train 1000 --val 100 --test 100 --seed 1
# The held-out set: the same generator, other performers, 50 items a class in each split.
if [ -f data/heldout/manifest.json ] && ! grep -q '"duet-interactions/3"' data/heldout/manifest.json; then
  rm -rf data/heldout
fi
[ -f data/heldout/manifest.json ] || "$CLI" data synth --out data/heldout --train 1300 --val 26 --test 1300 --seed 2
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
for step in 1500 "$STEPS"; do
  out="$RUN/heldout-$step.json"
  [ -f "$out" ] && continue
  echo "quality-run: the held-out set at step $step (1300 items, about 9 minutes on 2 cores)"
  "$CLI" quality --checkpoint "$RUN/ckpt-$step" --data data/heldout --samples 1300 --json > "$out.partial"
  mv "$out.partial" "$out"
done
python3 scripts/quality_goals.py --at-1500 "$RUN/heldout-1500.json" --final "$RUN/heldout-$STEPS.json" | tee "$RUN/goals.txt"
