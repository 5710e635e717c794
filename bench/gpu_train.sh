#!/usr/bin/env bash
# A GPU training burst of the lite checkpoint for a machine that reaches no package registry (the device machines:
# PyTorch preinstalled, no network), in one command of at most 10 minutes. It installs nothing from a registry: the
# project runs from this source tree (PYTHONPATH), and the few packages the machine lacks come as wheel files in
# $WHEELS (bench/gpu_wheels.txt, fetched by bench/gpu_fetch_wheels.sh), installed with pip --no-index into $SITE.
# Every import of the run is checked up front, and all that are missing are named, in seconds. Then it renders the
# training frames on every core, trains both stages under a wall-clock budget (calibbev train --time-budget), exports
# the fp16 weights and evaluates them through the engine's inference path on drift, sixdof and planar360.
#
#   OUT=DIR bash bench/gpu_train.sh [STAGE1_STEPS] [STAGE2_STEPS] [BATCH]
#
# Environment (defaults in brackets): OUT [runs/gpu-burst-out] the folder that comes back; DEVICE [auto: cuda when
# torch sees one, else cpu]; WHEELS [.whl]; SITE [/tmp/calibbev-site]; PYTHON [python3]; BUDGET_S [540] seconds for
# the whole burst, from start to the last file in $OUT; EVAL_RESERVE_S [110] of them kept for export, evaluation and
# plot; TRAIN_FRAMES [960] rendered training frames; VAL_FRAMES [48] held-out frames per validation; EVAL_FRAMES [100];
# PROTOCOLS [drift sixdof planar360] evaluated; RUN [runs/gpu-burst] the run folder (emptied first); CACHE
# [var/cache/gpu-burst] rendered frames, reused by a rerun on the same machine. The files of an earlier burst in $OUT
# are removed first.
#
# $OUT receives at most 7 files, no folders: model.pt (fp16, about 14 MiB), metrics.jsonl, config.json, eval.json
# (one entry per protocol), training_curve.png, burst.json (phases, steps reached, budget cuts, errors) and
# burst.log (everything printed). The model, metrics and config land right after training, so a burst stopped in
# its evaluation still returns them. docs/MODEL_CARD.md ("GPU burst") has the device call and the offline proof.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
T0=$SECONDS
S1=${1:-1500}
S2=${2:-500}
BATCH=${3:-16}
OUT=${OUT:-runs/gpu-burst-out}
RUN=${RUN:-runs/gpu-burst}
CACHE=${CACHE:-var/cache/gpu-burst}
WHEELS=${WHEELS:-.whl}
SITE=${SITE:-/tmp/calibbev-site}
PY=${PYTHON:-python3}
DEVICE=${DEVICE:-auto}
BUDGET_S=${BUDGET_S:-540}
EVAL_RESERVE_S=${EVAL_RESERVE_S:-110}
TRAIN_FRAMES=${TRAIN_FRAMES:-960}
VAL_FRAMES=${VAL_FRAMES:-48}
EVAL_FRAMES=${EVAL_FRAMES:-100}
PROTOCOLS=${PROTOCOLS:-drift sixdof planar360}
PROTOCOL=${PROTOCOL:-mix}  # the training perturbations (sixdof: the fleet checkpoint, no planar360 in its mix)
# real sets with a calibration mixed into the draws, space-separated data specs (docs/MODEL_CARD.md, "Sim-to-real"),
# e.g. REAL_DATA="kitti_raw:shared/data/real/kitti_raw_2011_09_26_seq" with that folder in the checkout's shared/
REAL_DATA=${REAL_DATA:-}
REAL_SHARE=${REAL_SHARE:-0.25}
# true: each training drive draws its own camera, LiDAR and timing model (docs/SIMULATOR.md, domain randomisation)
DOMAIN_RANDOMISATION=${DOMAIN_RANDOMISATION:-false}
CPUS=$(nproc)
# No registry, no cache: a pip that tried one would fail here anyway, after its timeouts.
export PIP_NO_INDEX=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONUNBUFFERED=1
mkdir -p "$OUT"
(cd "$OUT" && rm -f model.pt metrics.jsonl config.json eval.json training_curve.png burst.json burst.log)
rm -rf "$RUN"
exec > >(tee -a "$OUT/burst.log") 2>&1
TEE=$!
say() { echo "[burst $((SECONDS - T0)) s] $*"; }
PHASES=()
STAGE=start
mark() { PHASES+=(--phase "$1=$((SECONDS - T0))"); STAGE=$1; }
summary() { "$PY" bench/gpu_burst.py summary --run "$RUN" --out "$OUT" "${PHASES[@]}" --status "$1" || true; }
finish() {
  local rc=$?
  if [ "$rc" != 0 ]; then
    say "failed (exit $rc) after phase '$STAGE'"
    [ -d "$RUN" ] && summary "failed after $STAGE (exit $rc)"
  fi
  exec 1>&- 2>&-
  wait "$TEE" 2>/dev/null || true
  exit "$rc"
}
trap finish EXIT
say "host $(hostname), $CPUS CPUs, $("$PY" -V 2>&1); steps $S1 + $S2, batch $BATCH, budget $BUDGET_S s"

