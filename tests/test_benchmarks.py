"""Each benchmark still runs against the library it measures (a smoke run: ``--quick``; its figures are not checked).

A benchmark that only runs by hand breaks silently when an API it calls changes; these runs are slow-marked
(they build real envs and train for seconds) and run in CI's slow pass.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]

# the benchmarks that need no artifact (detection_accuracy and qfix_pool_speed read a trained stage)
QUICK_RUNS = {
    "env_speed": ["--quick"],
    "fixation_speed": ["--quick", "--robots", ""],
    "seeds_vmap": ["--quick"],
    "touch_profile": ["--quick"],
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(QUICK_RUNS))
def test_the_benchmark_runs_and_prints_its_summary_line(name):
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONPATH": str(ROOT)}
    run = subprocess.run([sys.executable, str(ROOT / "benchmarks" / f"{name}.py"), *QUICK_RUNS[name]], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-4000:]
    last = run.stdout.strip().splitlines()[-1]
    assert last.startswith(f"{name}: "), last  # the one line a reader greps for
    assert all("=" in item for item in last.split()[1:]) and len(last.split()) > 1, last  # key=value figures
