#!/usr/bin/env bash
# Create .venv and install rtd-edge into it, editable, with the extras named (default: dev, every extra and the
# test tools; scripts/demo.sh asks for openvino alone, what a robot installs). Idempotent: seconds when done before,
# and extras add to what .venv holds.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
EXTRAS=${1:-dev}
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install --quiet --disable-pip-version-check -e ".[$EXTRAS]"
