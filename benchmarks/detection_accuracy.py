"""Pixel accuracy of the weakly supervised detectors against the simulator's true projections.

Draws fresh random scenes (env resets with a seed unrelated to the autoencoder's training data,
then ``--random_steps`` random camera actions) of stage 1 (object fixation: ``AnomalyDetector``) and stage 2 (hand fixation:
``DifferenceDetector``), runs the detectors exactly as the training envs do, and compares each
camera's detected position with ``privileged/<target>_px_<camera>``.

Scenes are drawn until ``--num_scenes`` of them show the target (unoccluded, in view) in at least
one camera. Camera views where the target is hidden or out of view are not dropped: they are
counted and reported separately, with how often the detector was (correctly) unsure on them.
The error statistics are over all views with the target visible, low-confidence ones included.

    .venv/bin/python benchmarks/detection_accuracy.py            # 300 scenes per stage
    .venv/bin/python benchmarks/detection_accuracy.py --quick    # 60 scenes per stage, < 1 min

Last line: ``detection_accuracy: object_median_px=.. object_p90_px=.. hand_median_px=.. hand_p90_px=..
images_per_s=..`` (images_per_s: detector throughput, both stages, rendering excluded).
"""

from __future__ import annotations

import argparse
import time

import torch

import stagewise_trl  # noqa: F401  (MUJOCO_GL default before mujoco loads)
from stagewise_trl.evaluation import score_detector
from stagewise_trl.models import load_autoencoder
from stagewise_trl.tasks import make_env
from stagewise_trl.tasks.scene import CAMERAS
from stagewise_trl.transforms import AnomalyDetector, DifferenceDetector


def draw_scenes(stage: str, target: str, num_scenes: int, image_size: int, seed: int, num_envs: int,
                max_resets: int, random_steps: int = 0, **options) -> tuple:
    """Scenes until ``num_scenes`` show the target in >= 1 camera; all drawn scenes are kept.

    A scene is a reset followed by ``random_steps`` random camera actions (the gazes a fixation
    policy goes through, including ones that lose the target).
    """
    env = make_env(stage, num_envs=num_envs, image_size=image_size, seed=seed, **options)
    tds, shown, resets = [], 0, 0
    while shown < num_scenes and resets < max_resets:
        if random_steps > 0:
            td = env.rollout(random_steps, break_when_any_done=False)[..., -1]["next"]
        else:
            td = env.reset()
        vis = torch.cat([td["privileged", f"{target}_visible_{c}"] for c in CAMERAS], -1)
        shown += int(vis.any(-1).sum())
        resets += 1
        tds.append(td.reshape(-1))
    env.close()
    return torch.cat(tds), shown


def report(name: str, r: dict) -> None:
    print(f"{name}: {r['scenes']} scenes drawn, {r['views']} camera views: {r['visible_views']} with the "
          f"target visible, {r['hidden_views']} hidden/out of view (reported, not in the error stats)")
    print(f"  visible: median {r['median']:.3f} px, p90 {r['p90']:.3f} px, <=2 px {100 * r['within_2px']:.1f} %, "
          f"low confidence {100 * r['visible_unsure']:.1f} % (median error of the sure ones "
          f"{r['visible_sure_median']:.3f} px)")
    print(f"  hidden/out of view: reported as sure in {100 * r['hidden_sure']:.1f} % "
          f"(the rest is flagged unsure, so FixationReward gives it the fallback)")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="60 scenes per stage")
    p.add_argument("--num_scenes", type=int, default=None, help="scenes with the target in view, per stage (300)")
    p.add_argument("--image_size", type=int, default=64)
    p.add_argument("--autoencoder", default="artifacts/autoencoder_64.pt", help="stage-0 artifact")
    p.add_argument("--seed", type=int, default=1_000_003, help="scene seed (fresh: not the AE's training seed)")
    p.add_argument("--num_envs", type=int, default=8)
    p.add_argument("--random_steps", type=int, default=5,
                   help="random camera actions after each reset (0: the reset's gaze only)")
    p.add_argument("--bandwidth", type=float, default=None, help="KDE bandwidth px (detector default)")
    p.add_argument("--min_confidence", type=float, default=0.5, help="FixationReward's threshold")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)  # the random camera actions come from torch's global generator
    n = args.num_scenes or (60 if args.quick else 300)
    kw = {} if args.bandwidth is None else {"bandwidth": args.bandwidth}

    ae = load_autoencoder(args.autoencoder, image_size=args.image_size)
    results, results_detectors = {}, {}
    for stage, target, detector in (("object_fixation", "object", AnomalyDetector(ae, **kw)),
                                    ("hand_fixation", "hand", DifferenceDetector(**kw))):
        t0 = time.perf_counter()
        data, shown = draw_scenes(stage, target, n, args.image_size, args.seed, args.num_envs,
                                  max_resets=10 * n, random_steps=args.random_steps)
        print(f"[{stage}] drew {data.shape[0]} scenes ({shown} show the {target}) in "
              f"{time.perf_counter() - t0:.1f} s")
        results[target] = score_detector(detector, data, target, args.min_confidence)
        results_detectors[target] = detector
        report(target, results[target])

    # no object at all: how often does the anomaly detector still claim one? (it should not)
    free, _ = draw_scenes("object_fixation", "object", 1, args.image_size, args.seed + 1, args.num_envs,
                          max_resets=max(1, n // args.num_envs), random_steps=args.random_steps, with_object=False)
    peak = results_detectors["object"].detect(free)
    sure = peak.confidence >= args.min_confidence
    print(f"object-free: {free.shape[0]} scenes, {sure.numel()} views: reported as sure in "
          f"{100 * sure.float().mean():.1f} % (median confidence {peak.confidence.median():.3f}, "
          f"peak mass p50/p90 {peak.mass.median():.2f}/{peak.mass.quantile(0.9):.2f}; "
          f"reference_mass {results_detectors['object'].reference_mass})")

    ips = sum(r["images"] for r in results.values()) / sum(r["seconds"] for r in results.values())
    o, h = results["object"], results["hand"]
    print(f"detection_accuracy: object_median_px={o['median']:.3f} object_p90_px={o['p90']:.3f} "
          f"hand_median_px={h['median']:.3f} hand_p90_px={h['p90']:.3f} images_per_s={ips:.1f}")


if __name__ == "__main__":
    main()
