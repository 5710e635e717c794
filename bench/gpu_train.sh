#!/usr/bin/env bash
# A short GPU training burst for the default (lite) checkpoint, sized for a 15-minute device lease:
# render the synthetic training set with every CPU core, train both stages with bf16 autocast, evaluate, and copy the
# weights and logs to $OUT (the device tool brings $OUT back). Run from the repository root on the device machine:
#
#   OUT=/path/to/out bash bench/gpu_train.sh [STAGE1_STEPS] [STAGE2_STEPS] [BATCH]
#
# It installs torch if the machine has none (TORCH_SPEC, default torch==2.13.0 from the registry) and the project.
set -euo pipefail
cd "$(dirname "$0")/.."
S1=${1:-3000}
S2=${2:-1000}
BATCH=${3:-16}
OUT=${OUT:-runs/gpu-burst-out}
WORKERS=$(nproc)
PY=${PYTHON:-python3}
if ! "$PY" -c "import calibbev, torch" 2>/dev/null; then
  "$PY" -m venv .venv-gpu && PY=.venv-gpu/bin/python
  "$PY" -m pip install -q "${TORCH_SPEC:-torch==2.13.0}" && "$PY" -m pip install -q -e .
fi
"$PY" -c "import torch; assert torch.cuda.is_available(); print(torch.cuda.get_device_name(0))"
RUN=runs/gpu-burst
mkdir -p "$OUT"
"$PY" -m calibbev train --preset lite --data synthetic --protocol mix --out "$RUN" --device cuda --no-progress \
  --set batch_size="$BATCH" --set implicit.steps="$S1" --set explicit.steps="$S2" \
  --set implicit.lr_halve_every=$((S1 / 3)) --set explicit.lr_halve_every=$((S2 / 2)) \
  --set curriculum_steps=$((S1 / 4)) --set synthetic.workers="$WORKERS" --set num_workers=4 \
  --set ckpt_every=500 --set val_every=500 2>&1 | tee "$OUT/train.log"
cp "$RUN/model.pt" "$RUN/metrics.jsonl" "$RUN/config.json" "$OUT/"
for p in drift sixdof planar360; do
  "$PY" -m calibbev evaluate --checkpoint "$RUN/model.pt" --protocol "$p" --frames 100 --device cuda --json \
    --histogram "$OUT/errors-$p.png" > "$OUT/eval-$p.json"
done
