#!/usr/bin/env bash
# Set up a virtual environment with everything stagewise_trl needs (CPU only).
#   bash scripts/setup.sh            # library + recipes
#   bash scripts/setup.sh test       # + test tools
#   bash scripts/setup.sh test,bench # + benchmark extras (stable-baselines3)
#   bash scripts/setup.sh sweep      # + the Slurm launcher (hydra/launcher=submitit_slurm)
# torch is installed first and pinned: an unpinned torch pulled in by a dependency would
# download a multi-GB CUDA build instead of the CPU one. Which build is the user's choice:
#   TORCH_SPEC="torch==2.13.0" (default)  pip's choice: on a usual Linux machine the CUDA build
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu   the CPU-only build (PyTorch's CPU wheel index)
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cu126 a given CUDA build
set -euo pipefail
cd "$(dirname "$0")/.."
extras="${1:-}"
venv="${VENV:-.venv}"
python="${PYTHON:-python3}"

# Headless rendering needs EGL and Mesa (Debian: libegl1, libgl1-mesa-dri).
if ! ldconfig -p 2>/dev/null | grep -q "libEGL.so.1"; then
  if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libgl1-mesa-dri >/dev/null
  else
    echo "warning: libEGL not found; install libegl1 and libgl1-mesa-dri for headless rendering" >&2
  fi
fi

[ -x "$venv/bin/python" ] || "$python" -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip
torch_spec="${TORCH_SPEC:-torch==2.13.0}"
torch_args=()
[ -n "${TORCH_INDEX_URL:-}" ] && torch_args=(--index-url "$TORCH_INDEX_URL")
"$venv/bin/python" -m pip install -q "${torch_args[@]}" "$torch_spec"
spec="."
[ -n "$extras" ] && spec=".[$extras]"
"$venv/bin/python" -m pip install -q -c constraints.txt -e "$spec"
echo "stagewise_trl set up in $venv"
