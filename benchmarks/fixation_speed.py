"""Collection speed of the fixation stages (1 and 2): the frames a training collects, per second.

    python benchmarks/fixation_speed.py [--quick] [--autoencoder PATH]

What is timed is what stage 1 / stage 2 collect with: a TorchRL ``Collector`` over the stage's
training env (``stages.fixation.make_policy_env``: render both cameras, the detector on the full-size
images, the fixation reward, the downsampled policy images, privileged truths removed) driven by the
stage's own actor with its exploration noise. Collection only: no replay, no update.

Paths, alternated in repeats (the best repeat of each kept, the least disturbed by other processes):

* ``before``: the detector's peak search as it was (20 mean-shift steps, four tensor contractions
  each: ``_locate_peak_before`` below, kept verbatim as the baseline), its error-map opening by
  ``max_pool2d`` over the whole square (``_opening_before``), and the four parked object shapes
  drawn under the floor in every render; ``num_envs`` 4;
* ``after``: the library's path (two batched products per mean-shift step, each map stopping at
  1e-4 px; the opening as two 1-D passes of elementwise maxima; the parked shapes in a geom group
  the head cameras do not draw: the same positions and images), ``num_envs`` 4, the stages' default;
* ``robots=N``: the library's path with N robots per env call (reported, not the default: it changes
  a stage's schedule).

The autoencoder's weights do not change its cost: without ``--autoencoder`` an untrained one of the
stage-0 architecture is used. Last line: ``fixation_speed: object_ms_per_frame_before=<ms>
object_ms_per_frame_after=<ms> hand_ms_per_frame_before=<ms> hand_ms_per_frame_after=<ms>
collect_speedup_vs_before=<x>`` (the two stages' frames together: before's total time / after's).
"""

from __future__ import annotations

# mujoco picks its GL backend when it is first imported: stagewise_trl sets the headless default.
import stagewise_trl  # noqa: F401

# isort: split
import argparse
import contextlib
import time

import torch
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType

from stagewise_trl.exploration import make_exploration
from stagewise_trl.models import ConvAutoencoder
from stagewise_trl.stages.fixation import (
    HandFixationConfig,
    ObjectFixationConfig,
    build_networks,
    make_detector,
    make_policy_env,
)
from stagewise_trl.tasks import make_env, scene
from stagewise_trl.transforms import AnomalyDetector, detection
from stagewise_trl.transforms.detection import Peak, kde_density


def _locate_peak_before(error_map, bandwidth=2.0, iterations=20, reference_mass=4.0):
    """The peak search as the detectors ran it before (the baseline; same positions within 1e-4 px)."""
    e = error_map if error_map.is_floating_point() else error_map.float()
    lead, (h, w) = e.shape[:-2], e.shape[-2:]
    e = e.reshape(-1, h, w).clamp_min(0)
    idx = kde_density(e, bandwidth).flatten(1).argmax(1)
    y = torch.div(idx, w, rounding_mode="floor").to(e.dtype)
    x = (idx % w).to(e.dtype)
    rows = torch.arange(h, dtype=e.dtype)
    cols = torch.arange(w, dtype=e.dtype)
    tiny = torch.finfo(e.dtype).tiny

    def weights(x, y):
        return (torch.exp(-0.5 * ((cols - x[:, None]) / bandwidth) ** 2),
                torch.exp(-0.5 * ((rows - y[:, None]) / bandwidth) ** 2))

    for _ in range(iterations):
        wx, wy = weights(x, y)
        per_row = torch.einsum("nhw,nw->nh", e, wx)
        mass = (wy * per_row).sum(1)
        num_y = (wy * per_row * rows).sum(1)
        num_x = torch.einsum("nh,nhw,nw->n", wy, e, wx * cols)
        ok = mass > tiny
        safe = mass.clamp_min(tiny)
        x = torch.where(ok, num_x / safe, x)
        y = torch.where(ok, num_y / safe, y)
    wx, wy = weights(x, y)
    mass = torch.einsum("nh,nhw,nw->n", wy, e, wx)
    conf = mass ** 2 / (mass ** 2 + reference_mass ** 2)
    return Peak(torch.stack([x, y], -1).reshape(*lead, 2), conf.reshape(*lead, 1), mass.reshape(*lead, 1))


