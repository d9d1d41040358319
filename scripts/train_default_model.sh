#!/bin/sh
# Reproduces models/default.safetensors and the figures of MODEL_CARD.md (CPU, this 2-core machine).
#   sh scripts/train_default_model.sh [WORK_DIR]      (default /work/data; needs .venv: make test once)
set -eu
cd "$(dirname "$0")/.."
WORK=${1:-/work/data}
PY=.venv/bin/python
STEPS_3D=${STEPS_3D:-800}      # 3D-only stage
STEPS_2D=${STEPS_2D:-160}      # then both branches of the ablation continue this long
mkdir -p "$WORK"
# 1. Data: 32 training subjects x 2 poses (seed 1) and a held-out set of 6 x 2 (seed 2).
[ -f "$WORK/train/synth.json" ] || $PY -m core synth --out "$WORK/train" --subjects 32 --poses 2 --seed 1
[ -f "$WORK/test/synth.json" ] || $PY -m core synth --out "$WORK/test" --subjects 6 --poses 2 --seed 2
# 2. 3D stage (official preset, 4096 points per scan and step to fit a CPU time budget).
COMMON="--data $WORK/train --preset official --points-per-scan 4096 --batch-size 4 --seed 0"
$PY -m core train $COMMON --out "$WORK/run_3d" --steps "$STEPS_3D" --adversarial-from-epoch -1
# 3. Ablation: the same state continued with and without the 2D adversarial stage.
TOTAL=$((STEPS_3D + STEPS_2D))
for branch in adv no_adv; do
  mkdir -p "$WORK/run_$branch"
  cp "$WORK/run_3d/train_state.pt" "$WORK/run_$branch/train_state.pt"
done
$PY -m core train $COMMON --out "$WORK/run_adv" --resume --steps "$TOTAL" --adversarial-from-epoch 0 &
$PY -m core train $COMMON --out "$WORK/run_no_adv" --resume --steps "$TOTAL" --adversarial-from-epoch -1
wait
# 4. The shipped file: 4 dictionary entries + PCA statistics, int8.
$PY scripts/export_model.py "$WORK/run_adv/model.safetensors" models/default.safetensors --entries 4
# 5. Figures.
$PY scripts/plot_training.py --out docs/model_card/training_curves.png "$WORK/run_3d" "$WORK/run_adv" "$WORK/run_no_adv"
$PY scripts/render_samples.py --out docs/model_card/samples.png \
  --checkpoint "3D only=$WORK/run_no_adv/model.safetensors" --checkpoint "with 2D adversarial=$WORK/run_adv/model.safetensors"
