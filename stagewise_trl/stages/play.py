"""Replaying a trained policy: noise-free episodes of a stage-3 run or of a fixation stage, and a video.

``play_touch(run_dir)`` reads the run's ``results.json`` (its configuration and ball plan), loads the
best or the last policy from ``<run_dir>/train``, tests it on the run's held-out test scenes and
records a video; ``play_fixation(artifact)`` does the same for a stage-1/2 artifact. What
``recipes/play.py`` runs, in the spirit of RL-Zoo's ``enjoy.py``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import ExplorationType, set_exploration_type

from stagewise_trl.artifacts import ArtifactError, load_artifact
from stagewise_trl.config import from_dict
from stagewise_trl.evaluation import touch_test
from stagewise_trl.models import make_touch_actor
from stagewise_trl.stages.fixation import (
    ARTIFACT_KIND,
    HandFixationConfig,
    ObjectFixationConfig,
    evaluate_fixation,
    fixation_detector,
    load_fixation_policy,
)
from stagewise_trl.tasks import make_env
from stagewise_trl.tasks.touch import EVENT_FLAGS
from stagewise_trl.trainer import load_policy

__all__ = ["POLICIES", "play_touch", "play_fixation"]

POLICIES = ("best", "last")


def _touch_run(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "results.json"
    if not path.is_file():
        found = sorted(p.name for p in run_dir.iterdir()) if run_dir.is_dir() else None
        raise FileNotFoundError(f"{run_dir} is not a finished stage-3 run: expected results.json (and train/"
                                f"best_policy.pt or last_policy.pt) there; "
                                + (f"it holds {found}" if found is not None else "the folder does not exist"))
    return json.loads(path.read_text())


def play_touch(run_dir: str | Path, *, episodes: int = 20, policy: str = "best", video: str | Path | None = None,
               seed: int = 123) -> dict[str, Any]:
    """Test a stage-3 run's policy on ``episodes`` noise-free episodes of its test scenes (and record a video)."""
    from stagewise_trl.stages.touch import BallPlan, TouchConfig

    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; valid: {', '.join(POLICIES)}")
    run_dir = Path(run_dir)
    results = _touch_run(run_dir)
    cfg = from_dict(TouchConfig, results["config"])
    q_fix = results.get("q_fix")
    q_fix = {k: torch.tensor(v) for k, v in q_fix.items()} if isinstance(q_fix, dict) else torch.tensor(q_fix)
    plan = BallPlan.of(cfg, q_fix)
    options = {**cfg.task_options(), **plan.test}
    path = run_dir / "train" / f"{policy}_policy.pt"
    if not path.is_file():
        others = [p.name for p in (run_dir / "train").glob("*_policy.pt")]
        raise FileNotFoundError(f"{run_dir}: no {path.name} in train/ (policy={policy}); it holds {others or 'none'}"
                                + (f": use policy={others[0].split('_')[0]}" if others else ""))
    actor = make_touch_actor(make_env("touch", **options).action_spec)
    try:
        load_policy(path, actor)
    except ArtifactError as err:
        raise ArtifactError(f"{run_dir}: the {policy} policy does not load: {err}") from err
    success_key = EVENT_FLAGS[cfg.touch_event]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        test = touch_test(actor, lambda: make_env("touch", num_envs=min(episodes, 50), seed=seed, **options),
                          episodes=episodes, seed=seed, max_steps=cfg.episode_length, success_key=success_key)
        if video is not None:
            from stagewise_trl.video import record_touch_video

            test["video"] = str(record_touch_video(actor, video, episodes=min(episodes, 3), seed=seed, **options))
    return {"run_dir": str(run_dir), "policy": policy, "reward": cfg.reward, "protocol": cfg.protocol, **test}


def play_fixation(artifact: str | Path, *, stage: int, episodes: int = 20, video: str | Path | None = None,
                  seed: int = 123) -> dict[str, Any]:
    """Test a stage-1 (object) or stage-2 (hand) fixation policy on ``episodes`` noise-free held-out scenes."""
    if stage not in (1, 2):
        raise ValueError(f"unknown stage {stage!r}; valid: 1 (object fixation), 2 (hand fixation)")
    target = "object" if stage == 1 else "hand"
    artifact = Path(artifact)
    if artifact.is_dir():
        artifact = artifact / f"{target}_fixation.pt"
    if not artifact.is_file():
        raise FileNotFoundError(f"no stage-{stage} artifact at {artifact} (expected {target}_fixation.pt, made by "
                                f"the stage; e.g. runs/touch/seed0/stages/stage{stage})")
    actor, payload = load_fixation_policy(artifact, target)
    detector = fixation_detector(payload, target, source=str(artifact))
    saved = load_artifact(artifact, kind=ARTIFACT_KIND[target])["config"]
    cfg = from_dict(HandFixationConfig if target == "hand" else ObjectFixationConfig, saved)
    result = evaluate_fixation(cfg, actor, scenes=episodes, seed=seed, detector=detector)
    out = {"artifact": str(artifact), "stage": stage, "scenes": episodes, **result["policy"]}
    if video is not None:
        from stagewise_trl.video import record_fixation_video

        out["video"] = str(record_fixation_video(actor, cfg, video, episodes=min(episodes, 3), seed=seed,
                                                 detector=detector))
    return out
