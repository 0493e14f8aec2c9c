"""The whole chain, stage 0 to stage 3, as one config and one function: what ``recipes/touch.py`` runs.

``TouchRecipeConfig`` nests every stage's own config (``stage0``, ``stage1``, ``stage2``, ``touch``) under
shared top-level keys (seed, image size, reward, protocol, folders); ``BUDGETS`` are its sizes
(``budget=laptop|paper|tiny``); ``register_touch_recipe()`` stores it in Hydra's ConfigStore as ``touch``
(so ``hydra_config.compose("touch", overrides)`` builds it from Python), and ``run_chain(cfg)`` runs it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import pickle
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from stagewise_trl.artifacts import atomic_write_bytes, atomic_write_text
from stagewise_trl.config import choice, node, param, require, to_dict
from stagewise_trl.hand_eye import hand_eye_from_artifact
from stagewise_trl.hydra_config import register
from stagewise_trl.report import git_commit, machine_info
from stagewise_trl.stages import autoencoder as stage0
from stagewise_trl.stages.autoencoder import PretrainAutoencoderConfig
from stagewise_trl.stages.fixation import (
    HandFixationConfig,
    ObjectFixationConfig,
    run_hand_fixation,
    run_object_fixation,
)
from stagewise_trl.stages.qfix import compute_q_fix, compute_q_fix_pool
from stagewise_trl.stages.touch import (
    ALGORITHMS,
    REWARDS,
    TouchConfig,
    ball_positions,
    needs_stages,
    run_touch,
)
from stagewise_trl.tasks import PROTOCOLS
from stagewise_trl.tasks.touch import TOUCH_EVENTS

log = logging.getLogger("stagewise_trl.chain")

__all__ = ["TouchRecipeConfig", "BUDGETS", "WIRING", "TOUCH_RECIPE", "register_touch_recipe", "run_chain",
           "chain_record"]


@dataclasses.dataclass
class TouchRecipeConfig:
    """Stage-wise palm-touch learning (de La Bourdonnaye et al., 2018), stages 0-3.

    The top-level keys are shared: every stage follows image_size, seed, threads, wandb and progress,
    stage 3 follows reward, protocol, algorithm and ball_xy. The stage nodes (stage0, stage1, stage2,
    touch) are the library's own configs; the budget (budget=laptop|paper|tiny) sets their sizes.
    Build it with ``stagewise_trl.hydra_config.compose("touch", overrides)``: the folders and the shared
    keys are wired by interpolations in the registered config, not by these Python defaults.
    """

    out_dir: str = param("runs/touch", "root folder of the run, or of a grid of runs", affects_result=False)
    budget: str = param("laptop", "the sizes of every stage: laptop | paper | tiny (see below); a key set on the "
                                  "command line wins over the budget's")
    reward: str = param("r_cam", "touch reward: " + " | ".join(REWARDS) + " (r_cam: the paper's method)")
    protocol: str = param("P1", "touch protocol: " + " | ".join(PROTOCOLS) + " (paper)")
    algorithm: str = param("ddpg", "stage-3 algorithm: " + " | ".join(ALGORITHMS) + " (paper: ddpg)")
    seed: int = param(0, "seed of every stage; one stage cache per seed")
    image_size: int = param(64, "camera image size of stages 0-2 (our choice)")
    ball_xy: tuple[float, ...] = param((0.6, 0.1), "ball position on the table, m (our choice): q_fix and stage 3")
    ball: str = param("fixed", "fixed: the ball at ball_xy (paper) | random: a new ball each episode, q_fix by "
                               "stage 1 at every position of the pool (ours; see touch.ball)")
    q_fix_starts: int = param(10, "q_fix: initial gazes the stage-1 policy fixates the ball from (our choice)")
    q_fix_servo: int = param(0, "q_fix: detector-servo iterations after the stage-1 policy's fixation (stages.qfix: "
                                "probe the head, fit the detected ball's image Jacobian, move to where it puts the "
                                "ball at both centres; weakly supervised, ~0.3 s each). 0: the policy's gaze alone "
                                "(paper); the laptop budget's 3 (ours) took q_fix from 3.7-10.5 deg to 0.04-0.14 deg "
                                "off the analytic fixation on 3 seeds' stages", legacy=0)
    threads: int = param(1, "torch threads of stages 1-3 (1 is fastest on a shared 2-core CPU); stage 0, which "
                            "trains alone, has its own stage0.threads (the chain's: 0, one per core; in a multirun "
                            "running several jobs at once: threads)", affects_result=False)
    stage2_beside: bool = param(True, "train stage 2 in a second process while stage 1 trains (our choice: it needs "
                                      "neither stage 0 nor 1, so on two cores the chain saves most of its time; each "
                                      "process uses `threads`; the artifacts are the same either way; false in a "
                                      "multirun running several jobs at once) | false: one stage after the other",
                                affects_result=False)
    wandb_mode: str = param("offline", "wandb: offline | online | disabled (offline: wandb sync later)",
                            affects_result=False)
    wandb_group: str = param("", "wandb group of every stage's run (a grid's name; our choice: none)",
                             affects_result=False)
    wandb_project: str = param("stagewise_trl", "wandb project of every stage's run (our choice)",
                               affects_result=False)
    wandb_entity: str = param("", "wandb entity (user or team) of every stage's run (empty: wandb's default)",
                              affects_result=False)
    progress: bool = param(True, "tqdm progress bars (our choice)", affects_result=False)
    stages_dir: str = param("???", "stage cache of stages 0-2, shared by every run of a seed "
                                   "(default <out_dir>/seed<seed>/stages)", affects_result=False)
    run_dir: str = param("???", "this run's stage-3 folder, Hydra's .hydra/ and log included "
                                "(default <out_dir>/seed<seed>/<reward>_<protocol>_<algorithm>[_<budget>][-<hash>]: "
                                "a budget other than laptop, and a hash of the other settings that change the "
                                "result)", affects_result=False)
    chain_record: str = param("???", "where the chain's one-page record goes (wall seconds and errors per stage, "
                                     "the stage-3 test; default <run_dir>/chain.json)", affects_result=False)
    stage0: PretrainAutoencoderConfig = node(PretrainAutoencoderConfig, "stage 0: the autoencoder")
    stage1: ObjectFixationConfig = node(ObjectFixationConfig, "stage 1: object fixation")
    stage2: HandFixationConfig = node(HandFixationConfig, "stage 2: hand fixation and f_eta")
    touch: TouchConfig = node(TouchConfig, "stage 3: touching")

    def __post_init__(self):
        choice("reward", self.reward, REWARDS)
        choice("protocol", self.protocol, PROTOCOLS)
        choice("algorithm", self.algorithm, ALGORITHMS)
        require(self.q_fix_starts >= 1, f"q_fix_starts must be ≥ 1, got {self.q_fix_starts}")
        require(self.q_fix_servo >= 0, f"q_fix_servo must be ≥ 0 (0: the policy's gaze alone), got {self.q_fix_servo}")
        require("???" not in (self.stages_dir, self.run_dir, self.chain_record),
                "stages_dir, run_dir and chain_record are unset: build this config with "
                "stagewise_trl.hydra_config.compose('touch', overrides) or from the command line")
        # the nested stages follow the top-level keys (interpolations); an override of one stage's copy
        # alone would split the chain (stage 1 on another image size than stage 0, a folder named after
        # another seed): refuse it, naming the top-level key to set instead
        shared = [(f"stage{i}.{k}", getattr(s, k), k) for i, s in enumerate((self.stage0, self.stage1, self.stage2))
                  for k in ("image_size", "seed")]
        shared += [(f"touch.{k}", getattr(self.touch, k), k)
                   for k in ("reward", "protocol", "algorithm", "seed", "ball")]
        shared.append(("touch.ball_xy", list(self.touch.ball_xy), "ball_xy"))
        for name, value, key in shared:
            top = getattr(self, key)
            top = list(top) if isinstance(top, (tuple, list)) else top
            require(value == top, f"{name}={value!r} differs from {key}={top!r}: set {key}=... at the top level, "
                                  f"which every stage follows")


# The registered config: the folders, and the stage keys tied to the top-level ones.
_SHARED = {"seed": "${seed}", "threads": "${threads}", "progress": "${progress}"}
_WANDB = {"wandb_mode": "${wandb_mode}", "wandb_group": "${wandb_group}", "wandb_project": "${wandb_project}",
          "wandb_entity": "${wandb_entity}"}
_FIXATION = {**_SHARED, **_WANDB, "image_size": "${image_size}",
             # evaluations every 1/8 and checkpoints every 1/4 of the stage, on multiples of frames_per_batch
             "eval_every_frames": "${every:${.total_frames},${.frames_per_batch},8}",
             "checkpoint_every_frames": "${every:${.total_frames},${.frames_per_batch},4}"}
# Every folder ends in a result tag (hydra_config's ${result_tag:...}): empty at the defaults, else the
# non-default budget and a hash of the settings that differ, so runs that differ in result never share one.
WIRING = {
    "stages_dir": "${out_dir}/seed${seed}/stages",
    "run_dir": "${out_dir}/seed${seed}/${reward}_${protocol}_${algorithm}"
               "${result_tag:touch,touch,stage0,stage1,stage2,image_size,ball_xy,ball,q_fix_starts,q_fix_servo}",
    "chain_record": "${run_dir}/chain.json",
    # a chain alone on the machine: stage 0 on every core (the same weights as on one, or to float rounding
    # where the CPU's convolutions split a reduction by thread), then stage 2 beside
    # stage 1; a job of a multirun running several at once keeps to its one core
    "stage2_beside": "${alone_or_shared:true,false}",
    "stage0": {**_SHARED, "threads": "${alone_or_shared:0,${threads}}", **_WANDB, "image_size": "${image_size}", "log_dir": "${stages_dir}/logs",
               "out": "${stages_dir}/autoencoder_${image_size}${result_tag:touch,stage0}.pt"},
    "stage1": {**_FIXATION, "out_dir": "${stages_dir}/stage1${result_tag:touch,stage0,stage1,image_size}"},
    "stage2": {**_FIXATION, "out_dir": "${stages_dir}/stage2${result_tag:touch,stage2,image_size}"},
    "touch": {**_SHARED, "out_dir": "${run_dir}", "reward": "${reward}", "protocol": "${protocol}",
              "algorithm": "${algorithm}", "ball_xy": "${ball_xy}", "ball": "${ball}", **_WANDB},
}

_POLICY_VIEW = {"pixels": "the camera images", "detector": "the detector's outputs"}


def _p1_fixed_ball_or_p2(p1: Any, p2: Any, push: Any = None) -> dict:
    """A budget value: ``p1`` for P1 with the ball fixed (the paper's setting), ``p2`` for P2 and for a random
    ball: a target that moves between episodes needs P2's steadier learner (paired runs on 3 seeds' stages:
    the last policy from the held-out positions 95.6 % on average with P2's setting, 38.8 % with P1's DDPG
    at 600 episodes; benchmarks/RESULTS.md). A push in P1 (``touch.touch_event=push``) takes ``push``
    (P2's value where none is given): TD3 as in P2, its own schedule below."""
    push = p2 if push is None else push
    p1_fixed = {"by": "touch.touch_event", **{event: push if event == "push" else p1 for event in TOUCH_EVENTS}}
    return {"by": "ball", "fixed": {"by": "protocol", "P1": p1_fixed, "P2": p2}, "random": p2}


# budget=...: the sizes of every stage (training episodes of stage 3 per protocol, paper Table II)
BUDGETS = {
    # laptop: stage 0 on 12 000 renders, since stage 1 needs a good detector (2400 x 40 and 6000 x 20
    # renders x epochs gave an object p90 error of 27 and 22 px, and stage 1 then failed), for 30 epochs
    # on the cosine schedule: 40 % cheaper than the stage's 50 constant ones, the object p90 1.2-1.8 px on
    # 3 seeds against 1.1-1.4, and stage 1 varies as much between runs of one setting as between the
    # two (benchmarks/RESULTS.md); the whole chain then fits 20 min on 2 cores
    # P2 (ours): TD3 at actor lr 1e-3, τ 0.005, both rates decayed to a hundredth, 0.125 updates of batch 128
    # per robot-step on 16 robots, compiled, for 6000 episodes: 2.2-3.4x cheaper per episode than the paper's
    # loop (benchmarks/touch_speed.py, over hosts) and no worse than 0.25 updates on 3 seeds of r_cart and r_cam;
    # 0.0625 was 1.2x cheaper still but learned worse for r_cart and the oracle (benchmarks/RESULTS.md); the
    # 20-episode evaluations could not tell a 95 % policy
    # from an 85 % one, so 40 every 100 episodes (the same cost). The evaluated, kept and tested policy is
    # an average of the actor's parameters (each update weighs 1e-3): with the decay to a hundredth no
    # evaluation of the last fifth fell below 0.85 on 6 of 7 runs (r_cart and r_cam on the default stages,
    # 3 seeds each), against 1 of 6 with the decay to a tenth alone. algorithm=ddpg keeps DDPG's own rates.
    # 3000 or 10 000 episodes, or an average at 2.5e-4, were better for one reward and not the other (r_cam's
    # last policy 96.1-97.1 % at either, r_cart's 88.5-92.3 % at every length): 6000 and 1e-3 kept.
    # P1 (the paper's DDPG at its own rates): the rates decay to a hundredth as well: at constant rates 5 of
    # 15 runs (r_cam, r_cart, r_cam_oracle on seeds 0-2; r_cart, r_cam_oracle on 3-5) ended on a policy at
    # 0 % from the exact pose, with the decay 1 (benchmarks/RESULTS.md).
    # push (touch.touch_event=push in P1, ours): TD3 at 0.25 updates of batch 128 per robot-step on 16 robots for
    # 3000 episodes, both rates decayed to a tenth, no average, P1's evaluations: the setting of results/' push
    # rows. P2's (0.125 updates, the average, the decay to a hundredth) was no steadier on 3 seeds at 3000
    # episodes: r_cart 79.7 against 49.3 %, r_cam 34.0 against 37.1 %, the sparse event alone 0 against 68.1 %
    # (perturbed pose, best policy; every push learner swings between 0 and 1: benchmarks/RESULTS.md); the best
    # push policy is the best member of the window whose mean peaked (best_pick=window_best): the latest one, the
    # rule elsewhere, kept policies that had just read 0.05-0.15 in 3 of the 12 runs of results/' push rows; and
    # its training episodes start from the ±3° perturbed pose its evaluations and perturbed test start from
    # (train_perturbation_deg=3): from the exact pose alone r_cam's best policy pushed from 58.6 % of those
    # starts on seeds 0-2, r_cart's from 64.4 %, from perturbed training starts 98.4 and 85.2 %
    # q_fix: the stage-1 policy's gaze at the ball polished by 3 detector-servo iterations: the policy stops
    # 3.7-10.5 deg off the ball on 3 seeds' stages (a bias between its training scenes and the touch scene,
    # where the detector itself is right to 0.1-0.2 px); the servo lands 0.04-0.14 deg off
    "laptop": {"q_fix_servo": 3,
               "stage0": {"num_images": 12_000, "epochs": 30, "lr": 2e-3, "lr_schedule": "cosine"},
               "stage1": {"total_frames": 24_000},
               "stage2": {"total_frames": 24_000},
               "algorithm": _p1_fixed_ball_or_p2("ddpg", "td3"),
               "touch": {"train_episodes": _p1_fixed_ball_or_p2(600, 6000, push=3000),
                         "updates_per_frame": _p1_fixed_ball_or_p2(1.0, 0.125, push=0.25),
                         "batch_size": _p1_fixed_ball_or_p2(32, 128),
                         "num_envs": _p1_fixed_ball_or_p2(4, 16),
                         "eval_every_episodes": _p1_fixed_ball_or_p2(50, 100, push=50),
                         "eval_episodes": _p1_fixed_ball_or_p2(20, 40, push=20),
                         "policy_average": _p1_fixed_ball_or_p2(0.0, 0.001, push=0.0),
                         "best_pick": _p1_fixed_ball_or_p2("latest", "latest", push="window_best"),
                         "train_perturbation_deg": _p1_fixed_ball_or_p2(0.0, 0.0, push=3.0),
                         # ball=random: the best policy picked on 16 positions neither trained nor tested on
                         "eval_ball_positions": {"by": "ball", "fixed": 0, "random": 16},
                         "ddpg": {"actor_lr": {"by": "algorithm", "ddpg": 1e-4, "td3": 1e-3},
                                  "tau": {"by": "algorithm", "ddpg": 0.001, "td3": 0.005},
                                  "lr_final_share": _p1_fixed_ball_or_p2(0.01, 0.01, push=0.1),
                                  "compile": _p1_fixed_ball_or_p2("auto", "true")}}},
    "paper": {"stage0": {"num_images": 12_000, "epochs": 50}, "stage1": {"total_frames": 48_000},
              "stage2": {"total_frames": 48_000},
              "touch": {"train_episodes": {"by": "protocol", "P1": 4000, "P2": 40_000}}},
    # tiny: seconds per stage (CI); small replay buffers, since a checkpoint holds the buffer's capacity
    "tiny": {"image_size": 32, "q_fix_starts": 2, "progress": False, "wandb_mode": "disabled",
             "stage0": {"num_images": 40, "epochs": 1, "steps_per_episode": 2},
             "stage1": {"total_frames": 240, "test_scenes": 4, "eval_episodes": 4, "buffer_size": 1000},
             "stage2": {"total_frames": 240, "test_scenes": 4, "eval_episodes": 4, "buffer_size": 1000,
                        "hand_eye_final_steps": 100, "hand_eye_test_poses": 4},
             "touch": {"train_episodes": 4, "test_episodes": 4, "eval_episodes": 4, "buffer_size": 10_000,
                       "video_episodes": 0}},
}
BUDGET_HELP = ("budget: laptop (default: stage 0 12 000 renders x 30 cosine epochs, stages 1-2 24 000 steps, q_fix "
               "polished by 3 detector-servo iterations, touch "
               "P1 600 episodes with DDPG, P2 6000 with TD3 at actor lr 1e-3 and tau 0.005, both rates decayed to a "
               "hundredth in both, "
               "0.125 updates of batch 128 per robot-step on 16 robots, compiled, the actor's parameters averaged; "
               "ball=random takes P2's stage-3 setting in P1 as well, its periodic evaluations on 16 positions of "
               "their own; touch_event=push in P1 TD3 for 3000 episodes at 0.25 updates of batch 128, the rates "
               "decayed to a tenth, the best policy the best of its window, training from the ±3° perturbed "
               "pose) | "
               "paper (stage 0 12 000 x 50, "
               "stages 1-2 48 000, touch P1 4000 / P2 40 000 episodes: paper Table II) | tiny (a smoke run of "
               "seconds: CI)")

# Hydra's registration of the chain: single runs write to run_dir, a multirun's jobs to their run_dir too
TOUCH_RECIPE = {"values": WIRING, "presets": {"budget": BUDGETS}, "run_dir": "${run_dir}", "sweep_dir": "${out_dir}",
                "sweep_subdir": "${relpath:${run_dir},${out_dir}}"}


def register_touch_recipe() -> None:
    """Store the chain's config as Hydra config ``touch`` (what ``recipes/touch.py`` registers on import)."""
    register("touch", TouchRecipeConfig, description=(TouchRecipeConfig.__doc__ or "") + "\n" + BUDGET_HELP,
             **TOUCH_RECIPE)


def _share(x: float | None) -> str:
    """A share as a percentage; "—" where there was nothing to count (no touch: no palm-facing share)."""
    return "—" if x is None or x != x else f"{x:.0%}"


def _log_fixation_test(test: dict) -> None:
    p = test["policy"]
    lost = test.get("lost_share")  # artifacts from before the lost-target count have none
    verdict = "FAILED: " if test.get("failed") else ""
    log.info(f"        {verdict}test median {p['final_median_px_left']:.2f} / {p['final_median_px_right']:.2f} px, "
             f"p90 {p['final_p90_px_left']:.1f} / {p['final_p90_px_right']:.1f} px (left / right) on "
             f"{test['scenes']} scenes" + (f", target lost in {lost:.0%}" if lost is not None else ""))
    if "sure_final_median_px_left" in p:  # stage 1: the scenes its detector was sure of
        log.info(f"        on the {p['sure_share']:.0%} of scenes the detector was sure of at the start: median "
                 f"{p['sure_final_median_px_left']:.2f} / {p['sure_final_median_px_right']:.2f} px, p90 "
                 f"{p['sure_final_p90_px_left']:.1f} / {p['sure_final_p90_px_right']:.1f} px")


def _fixation_record(stage: dict) -> dict:
    test = stage["test"]
    return {"reused": stage["reused"], "wall_s": stage["wall_s"], "train_wall_s": stage.get("train_wall_s"),
            **{f"{stat}_px_{cam}": test[f"final_{stat}_px_{cam}"] for stat in ("median", "p90")
               for cam in ("left", "right")},
            "within_2px_both": test.get("within_2px_both"), "lost_share": stage.get("lost_share"),
            # stage 1 (artifacts from before the split have none): the errors where its detector was sure
            **{key: test[key] for key in ("sure_share", "sure_lost_share", *(f"sure_final_{stat}_px_{cam}"
               for stat in ("median", "p90") for cam in ("left", "right"))) if key in test}}


def chain_record(summary: dict) -> dict:
    """The chain on one page, from :func:`run_chain`'s summary: per stage its wall seconds (and whether it was
    reused from the cache, when the seconds are only its loading) and its errors, then the stage-3 test.
    Stage 2 may have run beside stage 1 (``beside``): ``stages_wall_s`` is what stages 0-2 took together."""
    stages = summary["stages"]
    config = summary["config"]
    record: dict = {"command": summary.get("command"), "commit": summary.get("commit"), "machine": summary["machine"],
                    "wall_s": summary["wall_s"], "budget": config["budget"], "seed": config["seed"],
                    "policy_input": {stage: config[stage].get("policy_input", "pixels") for stage in ("stage1", "stage2")},
                    "stages": {}}
    if "0" in stages:
        s0 = stages["0"]
        record["stages"]["0"] = {k: s0.get(k) for k in ("reused", "wall_s", "train_time_s", "collect_time_s",
                                                        "val_loss")}
        record["stages"]["1"] = _fixation_record(stages["1"])
        hand_eye = stages["2"]["hand_eye"]["error"]
        record["stages"]["2"] = {**_fixation_record(stages["2"]), "f_eta_median_deg": hand_eye["median_deg"],
                                 "f_eta_p90_deg": hand_eye["p90_deg"],
                                 **{k: stages["2"].get(k) for k in ("beside", "waited_s")}}
        record["stages_wall_s"] = summary.get("stages_wall_s")
        fix = stages["q_fix"]
        record["stages"]["q_fix"] = ({"wall_s": fix["wall_s"], "error_deg": fix["error_deg"],
                                      "error_deg_per_joint": fix["error_deg_per_joint"],
                                      **({"policy_error_deg": fix["policy"]["error_deg"]} if "policy" in fix else {})}
                                     if "error_deg" in fix else
                                     {"wall_s": fix["wall_s"], **{f"{part}_median_error_deg": f["median_error_deg"]
                                                                  for part, f in fix.items() if part != "wall_s"}})
    s3 = stages["3"]
    record["stages"]["3"] = {"wall_s": s3["wall_s"], "train_episodes": s3["train_episodes"],
                             "test_success": {policy: {name: t["success_rate"] for name, t in tests.items()}
                                              for policy, tests in s3["test"].items()}}
    return record


def second_process_main(job: str) -> None:
    """The second process of :func:`_stage_beside`: ``job`` is a pickle of ``(build, cfg, name, parent, log_files)``;
    it builds the stage and writes whether it was reused and how long it took, or the error and its traceback,
    to ``<job>.out``."""
    job_path = Path(job)
    build, cfg, name, parent, log_files = pickle.loads(job_path.read_bytes())
    _end_with_parent(parent)
    # force: a handler an imported library set up would print every line twice; the run's log file gets them too
    logging.basicConfig(level=logging.INFO, format=f"[{name}, second process] %(message)s", force=True,
                        handlers=[logging.StreamHandler(), *(logging.FileHandler(f) for f in log_files)])
    logging.captureWarnings(True)
    t = time.perf_counter()
    try:
        outcome = {"reused": bool(build(cfg)["reused"]), "wall_s": time.perf_counter() - t}
    except BaseException as err:  # noqa: BLE001 - the first process re-raises it, with this one's traceback
        outcome = {"error": err, "traceback": traceback.format_exc()}
        try:  # an exception that does not survive the trip (e.g. a required __init__ argument) goes as text
            pickle.loads(pickle.dumps(err))
        except Exception:
            outcome["error"] = RuntimeError(f"{type(err).__name__}: {err}")
    atomic_write_bytes(job_path.with_name(job_path.name + ".out"), pickle.dumps(outcome))


def _end_with_parent(parent: int) -> None:
    """Have the kernel end this process when its parent dies (a killed chain leaves no stage training on)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG (Linux)
    except (OSError, AttributeError):  # not Linux: the stage runs to its end, then exits
        return
    if os.getppid() != parent:  # the parent died before the request: nothing would send the signal
        os._exit(1)


#: a second process's job folder: the prefix, then the pid of the process that made it
JOB_FOLDER_PREFIX = "stagewise_trl_beside_"


def remove_orphaned_job_folders(root: str | Path | None = None) -> list[Path]:
    """Remove the job folders whose maker is gone (a chain killed with SIGKILL cannot remove its own); returns
    them. A folder whose pid runs again (reused) is left alone: it is a few KB, and a live chain's is never
    removed."""
    removed = []
    for folder in Path(root or tempfile.gettempdir()).glob(f"{JOB_FOLDER_PREFIX}*_*"):
        pid = folder.name[len(JOB_FOLDER_PREFIX):].split("_", 1)[0]
        if pid.isdigit() and not _process_exists(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)
            removed.append(folder)
    return removed


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


@contextlib.contextmanager
def _stage_beside(build: Callable[..., dict], cfg, *, enabled: bool, name: str) -> Iterator[Callable[[], dict]]:
    """Start ``build(cfg)`` (a cached stage) in a second Python process while the ``with`` block runs; the
    yielded function waits for it and returns its output, loaded from the artifact it wrote, with its own
    ``reused`` and ``wall_s`` (its interpreter's start-up left out). Not ``enabled``: the function builds the
    stage in this process when called.

    A failure of the stage is logged as soon as it happens and raised when waited for; an error in the block
    ends the second process (the stage resumes from its checkpoint next time), as does this process's death.
    """
    if not enabled:
        def build_here() -> dict:
            t = time.perf_counter()
            return {**build(cfg), "wall_s": time.perf_counter() - t}
        yield build_here
        return
    # a fresh interpreter, not multiprocessing: a Hydra launcher (joblib's loky) replaces multiprocessing's start
    # method, and a fork would copy this process's GL contexts and torch threads
    log_files = [h.baseFilename for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]
    remove_orphaned_job_folders()
    with tempfile.TemporaryDirectory(prefix=f"{JOB_FOLDER_PREFIX}{os.getpid()}_") as folder:
        job = Path(folder) / "job.pkl"
        job.write_bytes(pickle.dumps((build, dataclasses.replace(cfg, progress=False), name, os.getpid(), log_files)))
        # found where this process found it; appended, so that an installed copy or the standard library wins
        package_root = str(Path(__file__).resolve().parents[2])
        process = subprocess.Popen([sys.executable, "-c", f"import sys; sys.path.append({package_root!r}); "
                                    "from stagewise_trl.stages.chain import second_process_main; "
                                    f"second_process_main({str(job)!r})"])
        outcome: dict = {}
        stopping = threading.Event()  # set when this process ends the stage itself: no failure to report

        def listen() -> None:  # says at once when the stage failed (the block's stage goes on: it is cached)
            code = process.wait()
            try:
                outcome.update(pickle.loads((Path(folder) / "job.pkl.out").read_bytes()))
            except Exception as err:  # killed, out of memory
                outcome["error"] = RuntimeError(f"{name}'s process ended without a result (exit code {code}, "
                                                f"{type(err).__name__}); the same command resumes the stage from "
                                                "its checkpoint")
            if "error" in outcome and not stopping.is_set():
                log.error(f"[{name}] failed in its process: {outcome['error']!r}; the chain stops when the stage "
                          "beside it is done (it is kept for the next run)")

        listener = threading.Thread(target=listen, name=f"{name} listener", daemon=True)
        listener.start()

        def wait() -> dict:
            listener.join()
            if "error" in outcome:
                raise outcome["error"] from RuntimeError(f"in {name}'s process:\n{outcome.get('traceback', '')}")
            # the artifact is on disk: this reads it (the cache finds the same configuration; no overwrite twice)
            built = build(dataclasses.replace(cfg, overwrite=False))
            return {**built, "reused": outcome["reused"], "wall_s": outcome["wall_s"]}

        try:
            yield wait
        except BaseException:
            stopping.set()
            process.terminate()
            raise
        finally:
            process.wait()
            listener.join()


def run_chain(cfg: TouchRecipeConfig) -> dict:
    """Stages 0 → 1 → 2 → q_fix → 3 (stages 0-2 only for r_cam), each reused when cached; returns the summary."""
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    logging.captureWarnings(True)  # a stage's warnings (a collapse, a lost target) reach the run's log file too
    torch.set_num_threads(cfg.threads)
    summary: dict = {"config": to_dict(cfg), "machine": machine_info(), "commit": git_commit(),
                     "command": shlex.join(["python", *sys.argv]), "stages": {}}
    out = Path(cfg.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    q_fix = f_eta = None
    if needs_stages(cfg.reward):
        stage2_view = f"the policy reading {_POLICY_VIEW[cfg.stage2.policy_input]}; D and f_eta"
        log.info(f"[stage 0] autoencoder of the object-free scene -> {cfg.stages_dir}")
        t = time.perf_counter()
        s0 = stage0.run(cfg.stage0)
        summary["stages"]["0"] = {"artifact": s0["artifact"], "reused": s0["reused"], "val_loss": s0.get("val_loss"),
                                  "train_time_s": s0.get("train_time_s"), "collect_time_s": s0.get("collect_time_s"),
                                  "wall_s": time.perf_counter() - t}  # wall_s: building, or waiting and reusing
        if cfg.stage2_beside:
            log.info(f"[stage 2] hand fixation, {stage2_view}: in a second process, beside stage 1")
        with _stage_beside(run_hand_fixation, cfg.stage2, enabled=cfg.stage2_beside, name="stage 2") as stage2:
            log.info(f"[stage 1] object fixation, the policy reading {_POLICY_VIEW[cfg.stage1.policy_input]}")
            t = time.perf_counter()
            s1 = run_object_fixation(cfg.stage1, s0["artifact"])
            summary["stages"]["1"] = {"artifact": s1["artifact"], "reused": s1["reused"],
                                      "test": s1["test"]["policy"], "lost_share": s1["test"].get("lost_share"),
                                      "train_wall_s": s1["train"].get("wall_s"), "wall_s": time.perf_counter() - t}
            _log_fixation_test(s1["test"])
            log.info("[stage 2] waiting for the second process" if cfg.stage2_beside else
                     f"[stage 2] hand fixation, {stage2_view}")
            t = time.perf_counter()
            s2 = stage2()
        hand_eye = {k: v for k, v in s2["hand_eye"].items() if k not in ("model", "dataset")}
        # wall_s: the stage's own time (in the second process, beside stage 1); waited_s: this process's wait
        summary["stages"]["2"] = {"artifact": s2["artifact"], "reused": s2["reused"], "test": s2["test"]["policy"],
                                  "lost_share": s2["test"].get("lost_share"), "train_wall_s": s2["train"].get("wall_s"),
                                  "hand_eye": hand_eye, "wall_s": s2["wall_s"], "beside": cfg.stage2_beside,
                                  "waited_s": time.perf_counter() - t}
        summary["stages_wall_s"] = time.perf_counter() - t0  # stages 0-2 from start to end, overlap counted once
        _log_fixation_test(s2["test"])
        log.info("[q_fix] stage-1 policy fixating the ball on the touch scene")
        t = time.perf_counter()
        f_eta = hand_eye_from_artifact(s2["hand_eye"])
        positions = ball_positions(cfg.touch)
        fixing = {"starts": cfg.q_fix_starts, "seed": cfg.seed, "servo_iterations": cfg.q_fix_servo,
                  "autoencoder": s0["artifact"]}
        if positions is None:
            fix = compute_q_fix(s1["artifact"], ball_xy=tuple(cfg.ball_xy), **fixing)
            q_fix = torch.tensor(fix["q_fix"])
            policy = f" (the policy's own gaze: {fix['policy']['error_deg']:.2f} deg)" if cfg.q_fix_servo else ""
            log.info(f"        q_fix = {[round(v, 2) for v in fix['q_fix_deg']]} deg, {fix['error_deg']:.2f} deg "
                     f"from the analytic fixation{policy}")
        else:  # one q_fix per ball of the training pool, the held-out tests and the periodic evaluations
            fix = {part: compute_q_fix_pool(s1["artifact"], xy, progress=cfg.progress, **fixing)
                   for part, xy in positions.items()}
            q_fix = {part: torch.tensor(f["q_fix"]) for part, f in fix.items()}
            counts = " + ".join(f"{len(xy)} {part}" for part, xy in positions.items())
            log.info(f"        q_fix at {counts} ball positions, median "
                     f"{fix['train']['median_error_deg']:.2f} deg from the analytic fixations")
        summary["stages"]["q_fix"] = {**fix, "wall_s": time.perf_counter() - t}
        log.info(f"        f_eta median error {hand_eye['error']['median_deg']:.2f} deg")
    log.info(f"[stage 3] touching with {cfg.reward}, protocol {cfg.protocol}, {cfg.algorithm}")
    results = run_touch(cfg.touch, q_fix=q_fix, f_eta=f_eta)
    summary["stages"]["3"] = {k: results[k] for k in ("test", "train_episodes", "wall_s", "random_policy_touch_rate")}
    summary["wall_s"] = time.perf_counter() - t0
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    record = Path(cfg.chain_record)
    record.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(record, json.dumps(chain_record(summary), indent=1))
    log.info(f"test success ({cfg.reward}, {cfg.protocol}; random policy {results['random_policy_touch_rate']:.1%}):")
    for which, tests in results["test"].items():
        for name, t in tests.items():
            log.info(f"  {which:>4} policy, {name:>14}: {t['success_rate']:6.1%} of {t['episodes']} episodes "
                     f"(palm facing {_share(t['palm_facing_share'])} of touches, other-link contact "
                     f"{_share(t['other_link_contact_rate'])}; failed with another link on the ball "
                     f"{_share(t.get('failed_other_link'))}, on the table {_share(t.get('failed_table'))}, in free space "
                     f"{_share(t.get('failed_free'))})")
    log.info(f"summary: {out / 'summary.json'}  ({summary['wall_s'] / 60:.1f} min)")
    return summary
