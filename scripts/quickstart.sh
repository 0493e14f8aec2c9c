#!/usr/bin/env bash
# Set up and run the main job with its laptop-CPU defaults: python recipes/touch.py
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/python recipes/touch.py "$@"
