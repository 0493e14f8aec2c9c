"""OpenGL for the head cameras: where renderers are made, and what happens across ``fork()``.

**The problem (measured).** With Mesa's llvmpipe (the headless CPU driver behind ``MUJOCO_GL=egl``
here: Mesa 22.3, LLVM 15), a process forked after its parent created a GL context hangs for ever
on a futex at its first render: llvmpipe rasterises on worker threads (``llvmpipe-0``, ...) and
Mesa writes its shader cache from another (``python:disk$0``), all started with the first
context, and ``fork()`` copies only the calling thread, so the child waits on threads that do not
exist. A fresh context in the child does not help (it shares the process's one EGL display, and
its screen), and ``eglTerminate`` + re-initialising hangs as well. TorchRL meets this whenever a
``ParallelEnv(..., mp_start_method="fork")`` is given a lambda: its ``EnvCreator`` builds one env
in the parent to read the specs, and our envs render at reset.

**What this module does.**

1. *Fork-safe defaults.* Imported before dm_control (``tasks/common.py`` imports it first, and
   dm_control initialises its EGL display when it is imported), it sets ``LP_NUM_THREADS=0``
   (llvmpipe rasterises on the calling thread) and ``MESA_SHADER_CACHE_DISABLE=true`` (no cache
   writer thread) unless they are set already. Then the driver runs no thread, and a forked child
   renders with the state it inherited, and exits, normally. Cost, measured on 2 cores: none in
   throughput (476 vs 482 stereo pairs/s at 64 px, 341 vs 349 at 128 px: a 64-px image is a single
   llvmpipe tile, which one thread renders anyway), ≈ +120 ms once per process (shaders are
   compiled instead of read from the disk cache). Values set by the user are kept.
2. *Fail fast otherwise.* When the first context is made (:func:`new_renderer`) it records the
   driver (``GL_RENDERER``) and the threads the context started; a hook run at every ``fork()``
   decides whether the child can render: yes if no GL context exists yet, or if the driver is
   Mesa's llvmpipe/softpipe and runs no thread; no for any other driver (not known to survive a
   fork) or when driver threads run (e.g. ``LP_NUM_THREADS`` set by the user, or dm_control
   imported and rendering before ``stagewise_trl.tasks``). In a child that cannot render, the first
   render raises a ``RuntimeError`` naming the fix (``mp_start_method="spawn"``) instead of hanging,
   and the renderers it inherited are disarmed: closing or collecting them makes no GL call (that
   too can hang).
"""

from __future__ import annotations

import ctypes
import os
import sys
import weakref
from typing import Any

import mujoco

# Driver settings under which a forked child can render (Mesa's software drivers); see above.
FORK_SAFE_ENV = {"LP_NUM_THREADS": "0", "MESA_SHADER_CACHE_DISABLE": "true"}
SOFTWARE_RENDERERS = ("llvmpipe", "softpipe")  # Mesa's CPU drivers: process memory only, no device state
HEADLESS_BACKENDS = ("egl", "osmesa")  # MUJOCO_GL values under which Mesa's software driver is the usual one


def _display_may_exist() -> bool:
    """Whether a GL display (and so the driver's screen, which reads LP_NUM_THREADS) may already exist."""
    if any(name.startswith("dm_control._render.pyopengl.") for name in sys.modules):
        return True  # dm_control initialises its EGL display when it is imported
    egl = sys.modules.get("mujoco.egl")
    return getattr(egl, "EGL_DISPLAY", None) is not None


def _apply_fork_safe_defaults() -> tuple[bool, dict[str, str | None]]:
    if os.environ.get("MUJOCO_GL", "").strip().lower() in HEADLESS_BACKENDS:
        for key, value in FORK_SAFE_ENV.items():
            os.environ.setdefault(key, value)
    in_time = not _display_may_exist()
    return in_time, {key: os.environ.get(key) for key in FORK_SAFE_ENV}


# Whether the defaults were in the environment before any GL display existed, and their values then.
DEFAULTS_IN_TIME, ENV_AT_IMPORT = _apply_fork_safe_defaults()


def _threads() -> dict[int, str] | None:
    """Thread id → name of this process's threads (Linux), or None where /proc cannot tell."""
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return None
    out = {}
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/comm") as fh:
                out[int(tid)] = fh.read().strip()
        except OSError:  # the thread ended meanwhile
            pass
    return out


def _is_driver_thread(name: str) -> bool:
    # The names of the Mesa threads seen here (measured): llvmpipe's rasterisers ("llvmpipe-0", ...)
    # and the shader-cache writer ("python:disk$0", "<process name>:disk$<n>").
    return name.startswith("llvmpipe-") or ":disk$" in name


class _GLRecord:
    """What the first GL context of this process lineage showed."""

    def __init__(self, renderer: str, new_threads: dict[int, str] | None, earlier_gl: bool):
        self.pid = os.getpid()
        self.renderer = renderer
        self.new_threads = new_threads  # threads the first context started (None: could not tell)
        self.earlier_gl = earlier_gl  # another library had already made a GL context

    def fork_hazard(self) -> str | None:
        """Why a child forked now could not render, or None when it can."""
        if not self.renderer.lower().startswith(SOFTWARE_RENDERERS):
            return (f"its GL driver ({self.renderer!r}) is not one of Mesa's software drivers "
                    f"({', '.join(SOFTWARE_RENDERERS)}), whose state is known to survive fork()")
        if self.new_threads is None:
            return "this platform does not list threads (/proc), so the GL driver's threads cannot be ruled out"
        if self.new_threads:
            return (f"its GL driver ({self.renderer!r}) runs threads {sorted(set(self.new_threads.values()))}, "
                    f"which fork() does not copy")
        return None


