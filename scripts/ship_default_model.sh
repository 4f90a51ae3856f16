#!/usr/bin/env bash
# How the bundled default model is made from a training run (see models/README.md):
#   bash scripts/ship_default_model.sh runs/paper_v1/best.pt data/sim_v1
# 1. the best checkpoint, stored in float16 -> rtd_edge/models/default.pt (weights to re-export from)
# 2. exported from those float16 weights as a bundle: the int8 pair graph calibrated on the dataset
#    -> rtd_edge/models/default.onnx, and the float goal-caching graphs in float16 storage
#    -> rtd_edge/models/default.goal.onnx, default.detect.onnx (what infer, eval and bench use by default)
# 3. evaluated on the test split on each backend -> runs/ship/
set -euo pipefail
cd "$(dirname "$0")/.."
best=${1:?training checkpoint (best.pt)}
data=${2:?dataset folder}
out=runs/ship
mkdir -p "$out/bundle" rtd_edge/models
.venv/bin/python - "$best" rtd_edge/models/default.pt <<'PY'
import sys
from rtd_edge.checkpoint import build_model, load_checkpoint, save_checkpoint
ckpt = load_checkpoint(sys.argv[1])
save_checkpoint(sys.argv[2], build_model(ckpt, sys.argv[1]), meta=ckpt.meta, half=True)
PY
.venv/bin/rtd-edge export rtd_edge/models/default.pt -o "$out/bundle/default.onnx" --bundle --calib "$data"
cp "$out"/bundle/default.onnx "$out"/bundle/default.goal.onnx "$out"/bundle/default.detect.onnx rtd_edge/models/
du -b rtd_edge/models/default.*
.venv/bin/rtd-edge eval --model rtd_edge/models/default.onnx --backend onnxruntime --data "$data" --split test \
    --json "$out/eval_int8.json" --report "$out/report_int8"
.venv/bin/rtd-edge eval --model rtd_edge/models/default.onnx --backend openvino --precision float32 --data "$data" \
    --split test --json "$out/eval_float.json" --report "$out/report_float"
