#!/usr/bin/env bash
# How the bundled default model is made from a training run (see models/README.md):
#   bash scripts/ship_default_model.sh runs/paper_v1/best.pt data/sim_v1
# 1. the best checkpoint, stored in float16 -> rtd_edge/models/default.pt (weights to re-export from)
# 2. exported to ONNX from those float16 weights, then int8 calibrated on the dataset
#    -> rtd_edge/models/default.onnx (what infer, eval and bench use by default)
# 3. both evaluated on the test split, and benchmarked -> runs/ship/
set -euo pipefail
cd "$(dirname "$0")/.."
best=${1:?training checkpoint (best.pt)}
data=${2:?dataset folder}
out=runs/ship
mkdir -p "$out" rtd_edge/models
.venv/bin/python - "$best" rtd_edge/models/default.pt <<'PY'
import sys
from rtd_edge.checkpoint import build_model, load_checkpoint, save_checkpoint
ckpt = load_checkpoint(sys.argv[1])
save_checkpoint(sys.argv[2], build_model(ckpt, sys.argv[1]), meta=ckpt.meta, half=True)
PY
.venv/bin/rtd-edge export rtd_edge/models/default.pt -o "$out/float.onnx" --int8 --calib "$data"
cp "$out/float.int8.onnx" rtd_edge/models/default.onnx
du -b rtd_edge/models/default.pt rtd_edge/models/default.onnx
.venv/bin/rtd-edge eval --model rtd_edge/models/default.onnx --data "$data" --split test \
    --json "$out/eval_int8.json" --report "$out/report_int8"
.venv/bin/rtd-edge eval --model "$out/float.onnx" --data "$data" --split test \
    --json "$out/eval_float.json" --report "$out/report_float"
