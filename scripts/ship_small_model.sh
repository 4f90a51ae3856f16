#!/usr/bin/env bash
# How the bundled small (edge) model is made from a training run (see models/README.md, "small"):
#   bash scripts/ship_small_model.sh ~/rtd-work/runs/small-distill/best.pt ~/rtd-work/data
# 1. the best checkpoint, stored in float16 -> rtd_edge/models/small.pt (weights to re-export from)
# 2. exported from those float16 weights as a bundle with a float pair graph (no int8: it is no faster
#    on CPUs without VNNI, and exact): small.onnx, small.goal.onnx, small.detect.onnx in float16 storage
# 3. evaluated on the test split on each backend -> runs/ship-small/
set -euo pipefail
cd "$(dirname "$0")/.."
best=${1:?training checkpoint (best.pt)}
data=${2:?dataset folder}
out=runs/ship-small
mkdir -p "$out/bundle" rtd_edge/models
.venv/bin/python - "$best" rtd_edge/models/small.pt <<'PY'
import sys
from rtd_edge.checkpoint import build_model, load_checkpoint, save_checkpoint
ckpt = load_checkpoint(sys.argv[1])
save_checkpoint(sys.argv[2], build_model(ckpt, sys.argv[1]), meta=ckpt.meta, half=True)
PY
rm -f "$out"/bundle/small.*
.venv/bin/rtd-edge export rtd_edge/models/small.pt -o "$out/bundle/small.onnx" --bundle --bundle-pair float
cp "$out"/bundle/small.onnx "$out"/bundle/small.goal.onnx "$out"/bundle/small.detect.onnx rtd_edge/models/
du -b rtd_edge/models/small.*
for backend in onnxruntime openvino; do
    .venv/bin/rtd-edge eval --model small --backend "$backend" --precision float32 --data "$data" --split test \
        --json "$out/eval_$backend.json" -o "$out/report_$backend"
done
