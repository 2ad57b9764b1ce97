#!/usr/bin/env bash
# The default model that `engine-cli sample` uses without --checkpoint: the twin, `small`,
# initialised from the solo model pretrained on the single-person set (Table 1's twin+pretrained
# row: better Accuracy, FID, MC and role accuracy than the twin from scratch) or, with
# DUET_DEFAULT_FROM, from an earlier twin (how the shipped one was made: README "The default
# model" has the command and why), trained by duet on
# the default synthetic set with the PIT role labels and --cond-drop 0.1 (so that guidance works),
# on the CPU backend (the faster one without a GPU). Every EVERY steps the
# checkpoint is scored on the val split (never test) with DDIM 50, its pairs decoded to joints and
# encoded again (`eval --reencode`: the motion the joints and BVH show; on raw features MC rewards
# an early model's inconsistent channels, README "How strict MC is"); training stops after
# PATIENCE evaluations in a row that improve neither FID nor MC, or at MAX steps. One run of 150
# items is noisy (FID moved by 6 between seeds of one checkpoint), so the checkpoints with the best
# FID and the best MC on the curve are scored again over RESCORE runs and the one with the higher MC
# is chosen unless its FID is worse beyond both 95% intervals; it is exported as F16 to
# weights/default/ with a model card.
# Several hours on 2 cores: it resumes where it stopped, so run it again after an interruption.
#   DUET_DEFAULT_OUT   run folder (default runs/default)
#   DUET_DEFAULT_MAX   most training steps (default 30000)
#   DUET_DEFAULT_EVERY steps between evaluations (default 2000)
#   DUET_DEFAULT_LR    Adam's learning rate (default 2e-4)
#   DUET_DEFAULT_FROM  a twin model to retrain instead of starting from the solo model (an earlier
#                      default whose motion is kept while its roles are relearnt with the current
#                      labels; the shipped model was made so, weights/default/README.md), and
#                      DUET_DEFAULT_FROM_NOTE what it is, for the model card
#   DUET_DEFAULT_INIT_LR_SCALE  learning rate of the tensors --init loads, times LR (default 1)
#   DUET_DEFAULT_PERSON  1: the twins get a person embedding (`train`'s default; the shipped
#                      model has one, README "Motion quality" says why); default 0, none
#                      (`--no-person-embedding`, as the model it was retrained from)
#   DUET_DEFAULT_EMA   a decay, e.g. 0.999: checkpoints hold the moving average of the weights
#                      (`train --ema`; README "Motion quality": it holds the placement steady
#                      from one checkpoint to the next; `train`'s default is 0.999); default 0,
#                      none, as the shipped model was trained
#   DUET_DEFAULT_PATH  the weight of the root-path loss (`train --path-weight`; README "Motion
#                      quality": 100 placed every class when continuing the shipped model;
#                      `train`'s default is 10); default 0, none, as the shipped model
# The role labels and the evaluators are the ones committed with the repo (weights/roles.json,
# weights/evaluators/: made by the commands below on this data set, weights/evaluators/README.md)
# where present, else the Table 1 run's (runs/table1); so is the pretrained solo model
# (weights/solo, else runs/table1/solo as `scripts/table1.sh --pretrained` makes it). What is
# missing is made here the same way.
# Run scripts/setup.sh first.
set -euo pipefail
cd "$(dirname "$0")/.."
CLI=${DUET_CLI:-target/release/engine-cli}
[ -x "$CLI" ] || cargo build --release -q -p model --bin engine-cli
OUT=${DUET_DEFAULT_OUT:-runs/default}
MAX=${DUET_DEFAULT_MAX:-30000}
EVERY=${DUET_DEFAULT_EVERY:-2000}; LR=${DUET_DEFAULT_LR:-2e-4}; INIT_LR_SCALE=${DUET_DEFAULT_INIT_LR_SCALE:-1}; PATIENCE=3; RESCORE=4; BATCH=32; SAMPLES=150
DATA=data/synth; SYNTH=(--train 4000 --val 600 --test 600 --seed 1)
if [ -f weights/roles.json ] && [ -d weights/evaluators ]; then
  ROLES=weights/roles.json; EVALS=weights/evaluators
else
  ROLES=runs/table1/roles.json; EVALS=runs/table1/evals
