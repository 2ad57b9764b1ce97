#!/usr/bin/env bash
# The paper's Table 1 on the default synthetic set, in one command: role pseudo-labels by PIT
# (`engine-cli label`), the three variants (single, twin-no-cross, twin) trained with them for the
# same steps, the three evaluators, and `engine-cli eval` of everything. Resumable: run it again
# after an interruption and every part continues where it stopped (finished parts are skipped).
#   scripts/table1.sh            the full run (sizes below; about 3 hours on a 2-core Xeon)
#   scripts/table1.sh --quick    the same with the tiny config on a tiny set, in a few minutes
#   --pretrained                 adds the row twin+pretrained: a `solo` model pretrained on the
#                                single-person set (`data synth-solo`), then the twin initialised
#                                from it (`train --init`) and trained exactly like `twin`
#   --out DIR                    where everything goes (default runs/table1 or runs/table1-quick)
#   --labels FILE                role labels made earlier (e.g. weights/roles.json) instead of `label`
#   --evaluators DIR             evaluators made earlier (e.g. weights/evaluators) instead of training them
#   --ema DECAY                  every generator sampled from its weight average of that decay
#                                (default 0.999, `train`'s; 0: the last weights, as the paper samples)
# The table is written to DIR/table1.md (and .json); DIR/times.txt holds each part's time.
# DUET_CLI names the engine-cli binary to use (default target/release/engine-cli, built if missing).
# Run scripts/setup.sh first.
set -euo pipefail
cd "$(dirname "$0")/.."
QUICK=0
PRETRAINED=0
OUT=""
LABELS=""
EVALS=""
EMA=0.999
while [ $# -gt 0 ]; do
  case "$1" in
    --quick) QUICK=1 ;;
    --pretrained) PRETRAINED=1 ;;
    --out) OUT="$2"; shift ;;
    --labels) LABELS="$2"; shift ;;
    --evaluators) EVALS="$2"; shift ;;
    --ema) EMA="$2"; shift ;;
    *) echo "table1: unknown argument '$1' (use --quick, --pretrained, --out DIR, --labels FILE, --evaluators DIR and --ema DECAY)" >&2; exit 2 ;;
  esac
  shift
done
CLI=${DUET_CLI:-target/release/engine-cli}
[ -x "$CLI" ] || cargo build --release -q -p model --bin engine-cli

if [ "$QUICK" = 1 ]; then
  OUT=${OUT:-runs/table1-quick}
  DATA="$OUT/data"; SYNTH=(--train 208 --val 52 --test 104 --seed 3)
  CONFIG=tiny; LABEL_STEPS=200; STEPS=200; BATCH=8; EVAL_CONFIG=tiny; EVAL_STEPS=200
  RUNS=2; SAMPLES=26; DDIM=10
  SOLO_DATA="$OUT/solo-data"; SOLO=(--train 60 --val 10 --test 10 --seed 3); SOLO_STEPS=200
else
  OUT=${OUT:-runs/table1}
  DATA=data/synth; SYNTH=(--train 4000 --val 600 --test 600 --seed 1)
  CONFIG=small; LABEL_STEPS=2000; STEPS=3000; BATCH=32; EVAL_CONFIG=small; EVAL_STEPS=3000
  RUNS=4; SAMPLES=150; DDIM=50
  SOLO_DATA=data/synth-solo; SOLO=(--train 3000 --val 300 --test 300 --seed 1); SOLO_STEPS=6000
fi
mkdir -p "$OUT"
[ -z "$LABELS" ] || [ -f "$LABELS" ] || { echo "table1: --labels $LABELS: no such file" >&2; exit 2; }
[ -z "$EVALS" ] || [ -d "$EVALS" ] || { echo "table1: --evaluators $EVALS: no such folder" >&2; exit 2; }
TIMES="$OUT/times.txt"
CPU=$( (lscpu 2>/dev/null || true) | sed -n "s/^Model name:[[:space:]]*//p" | head -1)
echo "table1: $CPU, $(nproc) cores; data $DATA (${SYNTH[*]}), config $CONFIG, label $LABEL_STEPS steps," \
  "variants $STEPS steps at batch $BATCH, weight average $EMA, evaluators $EVAL_CONFIG $EVAL_STEPS steps, eval $RUNS runs x $SAMPLES items, DDIM $DDIM" | tee -a "$TIMES"
[ "$PRETRAINED" = 1 ] && echo "table1: twin+pretrained: solo pretraining $SOLO_STEPS steps at batch $BATCH on $SOLO_DATA (${SOLO[*]}), then the twin's $STEPS steps" | tee -a "$TIMES"

# Runs `$2...` as part `$1`, recording its time (marked "resumed" where it went on from a
# checkpoint, so that only the rest of it, or nothing for a finished run, was timed).
part() {
  local name=$1; shift
  local t0=$SECONDS resumed=""
  [[ " $* " == *" --resume "* ]] && resumed=" (resumed)"
  echo "table1: $name"
  "$@"
  echo "$name: $((SECONDS - t0)) s$resumed" | tee -a "$TIMES"
}
# --resume where a run folder already has a checkpoint; nothing where it is finished is handled
# by the commands themselves (a finished run resumes to nothing).
resume_flag() { [ -f "$1/latest" ] && echo --resume || true; }

