"""Stage 3: touching the ball with the palm, with the paper's rewards, in its P1/P2 protocols (§III-E, §IV).

The state is q = (q_camera, q_robot) with the cameras held at q_fix; the action Δq_robot. The reward
is a transform on the touch env (``stagewise_trl.transforms``):

* ``r_cam`` (the method): HandEyeLookup(f_η) then CameraSpaceShaping(q_fix) — stages 1-2's outputs,
  no privileged data;
* ``r_cam_oracle`` (ablation, ours): the same reward with the analytic hand-eye and ball-fixation
  angles, i.e. r_cam with perfect stages 1-2;
* ``target_follows_ball=true`` (ours, for pushing): r_cam with FollowingCameraSpaceShaping, the
  target moved as the gaze at the ball moves;
* ``r_cart`` (baseline): CartesianShaping on the privileged palm and ball positions;
* ``r_sparsePen`` (baseline): SparsePenalty.

``ball=random`` (ours, beyond the paper): a new ball each episode, drawn from a pool of
``ball_pool_size`` positions in ``BALL_REGION``, the head held at the ball's q_fix (stage 1's gaze at
it for r_cam, read from ``q_camera`` by the reward; the analytic gaze for the other rewards); the
policy, which sees q_camera, serves every ball; the tests run on ``test_ball_positions`` held-out ones.

Training adds the paper's ContactBacktrack; ``privileged`` is removed from the training env after
the reward, so the learner never sees it (r_cart's reward reads it first, as the paper's baseline
does). Test: the best and the last policy, noise-free, P1 300 episodes at the exact pose and 300
from initial joints perturbed by U(±3°), P2 1000 episodes; success, palm facing the ball, other-link
contacts.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import Compose, ExcludeTransform, ExplorationType, TransformedEnv, set_exploration_type

from stagewise_trl.artifacts import atomic_write_text
from stagewise_trl.config import choice, node, param, require, result_key, to_dict
from stagewise_trl.evaluation import EpisodeSuccess, TrainSuccessCounter, random_touch_rate, touch_test
from stagewise_trl.exploration import make_exploration, touch_sigma
from stagewise_trl.loggers import WANDB_MODES
from stagewise_trl.models import HandEyeMLP, make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update, make_td3_update
from stagewise_trl.stages.fixation import privileged_leaves
from stagewise_trl.tasks import PROTOCOLS, make_env, scene
from stagewise_trl.tasks.touch import EVENT_FLAGS, PUSH_DIRECTION, PUSH_DISTANCE, TOUCH_EVENTS, check_push
from stagewise_trl.trainer import BEST_PICKS, OffPolicyTrainer, TrainerConfig, load_policy, make_replay_buffer
from stagewise_trl.transforms import (
    C_CAM,
    CameraSpaceShaping,
    CartesianShaping,
    ContactBacktrack,
    FollowingCameraSpaceShaping,
    HandEyeLookup,
    SparsePenalty,
)

__all__ = ["REWARDS", "ALGORITHMS", "BALLS", "BALL_REGION", "TouchConfig", "ball_positions", "make_reward", "push_goal_q", "run_touch",
           "needs_stages"]

REWARDS = ("r_cam", "r_cam_oracle", "r_cart", "r_sparsePen")
ALGORITHMS = ("ddpg", "td3")
BALLS = ("fixed", "random")
# ball=random (ours, beyond the paper): x and y ranges (m) of the ball positions, a 20 cm square around
# the default ball (0.6, 0.1) inside the palm's reach (tasks.common.check_ball_xy).
BALL_REGION = ((0.5, 0.7), (0.0, 0.2))
P1_TEST_PERTURBATION_DEG = 3.0  # README: P1 is deterministic, so its test also starts from U(±3°)


def needs_stages(reward: str) -> bool:
    """Only r_cam needs the learned stages 0-2 (and q_fix)."""
    return reward == "r_cam"


@dataclasses.dataclass
class TouchConfig:
    """Stage 3: palm touching with DDPG (or TD3) + inverting gradients."""

    out_dir: str = param("runs/touch3", "folder of the stage's checkpoint, logs, results", affects_result=False)
    reward: str = param("r_cam", "r_cam (paper's method) | r_cam_oracle (analytic stages 1-2) | r_cart | "
                                 "r_sparsePen (paper's baselines)")
    protocol: str = param("P1", "P1: one initial pose | P2: uniform initial joints (paper)")
    algorithm: str = param("ddpg", "ddpg (paper) | td3 (ours: twin critics, smoothing, delayed actor)")
    train_episodes: int = param(600, "training episodes (our choice for a laptop; paper P1 4000, P2 40 000)")
    num_envs: int = param(4, "robots stepped per env call (our choice; the paper has one robot)")
    vectorized: bool = param(True, "step the robots as one MuJoCo batch (tasks/vector_touch.py: the dm_control "
                                   "path's episodes bit for bit, faster; our choice); false: N dm_control envs",
                             affects_result=False)
    episode_length: int = param(100, "steps per episode N_eps (paper)")
    ball_xy: tuple[float, ...] = param((0.6, 0.1), "ball position on the table, m (our choice; ball=fixed)")
    ball: str = param("fixed", "fixed: the ball at ball_xy (paper) | random: a new ball each episode from a pool of "
                               "positions in BALL_REGION, the head at stage 1's q_fix of it; tested on held-out "
                               "positions (ours)")
    touch_event: str = param("palm", "what ends an episode and earns r_sparse, and what success counts: palm (paper: "
                                     "palm-pad contact) | strict (ours: a pad contact whose normal is within 45° of "
                                     "the pad's, a true palm touch) | push (ours: the ball pushed push_distance along "
                                     "push_direction, the palm the last link to touch it: a second task)")
    push_distance: float = param(PUSH_DISTANCE, "touch_event=push: the ball's travel that is a push, m (our choice)",
                                 legacy=PUSH_DISTANCE)
    push_direction: tuple[float, ...] = param(PUSH_DIRECTION, "touch_event=push: the push's (x, y) direction on the "
                                                              "table (our choice: +y, sideways)",
                                              legacy=PUSH_DIRECTION)
    target_follows_ball: bool = param(False, "r_cam: the shaping target moves as the gaze at the ball moves "
                                             "(FollowingCameraSpaceShaping, ours, for touch_event=push; the motion "
                                             "read from the analytic gaze) | false: it stays at q_fix (the paper)",
                                      legacy=False)
    push_goal_term: bool = param(False, "touch_event=push with target_follows_ball: r_cam adds c_cam times the "
                                        "distance from the gaze at the ball to the gaze at the push's goal (ours: "
                                        "the push's progress seen in camera space) | false: the hand term alone",
                                 legacy=False)
    push_goal_slope: float = param(C_CAM, "push_goal_term's slope, < 0 (our choice: c_cam's -1/30, so a radian of "
                                          "gaze counts the same for the hand and the ball)", legacy=C_CAM)
    shaping_off_in_contact: bool = param(False, "touch_event=push: no shaping term at the steps the palm touches the "
                                                "ball (ours: the shaping brings the palm to the ball and the push "
                                                "event takes over) | false: the shaping at every step (the "
                                                "paper's form)", legacy=False)
    train_perturbation_deg: float = param(0.0, "P1: training episodes start from the P1 joints perturbed by U(±x°), "
                                               "as the perturbed test's (ours, for touch_event=push) | 0: the exact "
                                               "P1 pose (the paper)", legacy=0.0)
    ball_pool_size: int = param(64, "ball=random: training positions, each with its own q_fix (our choice)")
    test_ball_positions: int = param(16, "ball=random: held-out test positions (our choice)")
    eval_ball_positions: int = param(0, "ball=random: positions of the periodic evaluations, apart from the training "
                                        "pool and the tests, so the best policy is picked on balls it never trains "
                                        "on (ours; the laptop budget's 16) | 0: the training pool", legacy=0)
    backtrack: bool = param(True, "the paper's training-time contact trick (ContactBacktrack)")
    backtrack_buffer: int = param(5, "its circular buffer of contact-free poses (our choice; paper: 'short')")
    batch_size: int = param(32, "minibatch N_b (paper)")
    buffer_size: int = param(1_000_000, "replay capacity (our choice)")
    ddpg: DDPGConfig = node(lambda: DDPGConfig(compile="auto"),
                            "the DDPG / TD3 update (paper gamma 0.99; the rest as Lillicrap et al.; compile: auto)")
    sigma_trans: float = param(0.01, "exploration std of the translating joints, rad (paper)")
    sigma_rot: float = param(0.04, "exploration std of the wrist joints, rad (paper; wrist = last 3: our choice)")
    init_random_episodes: int = param(10, "uniformly random warm-up episodes (our choice)")
    updates_per_frame: float = param(1.0, "gradient updates per robot-step (our choice, as DDPG)")
    eval_every_episodes: int = param(50, "training episodes between noise-free evaluations (our choice)")
    eval_episodes: int = param(20, "episodes per evaluation (our choice; P1: from the ±3° perturbed pose)")
    best_window: int = param(3, "evaluations averaged into the score the best policy is picked on (our choice: 3, "
                                "60 episodes: one 20-episode evaluation moves by ±0.1 between equal policies)",
                             legacy=1)
    best_pick: str = param("latest", "the policy a new best score keeps (TrainerConfig.best_pick): latest | "
                                     "window_best (our choice: latest; the push budget: window_best, its policies "
                                     "swing between 0 and 1 from one evaluation to the next)", legacy="latest")
    policy_average: float = param(0.0, "weight of each update in the average of the actor's parameters that is "
                                       "evaluated and kept as the best and last policy (our choice: 0, the actor; "
                                       "the trainer's policy_average)", legacy=0.0)
    test_episodes: int = param(0, "test episodes; 0 = the paper's (P1 300 exact + 300 perturbed, P2 1000)")
    window: int = param(50, "training touching frequency over the last N episodes (our choice, the curve)")
    video_episodes: int = param(2, "test episodes of the best policy in test_video.mp4 (head cameras + overview; 0: none)")
    seed: int = param(0, "seed of the envs, networks, noise")
    threads: int = param(1, "torch threads (1 is fastest on a shared 2-core CPU)", affects_result=False)
    wandb_mode: str = param("offline", "wandb: offline | online | disabled", affects_result=False)
    wandb_group: str = param("", "wandb group of a grid of runs", affects_result=False)
    wandb_project: str = param("stagewise_trl", "wandb project (our choice)", affects_result=False)
    wandb_entity: str = param("", "wandb entity: a user or team (empty: wandb's default)", affects_result=False)
    wandb_name: str = param("", "wandb run name (empty: touch_<reward>_<protocol>_<algorithm>/seed<seed>)",
                            affects_result=False)
    progress: bool = param(True, "tqdm progress bar", affects_result=False)

    def __post_init__(self) -> None:
        choice("reward", self.reward, REWARDS)
        choice("protocol", self.protocol, PROTOCOLS)
        choice("algorithm", self.algorithm, ALGORITHMS)
        choice("ball", self.ball, BALLS)
        choice("touch_event", self.touch_event, TOUCH_EVENTS)
        choice("best_pick", self.best_pick, BEST_PICKS)
        self.ddpg.check_algorithm(self.algorithm)
        choice("wandb_mode", self.wandb_mode, WANDB_MODES)
        counts = {name: 1 for name in ("train_episodes", "num_envs", "episode_length", "backtrack_buffer",
                                        "eval_every_episodes", "eval_episodes", "window", "threads",
                                        "ball_pool_size", "test_ball_positions")}
        for name, low in {**counts, "eval_ball_positions": 0}.items():  # 0 evaluation positions: the pool's
            v = getattr(self, name)
            require(isinstance(v, int) and not isinstance(v, bool) and v >= low,
                    f"{name} must be an int >= {low}, got {v!r}")
        require(self.test_episodes >= 0 and self.init_random_episodes >= 0 and self.video_episodes >= 0,
                "test, init and video episodes must be >= 0")
        require(self.sigma_trans >= 0 and self.sigma_rot >= 0, "exploration sigmas must be >= 0")
        require(len(self.ball_xy) == 2, f"ball_xy needs 2 values (m), got {self.ball_xy}")
        require(not self.target_follows_ball or (self.reward == "r_cam" and self.ball == "fixed"),
                f"target_follows_ball moves r_cam's target with ball=fixed; got reward={self.reward!r}, "
                f"ball={self.ball!r} (r_cam_oracle's and r_cart's targets follow the ball already)")
        require(not self.push_goal_term or (self.touch_event == "push" and self.target_follows_ball),
                f"push_goal_term is a term of r_cam's following target at pushing; got touch_event="
                f"{self.touch_event!r}, target_follows_ball={self.target_follows_ball} (valid: touch_event='push' "
                f"with target_follows_ball=true, which needs reward='r_cam')")
        require(self.push_goal_slope < 0, f"push_goal_slope must be < 0 (a distance to the goal costs), got "
                                          f"{self.push_goal_slope!r}")
        require(not self.shaping_off_in_contact or (self.touch_event == "push" and self.reward != "r_sparsePen"),
                f"shaping_off_in_contact lifts a shaping term while the palm is on the ball, for touch_event=push; "
                f"got touch_event={self.touch_event!r}, reward={self.reward!r} (valid: touch_event='push' with "
                f"reward in {[r for r in REWARDS if r != 'r_sparsePen']})")
        require(self.train_perturbation_deg == 0 or self.protocol == "P1",
                f"train_perturbation_deg perturbs P1's fixed initial joints; got {self.train_perturbation_deg!r} with "
                f"protocol={self.protocol!r} (valid: 0, or protocol='P1', whose joints P2 draws uniformly already)")
        make_env("touch", ball_xy=tuple(self.ball_xy), protocol=self.protocol,  # an unreachable ball fails here
                 p1_perturbation_deg=self.train_perturbation_deg)  # a negative perturbation too
        self.trainer_config()

    @property
    def frames_per_batch(self) -> int:
        # a quarter episode per robot between update phases (our choice; the frames are rounded to it)
        return self.num_envs * max(1, self.episode_length // 4)

    def _frames(self, episodes: int) -> int:
        f = episodes * self.episode_length
        return -(-f // self.frames_per_batch) * self.frames_per_batch

    def trainer_config(self) -> TrainerConfig:
        # episodes are counted (paper); the frames bound them as if every episode ran to its time limit
        total = self._frames(self.train_episodes)
        every = self._frames(self.eval_every_episodes)
        return TrainerConfig(
            total_frames=total, total_episodes=self.train_episodes, eval_every_episodes=self.eval_every_episodes,
            frames_per_batch=self.frames_per_batch,
            init_random_frames=self._frames(self.init_random_episodes) if self.init_random_episodes else 0,
            updates_per_frame=self.updates_per_frame, batch_size=self.batch_size, buffer_size=self.buffer_size,
            eval_every_frames=every, eval_episodes=self.eval_episodes, best_window=self.best_window,
            best_pick=self.best_pick, policy_average=self.policy_average, checkpoint_every_frames=min(total, 5 * every),
            log_every_frames=every, out_dir=str(Path(self.out_dir) / "train"),
            exp_name=f"touch_{self.reward}_{self.protocol}_{self.algorithm}", wandb_mode=self.wandb_mode,
            wandb_group=self.wandb_group, wandb_project=self.wandb_project, wandb_entity=self.wandb_entity,
            wandb_name=self.wandb_name, seed=self.seed, num_threads=self.threads, progress=self.progress)

    def task_options(self) -> dict[str, Any]:
        """The touch env's options this run trains and tests with (the ball plan's come on top)."""
        return dict(protocol=self.protocol, episode_length=self.episode_length, touch_event=self.touch_event,
                    push_distance=self.push_distance, push_direction=tuple(self.push_direction))

    def planned_updates(self) -> int:
        """Gradient updates of the run if every episode runs to its time limit (the trainer's frame bound)."""
        cfg = self.trainer_config()
        return int((cfg.total_frames - cfg.init_random_frames) * cfg.updates_per_frame)

    @property
    def compiled(self) -> bool:
        """Whether the update is compiled: ddpg.compile=true, or auto with enough updates to repay it."""
        return self.ddpg.compiles(self.planned_updates())

    def test_plan(self) -> dict[str, tuple[int, float]]:
        """Test name -> (episodes, P1 perturbation in degrees)."""
        if self.protocol == "P1":
            n = self.test_episodes or 300
            return {"exact": (n, 0.0), "perturbed": (n, P1_TEST_PERTURBATION_DEG)}
        return {"random_initial": (self.test_episodes or 1000, 0.0)}


def run_key(cfg: TouchConfig) -> dict[str, Any]:
    """What stage 3's result depends on, from the fields' marks (a checkpoint of another key is not resumed)."""
    return {"stage": "touch", **result_key(cfg)}


def _analytic_q_fix(ball_xy) -> torch.Tensor:
    ball = np.array([ball_xy[0], ball_xy[1], scene.TABLE_HEIGHT + scene.BALL_RADIUS])
    return torch.as_tensor(scene.fixation_angles(ball), dtype=torch.float32)


def push_goal_q(cfg: TouchConfig) -> torch.Tensor:
    """The analytic gaze at the ball where a push leaves it: push_distance along push_direction from its start.

    Where r_cam's q_fix is learned, the goal is the task's statement, given in camera space as the gaze
    the head would hold on a goal mark; its analytic value stands in for that fixation.
    """
    distance, unit = check_push(cfg.push_distance, cfg.push_direction, cfg.ball_xy)
    return _analytic_q_fix(np.asarray(cfg.ball_xy, dtype=np.float64) + distance * np.asarray(unit))


def ball_positions(cfg: TouchConfig) -> dict[str, np.ndarray] | None:
    """ball=random: the training pool, the held-out test positions and, with ``eval_ball_positions``, the periodic
    evaluations' positions (x, y), drawn from the seed; else None."""
    if cfg.ball != "random":
        return None

    def draw(stream: int, n: int) -> np.ndarray:  # a stream of its own: the same positions for every reward
        rng = np.random.default_rng([cfg.seed, stream])
        (x0, x1), (y0, y1) = BALL_REGION
        return np.stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)], axis=1)

    xy = draw(3, cfg.ball_pool_size + cfg.test_ball_positions)
    positions = {"train": xy[:cfg.ball_pool_size], "test": xy[cfg.ball_pool_size:]}
    if cfg.eval_ball_positions:  # a stream apart: the pool and the tests stay those drawn without it
        positions["eval"] = draw(4, cfg.eval_ball_positions)
    return positions


