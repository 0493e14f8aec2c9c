"""Pixel envs in forked processes: they render (fork-safe GL defaults) or fail fast, never hang.

Each case runs in its own process group with a timeout, so a hang fails the test instead of
hanging CI, and the group is checked for survivors (orphaned workers) and killed at the end. The
three cases run at the same time (most of their time goes to imports and worker start-up): ≈ 20 s
in all on a 2-core machine.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

# one worker runs the module (pytest-xdist's loadgroup): the module-scoped cases start once, not per worker
pytestmark = pytest.mark.xdist_group("fork_safety")

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 90  # spawn takes ≈ 20 s on a loaded 2-core machine; a hang is cut off here

SCRIPT = textwrap.dedent('''
    """A parent that renders, then a ParallelEnv (and a bare fork) whose workers render."""
    import json, os, sys
    import stagewise_trl  # noqa: F401
    import torch
    from torchrl.envs import ParallelEnv
    from stagewise_trl.tasks import gl, make_env

    def child_renders(env, expected):
        """A bare os.fork() child renders with the env it inherited, closes it and exits normally."""
        read, write = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(read)
            try:
                same = bool(torch.equal(env.reset()["pixels_left"], expected))
                out = {"ok": same}
            except Exception as err:
                out = {"error": type(err).__name__, "message": str(err)}
            env.close()
            os.write(write, json.dumps(out).encode())
            os.close(write)
            sys.exit(0)  # a normal exit: atexit handlers (eglTerminate) run, and must not hang
        os.close(write)
        with os.fdopen(read) as fh:
            out = json.loads(fh.read() or "{}")
        _, status = os.waitpid(pid, 0)
        out["exit_status"] = status
        return out

    def main(method, workers):
        parent = make_env("object_fixation", image_size=16, seed=3)
        expected = parent.reset()["pixels_left"]  # the parent renders before it forks
        report = {"gl": gl.describe(), "bare_fork": child_renders(make_env("object_fixation", image_size=16,
                                                                           seed=3), expected)}
        print("GL " + json.dumps(report["gl"]), flush=True)  # before what may fail
        print("BARE " + json.dumps(report["bare_fork"]), flush=True)
        # a lambda, as in the issue: TorchRL's EnvCreator builds (and renders) one more env in the parent
        env = ParallelEnv(workers, lambda: make_env("object_fixation", image_size=16, seed=3), mp_start_method=method)
        try:
            td = env.reset()
            report["same_images"] = [bool(torch.equal(td["pixels_left"][i], expected)) for i in range(workers)]
            td = env.rand_step(td)
            report["stepped"] = list(td["next", "pixels_right"].shape)
        finally:
            env.close()
        parent.close()
        print("REPORT " + json.dumps(report), flush=True)

    if __name__ == "__main__":
        main(sys.argv[1], int(sys.argv[2]))
''')

# name: (start method, workers, extra environment). One spawned worker: each one imports torch and
# TorchRL anew (≈ 5 s of CPU), and one shows that a spawned worker renders after its parent did.
CASES = {
    "fork": ("fork", 2, {}),
    "spawn": ("spawn", 1, {}),
    # a user-set driver thread count: the parent's llvmpipe runs threads that a fork does not copy
    "fork_with_driver_threads": ("fork", 2, {"LP_NUM_THREADS": "2"}),
}


def _group_alive(pgid: int) -> bool:
    """Whether a live (not zombie) process of process group ``pgid`` exists."""
    try:
        os.killpg(pgid, 0)
    except (ProcessLookupError, PermissionError):  # none, or the id now belongs to another user's group
        return False
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            fields = stat.read_text().rsplit(")", 1)[1].split()  # after "pid (comm)": state, ppid, pgrp, ...
            if int(fields[2]) == pgid and fields[0] != "Z":
                return True
    return False


class _Run:
    def __init__(self, proc: subprocess.Popen, started: float):
        self.proc, self.started = proc, started
        self.result: tuple[int, str, str, float, bool] | None = None

    def wait(self) -> tuple[int, str, str, float, bool]:
        """(returncode, stdout, stderr, seconds, survivors): kills the whole group whatever happens."""
        if self.result is None:
            try:
                try:
                    out, err = self.proc.communicate(timeout=max(1.0, TIMEOUT_S - (time.monotonic() - self.started)))
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(self.proc.pid, signal.SIGKILL)
                    out, err = self.proc.communicate()
                    pytest.fail(f"hung: no result within {TIMEOUT_S} s\nstderr tail:\n{err[-3000:]}")
                seconds = time.monotonic() - self.started
                deadline = time.monotonic() + 5.0  # workers get a moment to exit after their parent
                while _group_alive(self.proc.pid) and time.monotonic() < deadline:
                    time.sleep(0.1)
                self.result = (self.proc.returncode, out, err, seconds, _group_alive(self.proc.pid))
            finally:
                if _group_alive(self.proc.pid):
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(self.proc.pid, signal.SIGKILL)
        return self.result


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Start every case at once (each in a new session, so a process group of its own)."""
    script = tmp_path_factory.mktemp("fork_safety") / "render_in_workers.py"
    script.write_text(SCRIPT)
    started = {}
    for name, (method, workers, extra_env) in CASES.items():
        env = {k: v for k, v in os.environ.items() if k not in ("LP_NUM_THREADS", "MESA_SHADER_CACHE_DISABLE")}
        env.update(MUJOCO_GL="egl", RL_WARNINGS="0", PYTHONPATH=os.pathsep.join(
            [str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])]), **extra_env)
        proc = subprocess.Popen([sys.executable, str(script), method, str(workers)], cwd=ROOT, env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        started[name] = _Run(proc, time.monotonic())
    yield started
    for run in started.values():  # a case whose test did not run (-k): still reaped and killed
        try:
            run.wait()
        except BaseException:  # noqa: B036 (pytest.fail of a hang: the group is killed already)
            pass


def _report(stdout: str, tag: str = "REPORT") -> dict:
    lines = [line for line in stdout.splitlines() if line.startswith(tag + " ")]
    assert lines, f"no {tag} line in the output:\n{stdout[-2000:]}"
    return json.loads(lines[-1][len(tag) + 1:])


def _software_gl(out: str) -> bool:
    """Whether the run's GL driver is Mesa's llvmpipe/softpipe (fork-safe here); others fail fast instead."""
    return (_report(out, "GL")["renderer"] or "").lower().startswith(("llvmpipe", "softpipe"))


def _assert_fails_fast(err: str) -> None:
    # the worker's error, then TorchRL's report of the dead worker, in the parent
    assert "RuntimeError: cannot render in process" in err and "mp_start_method='spawn'" in err, err[-4000:]
    # whichever worker fails first is reported (worker 0 or 1: a race between them)
    assert re.search(r"worker \d+ (dead|\(exit code)", err), err[-4000:]


@pytest.mark.parametrize("case", ["fork", "spawn"])
def test_pixel_env_renders_in_workers_after_the_parent_rendered(runs, case):
    code, out, err, seconds, survivors = runs[case].wait()
    assert not survivors, f"{case}: processes of the run outlived it (orphaned workers)"
    if case == "fork" and not _software_gl(out):  # e.g. NVIDIA's EGL: not known to survive a fork
        assert code != 0, "a fork after rendering with a hardware GL driver was not refused"
        _assert_fails_fast(err)
        return
    assert code == 0, f"{case}: exit {code} after {seconds:.1f} s\n{err[-4000:]}"
    report = _report(out)
    workers = CASES[case][1]
    assert report["same_images"] == [True] * workers  # the workers' images are the parent's, pixel for pixel
    assert report["stepped"] == [workers, 16, 16, 3]
    assert report["bare_fork"] == {"ok": True, "exit_status": 0}, report["bare_fork"]
    assert report["gl"]["env_at_import"] == {"LP_NUM_THREADS": "0", "MESA_SHADER_CACHE_DISABLE": "true"}
    assert report["gl"]["fork_hazard"] is None, report["gl"]


def test_fork_with_driver_threads_fails_fast_naming_spawn(runs):
    code, out, err, seconds, survivors = runs["fork_with_driver_threads"].wait()
    assert code != 0, f"the workers rendered although the parent's driver runs threads:\n{out[-2000:]}"
    _assert_fails_fast(err)
    if _software_gl(out):
        assert "runs threads ['llvmpipe-0', 'llvmpipe-1']" in err, err[-4000:]
    # a bare os.fork() child of the same parent: the same error, then a normal exit (no hang in atexit)
    bare = _report(out, "BARE")
    assert bare["error"] == "RuntimeError" and "mp_start_method='spawn'" in bare["message"], bare
    assert bare["exit_status"] == 0
    assert not survivors, "processes of the run outlived it (orphaned workers)"