if [ -f "$DATA/manifest.json" ] && ! grep -q '"duet-interactions/3"' "$DATA/manifest.json"; then
  echo "table1: $DATA is in an older format; making it again (and everything trained on it)"
  rm -rf "$DATA" "$OUT"/{roles.json,roles-run,single,twin-no-cross,twin,solo,twin+pretrained,evals,table1.md,table1.json}
  mkdir -p "$OUT"
fi
[ -f "$DATA/manifest.json" ] || part "data" "$CLI" data synth --out "$DATA" "${SYNTH[@]}"
# Statistics from before the pair frame are computed again and the generators trained with them
# start over (labels and evaluators do not read the state statistics).
if ! grep -q '"pair_frame": true' "$DATA/norm.json"; then
  "$CLI" data normalize --data "$DATA"
  rm -rf "$OUT"/{single,twin-no-cross,twin,solo,twin+pretrained,table1.md,table1.json}
fi

if [ -n "$LABELS" ]; then
  echo "table1: labels $LABELS (given), not made again" | tee -a "$TIMES"
else
  LABELS=$OUT/roles.json
  [ -f "$LABELS" ] || part "label" "$CLI" label --data "$DATA" --out "$LABELS" --config "$CONFIG" \
    --steps "$LABEL_STEPS" $(resume_flag "$OUT/roles-run")
fi

# The variants as the paper has them: twins that share every weight, trained on the denoising
# loss alone (`train` gives the twins a person embedding and a root-path loss by default), and
# sampled from their weight average (`--ema 0`: from their last weights, as the paper samples;
# the shape of Table 1 appeared only with the average, README "Table 1").
PAPER=(--no-person-embedding --path-weight 0 --ema "$EMA")
for arch in single twin-no-cross twin; do
  part "train $arch" "$CLI" train --data "$DATA" --arch "$arch" --config "$CONFIG" --labels "$LABELS" "${PAPER[@]}" \
    --steps "$STEPS" --batch "$BATCH" --val-every 0 --ckpt-every 500 --out "$OUT/$arch" $(resume_flag "$OUT/$arch")
done

CHECKPOINTS=(--checkpoint "$OUT/single" --checkpoint "$OUT/twin-no-cross" --checkpoint "$OUT/twin")
if [ "$PRETRAINED" = 1 ]; then
  # The solo model reads the interaction set's statistics (--norm), so its weights carry over to
  # the twin in the same units; --init is ignored when the twin's run resumes.
  [ -f "$SOLO_DATA/manifest.json" ] || part "data solo" "$CLI" data synth-solo --out "$SOLO_DATA" "${SOLO[@]}"
  part "train solo" "$CLI" train --data "$SOLO_DATA" --arch solo --norm "$DATA" --config "$CONFIG" --path-weight 0 --ema "$EMA" \
    --steps "$SOLO_STEPS" --batch "$BATCH" --val-every 0 --ckpt-every 500 --out "$OUT/solo" $(resume_flag "$OUT/solo")
  part "train twin+pretrained" "$CLI" train --data "$DATA" --arch twin --config "$CONFIG" --labels "$LABELS" "${PAPER[@]}" \
    --init "$OUT/solo" --steps "$STEPS" --batch "$BATCH" --val-every 0 --ckpt-every 500 --out "$OUT/twin+pretrained" \
    $(resume_flag "$OUT/twin+pretrained")
  CHECKPOINTS+=(--checkpoint "$OUT/twin+pretrained")
fi

if [ -n "$EVALS" ]; then
  echo "table1: evaluators $EVALS (given), not trained again" | tee -a "$TIMES"
else
  EVALS=$OUT/evals
  for kind in recognition consistency role; do
    part "evaluator $kind" "$CLI" train-evaluator --data "$DATA" --kind "$kind" --seed 1 --config "$EVAL_CONFIG" \
      --steps "$EVAL_STEPS" --out "$EVALS/$kind" $(resume_flag "$EVALS/$kind")
  done
  # MC reads a committee of three consistency evaluators, training seeds 1 to 3 (README: "Evaluation").
  for seed in 2 3; do
    part "evaluator consistency seed $seed" "$CLI" train-evaluator --data "$DATA" --kind consistency --seed "$seed" \
      --config "$EVAL_CONFIG" --steps "$EVAL_STEPS" --out "$EVALS/consistency-seed$seed" $(resume_flag "$EVALS/consistency-seed$seed")
  done
fi

part "eval" "$CLI" eval --data "$DATA" --evaluators "$EVALS" --runs "$RUNS" --samples "$SAMPLES" \
  --sampler ddim --steps "$DDIM" "${CHECKPOINTS[@]}" --out "$OUT/table1"
echo "table1: done; the table is $OUT/table1.md, the times $TIMES"