fi
SOLO_DATA=data/synth-solo; SOLO=(--train 3000 --val 300 --test 300 --seed 1); SOLO_STEPS=6000; SOLO_RUN=runs/table1/solo
SOLO_WEIGHTS=weights/solo/model.safetensors
WEIGHTS=weights/default
# A run folder from before the pretraining would resume without it (--init is ignored on resume).
if [ -d "$OUT/run" ] && [ ! -f "$OUT/pretrained" ]; then
  echo "train-default: $OUT/run was trained from scratch (before the default became pretrained); move it aside" >&2
  exit 1
fi
mkdir -p "$OUT/evals"
# (curve.tsv, if there, is an earlier run's curve on raw features.)
CURVE="$OUT/curve-decoded.tsv"
CPU=$( (lscpu 2>/dev/null || true) | sed -n "s/^Model name:[[:space:]]*//p" | head -1)
resume_flag() { [ -f "$1/latest" ] && echo --resume || true; }
WITH_PERSON=${DUET_DEFAULT_PERSON:-0}
PERSON=(--no-person-embedding); [ "$WITH_PERSON" = 1 ] && PERSON=()
EMA=${DUET_DEFAULT_EMA:-0}
PATH_WEIGHT=${DUET_DEFAULT_PATH:-0}

[ -f "$DATA/manifest.json" ] || "$CLI" data synth --out "$DATA" "${SYNTH[@]}"
grep -q '"pair_frame": true' "$DATA/norm.json" || "$CLI" data normalize --data "$DATA"
[ -f "$ROLES" ] || "$CLI" label --data "$DATA" --out "$ROLES" --config small --steps 2000 $(resume_flag runs/table1/roles-run)
for kind in recognition consistency role; do
  [ -f "$EVALS/$kind/model.safetensors" ] || "$CLI" train-evaluator --data "$DATA" --kind "$kind" --seed 1 --config small --steps 3000 \
    --out "$EVALS/$kind" $(resume_flag "$EVALS/$kind")
done
# MC reads a committee of three consistency evaluators, training seeds 1 to 3 (README: "Evaluation").
for seed in 2 3; do
  name=consistency-seed$seed
  [ -f "$EVALS/$name/model.safetensors" ] || "$CLI" train-evaluator --data "$DATA" --kind consistency --seed "$seed" --config small \
    --steps 3000 --out "$EVALS/$name" $(resume_flag "$EVALS/$name")
done
# The solo model reads the interaction set's statistics (--norm), so its weights carry over.
# The committed solo model (weights/solo, made by these two commands and exported as F16) saves
# the 40 minutes of pretraining; without it the solo model is trained here.
if [ -n "${DUET_DEFAULT_FROM:-}" ]; then
  INIT=$DUET_DEFAULT_FROM
  # The start's hash, taken once: the export below may overwrite the file it names
  # (DUET_DEFAULT_FROM=weights/default/model.safetensors), and the card must say what it was.
  if [ -f "$INIT" ] && [ ! -f "$OUT/init.sha256" ]; then sha256sum "$INIT" | cut -c1-16 > "$OUT/init.sha256"; fi
  HASH=$(cat "$OUT/init.sha256" 2>/dev/null || true)
  START="the twin starts from \`$INIT\`${HASH:+ as it was when this run began (sha256 $HASH…)} (${DUET_DEFAULT_FROM_NOTE:-an earlier twin}), retrained with the labels above"
elif [ -f "$SOLO_WEIGHTS" ]; then
  INIT=$SOLO_WEIGHTS
else
  [ -f "$SOLO_DATA/manifest.json" ] || "$CLI" data synth-solo --out "$SOLO_DATA" "${SOLO[@]}"
  "$CLI" train --data "$SOLO_DATA" --arch solo --norm "$DATA" --config small --steps "$SOLO_STEPS" --batch "$BATCH" \
    --val-every 0 --ckpt-every 500 --out "$SOLO_RUN" $(resume_flag "$SOLO_RUN")
  INIT=$SOLO_RUN
fi
: "${START:=a \`solo\` model, $SOLO_STEPS steps of batch $BATCH on the single-person set (\`engine-cli data synth-solo --out $SOLO_DATA ${SOLO[*]}\`, in the interaction set's units); the twin starts from its weights (\`train --init $INIT\`; Table 1's twin+pretrained row)}"
touch "$OUT/pretrained"

