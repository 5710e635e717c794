#!/usr/bin/env bash
# GPU benchmark of the model presets (bf16 autocast) for a machine with CUDA. Run from the repository root after
# installing a CUDA build of torch (make venv TORCH_SPEC='torch==2.6.0' or similar).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
"$PY" - <<'PYEOF'
import torch
assert torch.cuda.is_available(), "no CUDA device visible to torch"
print(f"device: {torch.cuda.get_device_name(0)}, torch {torch.__version__}")
PYEOF
"$PY" bench/model.py --device cuda --bf16 --repeats 20