_record: _GLRecord | None = None
_inherited_hazard: str | None = None  # set in a forked child that must not render, with the reason
_parent_pid: int | None = None
_abandoned: list[Any] = []  # GL objects inherited by such a child: kept, never freed (see abandon)
_live: weakref.WeakSet = weakref.WeakSet()  # the renderers new_renderer made (a child inherits them)


def _renderer_string() -> str:
    try:
        from OpenGL import GL

        value = GL.glGetString(GL.GL_RENDERER)
    except Exception:  # no PyOpenGL for this platform, or no current context
        return "unknown"
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value or "unknown")


def fork_hazard() -> str | None:
    """Why a child forked from this process now could not render (None: it can, or it renders nothing yet)."""
    threads = _threads()
    driver = sorted({name for name in (threads or {}).values() if _is_driver_thread(name)})
    if driver:
        return f"its GL driver runs threads {driver}, which fork() does not copy"
    if _record is not None:
        return _record.fork_hazard()
    egl = sys.modules.get("mujoco.egl")
    if getattr(egl, "EGL_DISPLAY", None) is not None:
        return "a GL context was made outside stagewise_trl, and its driver could not be checked"
    return None


def _before_fork() -> None:
    global _pending_hazard
    try:
        _pending_hazard = _inherited_hazard or fork_hazard()
    except Exception as err:  # never break a fork: a child that cannot tell must not render
        _pending_hazard = f"the GL state could not be checked ({type(err).__name__}: {err})"


def _after_fork_in_child() -> None:
    global _inherited_hazard, _parent_pid
    if _pending_hazard is not None:
        _inherited_hazard = _pending_hazard
        _parent_pid = os.getppid()
        for renderer in list(_live):  # before anything (the garbage collector included) frees one
            abandon(renderer)


_pending_hazard: str | None = None
os.register_at_fork(before=_before_fork, after_in_child=_after_fork_in_child)


def check_can_render() -> None:
    """Raise a ``RuntimeError`` naming the fix in a forked child whose inherited GL state would hang."""
    if _inherited_hazard is None:
        return
    hint = ""
    if _record is not None and _record.renderer.lower().startswith(SOFTWARE_RENDERERS):
        hint = (f" (With Mesa's {_record.renderer.split()[0]}, a forked child can render when "
                + " and ".join(f"{k}={v}" for k, v in FORK_SAFE_ENV.items())
                + " are in the environment before any GL display exists: stagewise_trl.tasks sets them"
                  " when imported before dm_control, unless they are set already.)")
    raise RuntimeError(
        f"cannot render in process {os.getpid()}: it was forked from process {_parent_pid} after that process "
        f"had made an OpenGL context, and {_inherited_hazard}; a render here would hang forever. Start "
        f"processes that render with the 'spawn' method: ParallelEnv(n, make_env_fn, mp_start_method='spawn'), "
        f"multiprocessing.get_context('spawn'), or torch.multiprocessing.set_start_method('spawn'); or build "
        f"and render the envs only in the child processes, never in the parent before it forks (TorchRL's "
        f"EnvCreator, which ParallelEnv wraps a lambda in, builds one env in the parent).{hint}")


def new_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
    """A ``mujoco.Renderer``, after :func:`check_can_render`; the first one records the GL driver."""
    global _record
    check_can_render()
    if _record is not None:
        renderer = mujoco.Renderer(model, height=height, width=width)
        _live.add(renderer)
        return renderer
    egl = sys.modules.get("mujoco.egl")
    earlier_gl = getattr(egl, "EGL_DISPLAY", None) is not None
    before = _threads()
    renderer = mujoco.Renderer(model, height=height, width=width)  # its context is current now
    after = _threads()
    new = None if before is None or after is None else {t: n for t, n in after.items() if t not in before}
    _record = _GLRecord(_renderer_string(), new, earlier_gl)
    _live.add(renderer)
    return renderer


def abandon(renderer: mujoco.Renderer) -> None:
    """Disarm a renderer inherited across an unsafe fork: freeing its GL state can hang as well
    (measured: the child then hangs at exit). Its context and buffers are detached and kept alive
    for ever, so that neither ``close()`` nor a destructor makes a GL call."""
    kept = [renderer]
    for name in ("_mjr_context", "_gl_context"):
        obj = getattr(renderer, name, None)
        if obj is not None:
            kept.append(obj)
            setattr(renderer, name, None)  # Renderer.close() and __del__ then make no GL call
    for obj in kept:  # one reference more, never released: not even the interpreter's shutdown frees them
        ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
    _abandoned.extend(kept)


def describe() -> dict[str, Any]:
    """The GL state as this module sees it (for bug reports and tests)."""
    return {"pid": os.getpid(), "defaults_in_time": DEFAULTS_IN_TIME, "env_at_import": dict(ENV_AT_IMPORT),
            "renderer": None if _record is None else _record.renderer,
            "first_context_threads": None if _record is None or _record.new_threads is None
            else sorted(_record.new_threads.values()),
            "earlier_gl": None if _record is None else _record.earlier_gl,
            "fork_hazard": fork_hazard(), "inherited_hazard": _inherited_hazard}