def make_reward(reward: str, *, q_fix: torch.Tensor | None = None, f_eta: HandEyeMLP | None = None,
                q_fix_key: str | None = None, touch_key: str = "palm_touch",
                q_start: torch.Tensor | None = None, contact_key: str | None = None,
                q_goal: torch.Tensor | None = None, c_goal: float = C_CAM) -> list:
    """The reward transforms of ``reward`` (see the module docstring).

    r_cam reads q_fix from ``q_fix_key`` when given (ball=random: the head is held at each episode's
    q_fix, so ``"q_camera"``), else holds the tensor ``q_fix``. ``touch_key``: the flag that earns
    r_sparse (``palm_touch_strict`` with the strict touch event). ``q_start``: the analytic gaze at the
    ball's start, which makes r_cam's target follow the ball (:class:`FollowingCameraSpaceShaping`), and
    ``q_goal`` the gaze at the push's goal, which adds its goal term of slope ``c_goal``. ``contact_key``:
    the flag at whose steps a shaping term is 0 (``"palm_touch"`` with ``shaping_off_in_contact``);
    r_sparsePen has none.
    """
    choice("reward", reward, REWARDS)
    if reward == "r_cam":
        if (q_fix is None and q_fix_key is None) or f_eta is None:
            raise ValueError("r_cam needs q_fix (stage 1 on the ball) and f_eta (stage 2): run stages 0-2 first")
        keys = dict(touch_key=touch_key, contact_key=contact_key)
        if q_start is not None:
            shaping = FollowingCameraSpaceShaping(q_fix, q_start, q_goal=q_goal, c_goal=c_goal, **keys)
        elif q_fix_key is not None:
            shaping = CameraSpaceShaping(q_fix_key=q_fix_key, **keys)
        else:
            shaping = CameraSpaceShaping(q_fix, **keys)
        return [HandEyeLookup(f_eta), shaping]
    if reward == "r_cam_oracle":
        return [CameraSpaceShaping(q_fix_key=("privileged", "object_fixation_q_camera"),
                                   q_virt_key=("privileged", "hand_fixation_q_camera"), touch_key=touch_key,
                                   contact_key=contact_key)]
    if reward == "r_cart":
        return [CartesianShaping(touch_key=touch_key, contact_key=contact_key)]
    return [SparsePenalty(touch_key)]


