#!/usr/bin/env bash
# The main job end to end on this machine: build a synthetic two-person data set, train the
# small twin denoiser for a short while, then generate "A pushes B" (person 1 pushes, person 2 is
# pushed) with DDIM. Outputs land in runs/demo/sample: joints.npy, features.npy, state.npy,
# person1.bvh, person2.bvh and preview.gif. Run scripts/setup.sh first.
#   DUET_DEMO_STEPS   training steps (default 3000, ~17 minutes on 2 cores: the push lands; a real model wants tens of thousands)
#   DUET_BACKEND      cpu (default: the fast one on machines without a GPU) or gpu
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${DUET_DEMO_STEPS:-3000}
BACKEND=${DUET_BACKEND:-cpu}
CLI=target/release/engine-cli
[ -x "$CLI" ] || cargo build --release -q -p model --bin engine-cli

# Data (and the run trained on it) from an older duet's format are made again.
if [ -f data/demo/manifest.json ] && ! grep -q '"duet-interactions/3"' data/demo/manifest.json; then
  echo "demo: data/demo is in an older format; making it again (and training runs/demo again)"
  rm -rf data/demo runs/demo
fi
if [ ! -f data/demo/manifest.json ]; then
  "$CLI" data synth --out data/demo --train 1000 --val 100 --test 100 --seed 1
fi
# Statistics from before the pair frame are computed again; a run trained with them starts over.
if ! grep -q '"pair_frame": true' data/demo/norm.json; then
  "$CLI" data normalize --data data/demo
  rm -rf runs/demo
fi
# A run from before today's training defaults (the twins' person embedding, the weight average)
# would not resume: start over.
if [ -f runs/demo/latest ] && ! "$CLI" info --checkpoint runs/demo | grep -q '^train.ema: '; then
  echo "demo: runs/demo was trained with older defaults (no weight average); training it again"
  rm -rf runs/demo
fi
resume=()
[ -f runs/demo/latest ] && resume=(--resume)
"$CLI" train --data data/demo --config small --out runs/demo --steps "$STEPS" --batch 16 \
  --backend "$BACKEND" --val-every 500 --ckpt-every 500 "${resume[@]}"
"$CLI" sample --checkpoint runs/demo --backend "$BACKEND" --sampler ddim --steps 50 --frames 60 \
  --actor "a person pushes the other person" --receiver "a person is pushed by the other person" \
  --out runs/demo/sample
echo "demo: open runs/demo/sample/preview.gif (BVH files beside it)"
echo "demo: measure the model against the data with: $CLI quality --checkpoint runs/demo --data data/demo"