# One row per evaluation: step, Accuracy, FID, MC, role accuracy (val split, fractions).
figures() {
  python3 -c 'import json,sys; r=json.load(open(sys.argv[1]))["rows"][1]; print(sys.argv[2], *("%.4f" % r[k]["mean"] for k in ("accuracy","fid","mc","role_accuracy")), sep="\t")' "$1" "$2"
}
[ -f "$CURVE" ] || printf "step\taccuracy\tfid\tmc\trole_accuracy\n" > "$CURVE"
echo "train-default: $CPU, $(nproc) cores; twin small from $INIT, lr $LR (the loaded tensors x $INIT_LR_SCALE)$( [ "$WITH_PERSON" = 1 ] && echo ", person embedding")$( [ "$EMA" != 0 ] && echo ", weight average $EMA")$( [ "$PATH_WEIGHT" != 0 ] && echo ", path weight $PATH_WEIGHT"), batch $BATCH, --cond-drop 0.1, val every $EVERY steps (DDIM 50, $SAMPLES items), at most $MAX steps"
step=$EVERY
while [ "$step" -le "$MAX" ]; do
  if ! grep -q "^$step	" "$CURVE"; then
    t0=$SECONDS
    "$CLI" train --data "$DATA" --arch twin --config small --labels "$ROLES" --init "$INIT" --lr "$LR" --init-lr-scale "$INIT_LR_SCALE" \
      "${PERSON[@]}" --ema "$EMA" --path-weight "$PATH_WEIGHT" --cond-drop 0.1 --steps "$step" --batch "$BATCH" --val-every 0 --ckpt-every 500 --out "$OUT/run" $(resume_flag "$OUT/run")
    echo "train to $step: $((SECONDS - t0)) s" >> "$OUT/times.txt"
    t0=$SECONDS
    "$CLI" eval --data "$DATA" --split val --evaluators "$EVALS" --checkpoint "$OUT/run/ckpt-$step" --runs 1 \
      --samples "$SAMPLES" --sampler ddim --steps 50 --reencode --out "$OUT/evals/step-$step-decoded" > /dev/null
    echo "eval at $step (decoded): $((SECONDS - t0)) s" >> "$OUT/times.txt"
    figures "$OUT/evals/step-$step-decoded.json" "$step" >> "$CURVE"
  fi
  # Stop after PATIENCE evaluations in a row without a new best FID or MC.
  verdict=$(python3 - "$CURVE" "$PATIENCE" <<'EOF'
import sys
rows = [l.split("\t") for l in open(sys.argv[1]).read().split("\n")[1:] if l]
best_fid, best_mc, since = float("inf"), -1.0, 0
for r in rows:
    fid, mc = float(r[2]), float(r[3])
    since = 0 if fid < best_fid or mc > best_mc else since + 1
    best_fid, best_mc = min(best_fid, fid), max(best_mc, mc)
print("stop" if since >= int(sys.argv[2]) else "go")
EOF
)
  [ "$verdict" = stop ] && { echo "train-default: $PATIENCE evaluations without a gain; stopping at $step"; STOPPED=1; break; }
  step=$((step + EVERY))
done
column -t "$CURVE"

