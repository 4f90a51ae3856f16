#!/usr/bin/env bash
# Install what a robot would (the torch-free runtime with OpenVINO: no torch, pybullet or ROS) into .venv, then
# detect what changed in the bundled example pair with the bundled default model. scripts/test.sh adds the
# development extras to the same .venv.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh openvino
mkdir -p out
# --min-area 100: regions under 100 pixels (0.15 % of the image) are specks at edges, not moved objects.
.venv/bin/rtd-edge infer examples/room_goal.png examples/room_cur.png --min-area 100 \
    -o out/mask.png --overlay out/overlay.png --json out/regions.json
