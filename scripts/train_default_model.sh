#!/bin/sh
# Reproduces models/default.safetensors and the figures of MODEL_CARD.md (CPU, this 2-core machine).
#   sh scripts/train_default_model.sh [WORK_DIR]      (default /work/data; needs .venv: make test once)
set -eu
cd "$(dirname "$0")/.."
WORK=${1:-/work/data}
PY=.venv/bin/python
STEPS_BASE=${STEPS_BASE:-219}  # base stage (the shipped run: 219 steps, ~13.7 epochs)
STEPS_MORE=${STEPS_MORE:-32}   # then both branches of the ablation continue this long
DECAY_FROM=${DECAY_FROM:-4350} # then the branch with the 2D stage continues at constant rates to here,
HALF_LIFE=${HALF_LIFE:-400}    # then every learning rate halves each HALF_LIFE steps
STEPS_LONG=${STEPS_LONG:-5950} # up to this step (shipped)
mkdir -p "$WORK"
# 1. Data: 32 training subjects x 2 poses (seed 1) and a held-out set of 6 x 2 (seed 2).
[ -f "$WORK/train/synth.json" ] || $PY -m core synth --out "$WORK/train" --subjects 32 --poses 2 --seed 1
[ -f "$WORK/test/synth.json" ] || $PY -m core synth --out "$WORK/test" --subjects 6 --poses 2 --seed 2
# 2. Base stage: official preset (its 2D stage starts at epoch 10), 4096 points per scan and
#    step to fit a CPU time budget.
COMMON="--data $WORK/train --points-per-scan 4096 --batch-size 4 --seed 0"
# A rerun (after a failure or Ctrl-C) continues each stage from its saved state and skips a
# stage already at its step (train refuses a --resume that would train nothing).
step_of() { $PY -c 'import sys, torch; print(torch.load(sys.argv[1], weights_only=False)["step"])' "$1/train_state.pt"; }
train_to() {  # train_to STEPS RUN [options]: train RUN up to STEPS steps in all
  steps=$1 run=$2
  shift 2
  if [ -f "$run/train_state.pt" ]; then
    done_steps=$(step_of "$run")  # a state that cannot be read stops the script (set -e)
    [ "$done_steps" -lt "$steps" ] || return 0
    set -- --resume "$@"  # with the run's saved options: a --preset would reset those not given here
  else
    set -- --preset official "$@"
  fi
  $PY -m core train $COMMON --out "$run" --steps "$steps" "$@"
}
train_to "$STEPS_BASE" "$WORK/run_base"
# 3. Ablation: the same state continued with the 2D stage (every 4th step) and without it.
TOTAL=$((STEPS_BASE + STEPS_MORE))
for branch in adv no_adv; do
  mkdir -p "$WORK/run_$branch"
  [ -f "$WORK/run_$branch/train_state.pt" ] || cp "$WORK/run_base/train_state.pt" "$WORK/run_$branch/train_state.pt"
done
train_to "$TOTAL" "$WORK/run_adv" --adversarial-from-epoch 0 &
adv=$!
train_to "$TOTAL" "$WORK/run_no_adv" --adversarial-from-epoch -1
wait "$adv"  # a failed branch stops the script (a bare wait returns 0)
# 4. Long stage: the branch with the 2D stage continued (same preset and options), with a
#    learning-rate decay at its end.
mkdir -p "$WORK/run_long"
[ -f "$WORK/run_long/train_state.pt" ] || cp "$WORK/run_adv/train_state.pt" "$WORK/run_adv/log.csv" "$WORK/run_long/"
train_to "$STEPS_LONG" "$WORK/run_long" --lr-decay-from-step "$DECAY_FROM" --lr-half-life-steps "$HALF_LIFE"
# 5. The shipped file: 3 dictionary entries + PCA statistics, int8.
$PY scripts/export_model.py "$WORK/run_long/model.safetensors" models/default.safetensors --entries 3
# 6. Figures.
$PY scripts/plot_training.py --window 15 --out docs/model_card/training_curves.png "$WORK/run_base" "$WORK/run_adv" "$WORK/run_no_adv" "$WORK/run_long"
$PY scripts/render_samples.py --out docs/model_card/samples.png --seeds 1 2 3 \
  --checkpoint "without 2D stage=$WORK/run_no_adv/model.safetensors" --checkpoint "with 2D stage=$WORK/run_adv/model.safetensors"
# 7. Held-out fitting metrics (docs/EVALUATION.md) with the shipped model (default fit and grid).
$PY -m core evaluate --data "$WORK/test" --checkpoint models/default.safetensors --scans 5 \
  --table docs/EVALUATION.md --json docs/model_card/evaluation.json