@dataclasses.dataclass(frozen=True)
class BallPlan:
    """Where the ball lies and the head looks: env options of training and of the tests, and their record.

    ball=fixed: the head at q_fix (r_cam) or at the analytic ball fixation, the same in training and
    tests. ball=random: a pool of positions each with its gaze for training, another for the tests, and
    ``periodic`` the periodic evaluations' (a third pool, or the training one).
    ``record`` (q_fix, and the positions for ball=random) enters results.json and the resume key.
    """

    train: dict[str, Any]
    test: dict[str, Any]
    record: dict[str, Any]
    periodic: dict[str, Any]

    @classmethod
    def of(cls, cfg: TouchConfig, q_fix: torch.Tensor | dict[str, torch.Tensor] | None) -> BallPlan:
        """``q_fix``: stage 1's gaze at the ball, (3,) for ball=fixed, {"train": (N, 3), "test": (M, 3)[, "eval":
        (K, 3)]} for ball=random (``ball_positions``); only r_cam reads it (the others use the analytic gaze)."""
        positions = ball_positions(cfg)
        if positions is None:
            gaze = q_fix if cfg.reward == "r_cam" else _analytic_q_fix(cfg.ball_xy)
            opts = dict(ball_xy=tuple(cfg.ball_xy), camera_pose=tuple(float(v) for v in gaze))
            return cls(opts, opts, {"q_fix": [float(v) for v in gaze]}, opts)
        if cfg.reward == "r_cam":
            if not isinstance(q_fix, dict) or any(len(q_fix.get(k, ())) != len(positions[k]) for k in positions):
                sizes = ", ".join(f"{k!r}: {len(v)}" for k, v in positions.items())
                raise ValueError("ball=random with r_cam needs q_fix = {'train': (N, 3), 'test': (M, 3), ...}: stage "
                                 f"1's gaze at each of ball_positions(cfg)'s positions ({sizes})")
            gazes = {k: np.asarray(torch.as_tensor(q_fix[k]), dtype=np.float64) for k in positions}
        else:
            gazes = {k: np.stack([_analytic_q_fix(xy).numpy() for xy in v]) for k, v in positions.items()}
        pools = {k: dict(ball_pool=tuple(map(tuple, positions[k].tolist())),
                         camera_pool=tuple(map(tuple, gazes[k].astype(float).tolist()))) for k in positions}
        record = {"q_fix": {k: gazes[k].tolist() for k in positions},
                  "ball_positions": {k: positions[k].tolist() for k in positions}}
        return cls(pools["train"], pools["test"], record, pools.get("eval", pools["train"]))


