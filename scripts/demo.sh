#!/usr/bin/env bash
# Install what a robot would (the torch-free runtime with OpenVINO: no torch, pybullet or ROS) into .venv, then
# detect what changed in the bundled example pair with the bundled default model. scripts/test.sh adds the
# development extras to the same .venv.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh openvino
mkdir -p out
# infer's default --min-area (20 pixels, the smallest target in the simulator's test split) drops the specks.
.venv/bin/rtd-edge infer examples/room_goal.png examples/room_cur.png \
    -o out/mask.png --overlay out/overlay.png --json out/regions.json