# 1. the carried wheels this interpreter lacks, from local files only
if ! WANT=$("$PY" bench/gpu_burst.py wheels "$WHEELS"); then
  say "stopped: see the wheels above"
  exit 3
fi
if [ -n "$WANT" ]; then
  mapfile -t FILES <<<"$WANT"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" "${FILES[@]}"
fi
export PYTHONPATH="$SITE:$ROOT${PYTHONPATH:+:$PYTHONPATH}"
mark wheels

# 2. every import of the run, and the device
if [ "$DEVICE" = auto ]; then
  DEVICE=$("$PY" -c 'import torch; print("cuda" if torch.cuda.is_available() else "cpu")' 2>/dev/null || echo cpu)
  [ "$DEVICE" = cuda ] || say "warning: torch sees no CUDA device; training on the CPU"
fi
if ! "$PY" bench/gpu_burst.py check --device "$DEVICE"; then
  say "stopped before training: the imports or the device above"
  exit 4
fi
mark check

# 3. render and train, inside what the budget leaves after evaluation
TRAIN_BUDGET=$((BUDGET_S - (SECONDS - T0) - EVAL_RESERVE_S))
if [ "$TRAIN_BUDGET" -lt 30 ]; then
  say "stopped: only $TRAIN_BUDGET s of BUDGET_S=$BUDGET_S left for training"
  exit 5
fi
LOADERS=$((CPUS > 2 ? (CPUS - 2 < 12 ? CPUS - 2 : 12) : 1))
VAL_EVERY=$((S1 / 5 > 1 ? S1 / 5 : 1))
REAL_ARGS=()
for spec in $REAL_DATA; do REAL_ARGS+=(--real-data "$spec"); done
[ -z "$REAL_DATA" ] || REAL_ARGS+=(--real-share "$REAL_SHARE")
say "training on $DEVICE for at most $TRAIN_BUDGET s (rendering included), $LOADERS loader processes"
"$PY" -m calibbev train --preset lite --data synthetic --protocol "$PROTOCOL" --out "$RUN" --device "$DEVICE" \
  --no-progress ${REAL_ARGS[@]+"${REAL_ARGS[@]}"} \
  --time-budget "$TRAIN_BUDGET" --set batch_size="$BATCH" \
  --set implicit.steps="$S1" --set explicit.steps="$S2" \
  --set implicit.lr_halve_every=$((S1 / 3 > 1 ? S1 / 3 : 1)) --set explicit.lr_halve_every=$((S2 / 2 > 1 ? S2 / 2 : 1)) \
  --set implicit.warmup_steps=$((S1 / 10 < 200 ? S1 / 10 + 1 : 200)) \
  --set explicit.warmup_steps=$((S2 / 10 < 200 ? S2 / 10 + 1 : 200)) --set curriculum_steps=$((S1 / 4)) \
  --set synthetic.workers="$CPUS" --set synthetic.train_frames="$TRAIN_FRAMES" \
  --set synthetic.domain_randomisation="$DOMAIN_RANDOMISATION" \
  --set synthetic.val_frames="$VAL_FRAMES" --set val_frames="$VAL_FRAMES" \
  --set synthetic.cache_dir="$CACHE" --set num_workers="$LOADERS" \
  --set val_every="$VAL_EVERY" --set ckpt_every="$VAL_EVERY" --set log_every=10
mark train
"$PY" -m calibbev model-export "$RUN/model.pt" --out "$OUT/model.pt"
cp "$RUN/metrics.jsonl" "$RUN/config.json" "$OUT/"
mark export
summary trained

# 4. evaluate the exported weights (what would ship) through the engine's inference path
for p in $PROTOCOLS; do
  "$PY" -m calibbev evaluate --checkpoint "$OUT/model.pt" --protocol "$p" --frames "$EVAL_FRAMES" --device "$DEVICE" \
    --cache-dir "$CACHE" --out "$RUN/eval-$p.json"
  mark "eval_$p"
  summary "evaluated $p"
done
"$PY" bench/plot_training.py "$OUT/metrics.jsonl" --out "$OUT/training_curve.png" --smooth 5
mark plot
summary "done"
size=$(stat -c %s "$OUT/model.pt")
[ "$size" -le $((16 * 1024 * 1024)) ] || say "warning: model.pt is $size bytes, over the 16 MiB a file may bring back"
say "done; in $OUT: $(cd "$OUT" && echo *)"