def wandb_summary(results: Mapping[str, Any]) -> dict[str, float | None]:
    """A run's tests as flat scalars (``test/<policy>/<test>/success``, ...): its wandb summary."""
    out: dict[str, float | None] = {"test/random_policy_touch_rate": results["random_policy_touch_rate"],
                                    "train/episodes": results["train_episodes"]}
    for policy, tests in results["test"].items():
        for name, test in tests.items():
            for key, short in (("success_rate", "success"), ("palm_facing_share", "palm_facing"),
                               ("strict_touch_share", "strict_touch"), ("other_link_contact_rate", "other_link"),
                               ("failed_other_link", "failed_other_link"), ("failed_table", "failed_table"),
                               ("failed_free", "failed_free")):
                value = test.get(key)
                out[f"test/{policy}/{name}/{short}"] = None if value is None or value != value else float(value)
    return out


def run_touch(cfg: TouchConfig, *, q_fix: torch.Tensor | dict[str, torch.Tensor] | None = None,
              f_eta: HandEyeMLP | None = None, random_rate: dict | None = None) -> dict[str, Any]:
    """Train (resuming from ``out_dir/train``), test best and last policies, write ``results.json``.

    ``q_fix``: stage 1's gaze at the ball (see :meth:`BallPlan.of`); ``f_eta``: stage 2's hand-eye map.
    Both are read by r_cam only.
    """
    torch.set_num_threads(cfg.threads)
    plan = BallPlan.of(cfg, q_fix)
    reward = make_reward(cfg.reward, q_fix=q_fix if cfg.ball == "fixed" else None, f_eta=f_eta,
                         q_fix_key="q_camera" if cfg.ball == "random" else None,
                         touch_key=EVENT_FLAGS[cfg.touch_event],
                         q_start=_analytic_q_fix(cfg.ball_xy) if cfg.target_follows_ball else None,
                         contact_key="palm_touch" if cfg.shaping_off_in_contact else None,
                         q_goal=push_goal_q(cfg) if cfg.push_goal_term else None,
                         c_goal=cfg.push_goal_slope)  # fails early
    run = _TouchRun(cfg, plan, reward)
    try:
        return run.train_test_report(random_rate)
    finally:
        run.trainer.close()