# The best-FID and the best-MC checkpoint of the curve, scored again over RESCORE runs.
read -r by_fid by_mc < <(python3 -c '
import sys
rows = [l.split("\t") for l in open(sys.argv[1]).read().split("\n")[1:] if l]
print(min(rows, key=lambda r: float(r[2]))[0], max(rows, key=lambda r: float(r[3]))[0])' "$CURVE")
if [ "$by_fid" = "$by_mc" ]; then
  chosen=$by_fid; CHOICE="step $chosen had both the best FID and the best MC of the curve"
else
  RESCORED="$OUT/evals/rescore-$by_fid-$by_mc"
  [ -f "$RESCORED.json" ] || "$CLI" eval --data "$DATA" --split val --evaluators "$EVALS" --checkpoint "$OUT/run/ckpt-$by_fid" \
    --checkpoint "$OUT/run/ckpt-$by_mc" --runs "$RESCORE" --samples "$SAMPLES" --sampler ddim --steps 50 --reencode --out "$RESCORED" > /dev/null
  read -r chosen CHOICE < <(python3 -c '
import json, sys
f, m = json.load(open(sys.argv[1]))["rows"][1:3]
fid_worse = m["fid"]["mean"] - f["fid"]["mean"] > m["fid"]["half_width"] + f["fid"]["half_width"]
higher_mc = m["mc"]["mean"] > f["mc"]["mean"]
step = sys.argv[3] if higher_mc and not fid_worse else sys.argv[2]
figs = lambda r: "FID %.2f ± %.2f, MC %.1f ± %.1f%%" % (r["fid"]["mean"], r["fid"]["half_width"], 100 * r["mc"]["mean"], 100 * r["mc"]["half_width"])
print(step, "over %d runs, step %s (the best FID of the curve): %s; step %s (the best MC): %s" % (len(f["runs"]), sys.argv[2], figs(f), sys.argv[3], figs(m)))
' "$RESCORED.json" "$by_fid" "$by_mc")
fi
[ -n "${chosen:-}" ] || { echo "train-default: no checkpoint chosen from $CURVE" >&2; exit 1; }
echo "train-default: chose step $chosen ($CHOICE)"

# The chosen checkpoint as F16, scored again on val beside its F32 self; the role evaluator
# ships beside it (`role-swap` and the tests judge the roles with it).
mkdir -p "$WEIGHTS"
"$CLI" export --checkpoint "$OUT/run/ckpt-$chosen" --out "$WEIGHTS/model.safetensors" --f16
role_model="$EVALS/role/model.safetensors"
[ -f "$role_model" ] || role_model="$EVALS/role/$(cat "$EVALS/role/latest")/model.safetensors"
cp "$role_model" "$WEIGHTS/role-evaluator.safetensors"
"$CLI" role-swap --checkpoint "$WEIGHTS/model.safetensors" --seeds 10 | tee "$OUT/role-swap.txt"
"$CLI" eval --data "$DATA" --split val --evaluators "$EVALS" --checkpoint "$OUT/run/ckpt-$chosen" \
  --checkpoint "$WEIGHTS/model.safetensors" --runs 1 --samples "$SAMPLES" --sampler ddim --steps 50 --reencode --out "$OUT/final-val"
last=$(tail -1 "$CURVE" | cut -f1)
train_s=$(awk '/^train to/ {s += $(NF-1)} END {print s}' "$OUT/times.txt")
cat > "$WEIGHTS/README.md" <<EOF
# duet's default model

The twin denoiser (\`small\` config, x_0 prediction) that \`engine-cli sample\` uses without
\`--checkpoint\`, stored as F16 (\`engine-cli export --f16\`); the config, the feature statistics
(norm) and the condition-drop rate are in the safetensors metadata.

- Data: the default synthetic set (\`engine-cli data synth --out data/synth ${SYNTH[*]}\`, 26 classes),
  role pseudo-labels by PIT (\`engine-cli label\`, 5 annotated pairs per class).
- Start: $START.
- Training: \`scripts/train-default.sh\`: $chosen steps of batch $BATCH (of $last run), Adam lr $LR$( [ "$INIT_LR_SCALE" != 1 ] && echo " ($INIT_LR_SCALE x that for the tensors --init loaded)"),
  --cond-drop 0.1, state weight 1, velocity weight 10$( [ "$WITH_PERSON" = 1 ] && echo ", a person embedding (\`train\`'s default)")$( [ "$EMA" != 0 ] && echo ", the moving average of the weights (\`--ema $EMA\`)" || echo ", its last weights (\`--ema 0\`)")$( [ "$PATH_WEIGHT" != 0 ] && echo ", the root-path loss (\`--path-weight $PATH_WEIGHT\`)" || echo ", no root-path loss (\`--path-weight 0\`)"); $train_s s of training on $CPU ($(nproc) cores, CPU backend).
- Chosen on the val split (never test): every $EVERY steps, 1 run of $SAMPLES items, DDIM 50, until
  $PATIENCE evaluations in a row improved neither FID nor MC (or $MAX steps$( [ -z "${STOPPED:-}" ] && [ "$MAX" -lt 30000 ] && echo ": this run was cut at $MAX (DUET_DEFAULT_MAX) and resumes from there"));
  then the checkpoints with the curve's best FID and best MC scored again over $RESCORE runs, the one with
  the higher MC kept unless its FID is worse beyond both 95% intervals: $CHOICE.

Val curve (fractions; FID on the recognition evaluator's features; generated pairs decoded to joints
and encoded again, \`eval --reencode\`):

\`\`\`
$(column -t "$CURVE")
\`\`\`

The chosen checkpoint in F32 and as stored (F16), val split, decoded (\`--reencode\`):

$(sed -n '1,/^$/p' "$OUT/final-val.md")

Role control (\`engine-cli role-swap --seeds 10\`, DDIM 50): per asymmetric class, of 10 interactions
with the actor's sentence on person 1 and 10 with it on person 2, how many the role evaluator
(\`role-evaluator.safetensors\`, trained on the same set's true actor slots) finds acting as named:

\`\`\`
$(cat "$OUT/role-swap.txt")
\`\`\`
EOF
echo "train-default: wrote $WEIGHTS/model.safetensors and $WEIGHTS/README.md (checkpoint $chosen)"
