#!/usr/bin/env bash
# How a bundled model is made from a training run (model_card/README.md):
#   bash scripts/ship_model.sh paper RUN/best.pt DATA    # int8 pair graph, calibrated on DATA
#   bash scripts/ship_model.sh small RUN/best.pt DATA    # float pair graph: int8 is no faster for it on
#                                                        # CPUs without VNNI, and float is exact
#   MAX_SHIFT=0.5 bash scripts/ship_model.sh ...         # the decision shift chosen among those up to 0.5:
#                                                        # larger ones mark more regions where nothing moved
# 1. the run's best checkpoint with its weights stored in float16 (runs/ship-NAME/NAME.pt, scratch), its
#    decision threshold chosen on DATA's valid split and folded into its classifier (rtd_edge.evaluation.decision;
#    the table in runs/ship-NAME/decision.json and the checkpoint's meta)
# 2. exported from those weights as a bundle: the pair graph, the float goal-caching graphs in float16
#    storage and the weight map that rebuilds the checkpoint from them, bit for bit (no .pt ships)
#    -> rtd_edge/bundled/STEM.onnx, STEM.goal.onnx, STEM.detect.onnx, STEM.weights.json
# 3. evaluated on the test split on each backend -> runs/ship-NAME/
set -euo pipefail
cd "$(dirname "$0")/.."
name=${1:?bundled model name (paper or small)}
best=${2:?training checkpoint (best.pt)}
data=${3:?dataset folder}
case "$name" in
    paper) stem=paper; pair=(--calib "$data") ;;
    small) stem=small; pair=(--bundle-pair float) ;;
    *) echo "ship_model.sh: unknown model $name (paper or small)" >&2; exit 2 ;;
esac
out=runs/ship-$name
rm -rf "$out/bundle"
mkdir -p "$out/bundle"
.venv/bin/python -m rtd_edge.evaluation.decision "$best" "$out/$name.pt" "$data/valid" "$out/decision.json" \
    ${MAX_SHIFT:+--at-most "$MAX_SHIFT"}
.venv/bin/rtd-edge export "$out/$name.pt" -o "$out/bundle/$stem.onnx" --bundle "${pair[@]}"
cp "$out"/bundle/"$stem".{onnx,goal.onnx,detect.onnx,weights.json} rtd_edge/bundled/
du -b rtd_edge/bundled/"$stem".*
# ONNX Runtime runs the pair graph as shipped (paper's in int8), OpenVINO the float graphs in float32
.venv/bin/rtd-edge eval --model "$name" --backend onnxruntime --data "$data" --split test \
    --json "$out/eval_onnxruntime.json" -o "$out/report_onnxruntime"
.venv/bin/rtd-edge eval --model "$name" --backend openvino --precision float32 --data "$data" --split test \
    --json "$out/eval_openvino.json" -o "$out/report_openvino"