class _TouchRun:
    """Stage 3's pieces, built from the config and the ball plan: its envs, networks, update and trainer."""

    def train_test_report(self, random_rate: dict | None) -> dict[str, Any]:
        """Train, test the last and best policies, and report; returns the results (also in results.json)."""
        cfg = self.cfg
        summary, wall = self.train()
        tests, best_actor = self.test(summary)
        options = {k: v for k, v in cfg.task_options().items() if k not in ("protocol", "episode_length")}
        random_rate = random_rate or random_touch_rate(cfg.protocol, episodes=200, num_envs=20, seed=cfg.seed + 7,
                                                       success_key=self.success_key, vectorized=cfg.vectorized,
                                                       **options, **self.plan.test)
        results = {"reward": cfg.reward, "protocol": cfg.protocol, "algorithm": cfg.algorithm, "seed": cfg.seed,
                   "touch_event": cfg.touch_event,
                   "train_episodes": summary["episodes"], "frames": summary["frames"], "updates": summary["updates"],
                   "wall_s": wall, "ball": cfg.ball, **self.plan.record, "test": tests,
                   "random_policy_touch_rate": random_rate["touch_rate"],
                   "eval_history": summary["eval_history"], "train_curve": self.counter.curve(),
                   "resumed_from": summary["resumed_from"], "config": to_dict(cfg)}
        self.report(results, best_actor or self.trainer.kept_actor)
        return results

    def __init__(self, cfg: TouchConfig, plan: BallPlan, reward: list) -> None:
        self.cfg, self.plan, self.reward = cfg, plan, reward
        self.success_key = EVENT_FLAGS[cfg.touch_event]  # the terminal event is what success counts
        base = cfg.task_options()
        self.train_options, self.test_options = dict(base, **plan.train), dict(base, **plan.test)
        if cfg.train_perturbation_deg:  # P1 only (TouchConfig); the tests set their own perturbation
            self.train_options["p1_perturbation_deg"] = cfg.train_perturbation_deg
        self.periodic_options = dict(base, **plan.periodic)
        self.spec = make_env("touch", **self.train_options).action_spec
        torch.manual_seed(cfg.seed)
        self.actor, critic = make_touch_actor(self.spec), make_touch_critic(self.spec)
        if cfg.algorithm == "td3":
            update = make_td3_update(self.actor, critic, self.spec, cfg.ddpg, planned_updates=cfg.planned_updates())
        else:
            update = make_ddpg_update(self.actor, critic, self.spec, cfg.ddpg, planned_updates=cfg.planned_updates())
        self.counter = TrainSuccessCounter(self.success_key, window=cfg.window)
        periodic = P1_TEST_PERTURBATION_DEG if cfg.protocol == "P1" else 0.0
        self.trainer = OffPolicyTrainer(
            cfg.trainer_config(), self.train_env, self.actor, update,
            exploration=make_exploration(self.spec, touch_sigma(sigma_trans=cfg.sigma_trans, sigma_rot=cfg.sigma_rot),
                                         seed=cfg.seed + 1),
            replay_buffer=make_replay_buffer(cfg.buffer_size),
            evaluation=EpisodeSuccess(self.eval_env(periodic, num_envs=min(cfg.eval_episodes, 10)),
                                      success_key=self.success_key, max_steps=cfg.episode_length),
            on_batch=[self.counter], run_config={**run_key(cfg), **plan.record})

    def train_env(self) -> TransformedEnv:
        cfg = self.cfg
        env = make_env("touch", num_envs=cfg.num_envs, seed=cfg.seed, vectorized=cfg.vectorized, **self.train_options)
        blind = ExcludeTransform(*privileged_leaves(env))  # after the reward: the learner never sees privileged
        extra = [ContactBacktrack(cfg.backtrack_buffer)] if cfg.backtrack else []
        return TransformedEnv(env, Compose(*[t.clone() for t in self.reward], blind, *extra))

    def eval_env(self, perturbation: float = 0.0, num_envs: int = 10, seed: int | None = None, held_out: bool = False):
        """A factory of evaluation envs: the tests' positions (``held_out``), else the periodic evaluations'.

        Without the reward's transforms: evaluations and tests count the terminal event and privileged values,
        which the reward does not change (the policy reads the env's observations only), so it would cost each
        step its transforms for nothing.
        """
        cfg = self.cfg
        seed = cfg.seed + 999 if seed is None else seed
        opts = dict(self.test_options if held_out else self.periodic_options)
        if cfg.protocol == "P1":
            opts["p1_perturbation_deg"] = perturbation
        return lambda: make_env("touch", num_envs=num_envs, seed=seed, vectorized=cfg.vectorized, **opts)

    def train(self) -> tuple[dict, float]:
        t0 = time.perf_counter()
        summary = self.trainer.train(keep_loggers_open=True)  # the tests' results go to the same wandb run
        return summary, time.perf_counter() - t0

    def test(self, summary: dict) -> tuple[dict[str, dict], Any]:
        """The noise-free tests of the last and (when evaluated) the best policy; returns them and the best actor."""
        cfg = self.cfg

        def test_all(policy, which: str) -> dict[str, dict]:
            return {name: touch_test(policy, self.eval_env(pert, num_envs=50, seed=cfg.seed + 20_000 + i, held_out=True),
                                     episodes=n, success_key=self.success_key,
                                     seed=cfg.seed + 20_000 + i, max_steps=cfg.episode_length,
                                     progress=f"test {which} policy, {name}" if cfg.progress else None)
                    for i, (name, (n, pert)) in enumerate(cfg.test_plan().items())}

        tests: dict[str, dict] = {}
        best_actor = None
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            tests["last"] = test_all(self.trainer.kept_actor, "last")  # the actor or its average
            if summary.get("best_policy") and Path(summary["best_policy"]).is_file():
                best_actor = make_touch_actor(self.spec)
                load_policy(summary["best_policy"], best_actor)
                tests["best"] = test_all(best_actor, "best")
        return tests, best_actor

    def report(self, results: dict, video_actor) -> None:
        """The curve and the test video beside ``results.json``, written last (atomically) with the video's path
        (None, with a warning, if recording failed)."""
        from stagewise_trl.plots import plot_touch_curve

        cfg = self.cfg
        out = Path(cfg.out_dir)
        plot_touch_curve(results, out / "touch_curve.png")
        if cfg.video_episodes:
            from stagewise_trl.video import record_touch_video

            opts = self.test_options
            if cfg.protocol == "P1":
                opts = dict(opts, p1_perturbation_deg=P1_TEST_PERTURBATION_DEG)
            try:
                with set_exploration_type(ExplorationType.DETERMINISTIC):
                    results["video"] = str(record_touch_video(video_actor, out / "test_video.mp4",
                                                              episodes=cfg.video_episodes, seed=cfg.seed + 30_000,
                                                              **opts))
            except Exception as err:  # noqa: BLE001 - a failed video must not cost the tested results
                results["video"] = None
                warnings.warn(f"the test video could not be recorded ({type(err).__name__}: {err}); "
                              f"results.json is written without it", RuntimeWarning, stacklevel=2)
        atomic_write_text(out / "results.json", json.dumps(results, indent=1))
        self.trainer.loggers.summarize(wandb_summary(results))
        self.trainer.loggers.log_files(video=results.get("video"), image=out / "touch_curve.png",
                                       step=results["frames"])
