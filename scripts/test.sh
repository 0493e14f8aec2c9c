#!/usr/bin/env bash
# Set up (with test tools) and run the whole test suite: fast tests, then the marked slow
# learning checks. This is the README's test command and what CI runs.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh test
export MUJOCO_GL="${MUJOCO_GL:-egl}"
.venv/bin/python -m ruff check .
# one worker per core (pytest-xdist), at most 4: each worker holds its own torch, MuJoCo and renderers;
# loadgroup keeps a module marked xdist_group on one worker
workers=(-n "${PYTEST_WORKERS:-auto}" --maxprocesses=4 --dist loadgroup)
.venv/bin/python -m pytest -q -p no:cacheprovider "${workers[@]}"
set +e
.venv/bin/python -m pytest -q -p no:cacheprovider "${workers[@]}" -m slow
rc=$?
set -e
[ "$rc" -eq 0 ] || [ "$rc" -eq 5 ] || exit "$rc"  # 5: no slow test selected