def _opening_before(error_map, radius):
    """The error-map opening as the detectors ran it before: max_pool2d over the whole square (same values)."""
    if radius <= 0:
        return error_map
    h, w = error_map.shape[-2:]
    k = 2 * radius + 1
    x = error_map.reshape(-1, 1, h, w)
    x = -torch.nn.functional.max_pool2d(-x, k, stride=1, padding=radius)
    return torch.nn.functional.max_pool2d(x, k, stride=1, padding=radius).reshape(error_map.shape)


@contextlib.contextmanager
def todays_path(before: bool):
    """While ``before``: the baseline's peak search and opening, and the parked shapes drawn (group 0)."""
    saved = detection.locate_peak, detection.opening, scene.PARKED_GEOM_GROUP
    if before:
        detection.locate_peak, detection.opening, scene.PARKED_GEOM_GROUP = _locate_peak_before, _opening_before, 0
    try:
        yield
    finally:
        detection.locate_peak, detection.opening, scene.PARKED_GEOM_GROUP = saved


def make_collection(target: str, num_envs: int, autoencoder: str | None):
    cfg = (ObjectFixationConfig if target == "object" else HandFixationConfig)(num_envs=num_envs)
    if target == "object" and autoencoder is None:
        detector = AnomalyDetector(ConvAutoencoder(image_size=cfg.image_size))
    else:
        detector = make_detector(cfg, autoencoder)
    env = make_policy_env(cfg, seed=0, detector=detector)
    spec = make_env(cfg.task, image_size=8).action_spec
    actor, _, _ = build_networks(cfg, spec, detector)
    policy = TensorDictSequential(actor, make_exploration(spec, cfg.noise_sigma, seed=1))
    return env, policy


def ms_per_frame(env, policy, frames: int) -> float:
    """Wall ms per robot-step of a Collector over ``env`` (its first batch, which warms up, not timed)."""
    batch = env.batch_size.numel() * 30  # one 30-step episode of every robot, as a stage collects
    collector = Collector(env, policy, frames_per_batch=batch, total_frames=batch * (1 + -(-frames // batch)),
                          exploration_type=ExplorationType.RANDOM, auto_register_policy_transforms=False)
    it = iter(collector)
    next(it)
    start = time.perf_counter()
    n = 0
    for data in it:
        n += data.numel()
    elapsed = time.perf_counter() - start
    collector.shutdown()
    return elapsed / n * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and repeats (a smoke run)")
    parser.add_argument("--autoencoder", default=None, help="a stage-0 artifact (default: an untrained one)")
    parser.add_argument("--robots", default="8,16", help="more robots per call to report (comma-separated)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    frames, repeats = (240, 1) if args.quick else (1200, 3)
    extra = [int(n) for n in args.robots.split(",") if n]
    results: dict[str, dict[str, float]] = {}
    for target in ("object", "hand"):
        envs = {4: make_collection(target, 4, args.autoencoder)}
        envs.update({n: make_collection(target, n, args.autoencoder) for n in extra})
        best: dict[str, float] = {}
        for _ in range(repeats):
            for name, before, robots in [("before", True, 4), ("after", False, 4),
                                         *((f"robots={n}", False, n) for n in extra)]:
                with todays_path(before):  # the groups are set at each reset, i.e. each episode
                    ms = ms_per_frame(*envs[robots], frames)
                best[name] = min(best.get(name, float("inf")), ms)
        for env, _ in envs.values():
            env.close()
        results[target] = best
        row = "  ".join(f"{k} {v:.2f} ms" for k, v in best.items())
        print(f"{target}_fixation: {row}  (per frame, best of {repeats}; after/before {best['after'] / best['before']:.2f})")
    total_before = sum(r["before"] for r in results.values())
    total_after = sum(r["after"] for r in results.values())
    print(f"fixation_speed: object_ms_per_frame_before={results['object']['before']:.3f} "
          f"object_ms_per_frame_after={results['object']['after']:.3f} "
          f"hand_ms_per_frame_before={results['hand']['before']:.3f} "
          f"hand_ms_per_frame_after={results['hand']['after']:.3f} "
          f"collect_speedup_vs_before={total_before / total_after:.2f}")


if __name__ == "__main__":
    main()
