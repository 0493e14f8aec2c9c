"""Stages 1 and 2: fixating the object and the hand from raw pixels (paper §III-C, §III-D).

Both stages share one MDP (state: both camera images and q_camera; action: Δq_camera) and one
recipe: DDPG with inverting gradients through the project's trainer, the reward computed by
transforms from a weakly supervised detector — the autoencoder's anomaly for the object (eq. 6),
the image difference around a finger move for the hand (eq. 7). Stage 2 also grows the data set D
of (q_robot, q_camera) pairs with a high fixation reward and fits the hand-eye map f_η on it
(:class:`~stagewise_trl.hand_eye.HandEyeLearner`).

The policy (our choice, see :class:`~stagewise_trl.models.TargetEncoder`): a keypoint encoder on
half-resolution images (32x32; the detector keeps 64x64) that outputs where the target is in each
camera, trained by regression on the detector outputs stored with each transition
(:class:`~stagewise_trl.objectives.auxiliary.DetectorRegression`), and actor/critic MLPs on top,
trained by DDPG (``q_camera_input``: stage 1's actor reads the target's features alone, its critic
q_camera too). The detector is the reward's and the encoder's teacher only: the policy never
receives its output. ``policy_input=detector`` (ours, beside the paper's pixel policy) feeds the
same actor/critic MLPs the detector's outputs instead (:class:`~stagewise_trl.models.fixation.
DetectorFeatures`): no encoder, no images in the replay buffer, and the stage-1 artifact carries the
detector's autoencoder, so the policy (detector + MLP) runs from the file alone. Nothing privileged
enters the training env (``privileged`` is excluded before the replay buffer); the evaluation envs
keep it to score the policy.

Each stage is cached by its configuration (:func:`~stagewise_trl.stages.cache.cached_stage`) and
resumes from its trainer checkpoint after a crash.
"""

from __future__ import annotations

import dataclasses
import logging
import time
import warnings
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import Compose, ExcludeTransform, TransformedEnv

from stagewise_trl.artifacts import ArtifactError, load_artifact
from stagewise_trl.config import choice, node, param, require, result_key, to_dict
from stagewise_trl.evaluation import SCORE_STATISTICS, FixationError, fixation_summary
from stagewise_trl.exploration import make_exploration
from stagewise_trl.hand_eye import HandEyeLearner, hand_eye_error_deg
from stagewise_trl.loggers import WANDB_MODES
from stagewise_trl.models import load_autoencoder
from stagewise_trl.models.autoencoder import autoencoder_from_payload, autoencoder_payload
from stagewise_trl.models.fixation import (
    CONV_PRECISIONS,
    Q_CAMERA_INPUTS,
    make_detector_fixation_actor_critic,
    make_target_fixation_actor_critic,
    resolve_conv_precision,
)
from stagewise_trl.models.mlp import HAND_EYE_ACTIVATIONS
from stagewise_trl.objectives.auxiliary import AuxiliaryUpdate, DetectorRegression
from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update
from stagewise_trl.stages.autoencoder import artifact_key
from stagewise_trl.stages.cache import StageArtifactError, cached_stage
from stagewise_trl.tasks import make_env
from stagewise_trl.trainer import OffPolicyTrainer, TrainerConfig, load_policy, make_replay_buffer
from stagewise_trl.transforms import AnomalyDetector, DifferenceDetector, FixationReward
from stagewise_trl.transforms.images import DownsampleImages

__all__ = ["ObjectFixationConfig", "HandFixationConfig", "run_object_fixation", "run_hand_fixation",
           "load_fixation_policy", "policy_config", "fixation_detector", "make_policy_env", "evaluate_fixation",
           "privileged_leaves", "POLICY_INPUTS", "TEST_SEED_OFFSET"]

log = logging.getLogger("stagewise_trl.stages.fixation")

TASK = {"object": "object_fixation", "hand": "hand_fixation"}
ARTIFACT_KIND = {"object": "object_fixation_policy", "hand": "hand_fixation_policy"}
RECIPE = {"object": "python recipes/fixate_object.py", "hand": "python recipes/fixate_hand.py"}
POLICY_INPUTS = ("pixels", "detector")
# The final test's held-out scenes: seed + this (our choice), far from the training and evaluation streams.
TEST_SEED_OFFSET = 50_000


def _fixation_ddpg(gamma: float) -> DDPGConfig:
    """The fixation stages' DDPG update (our choice): tau 0.005, actor_lr 3e-4, critic_lr 1e-3; gamma per stage."""
    return DDPGConfig(gamma=gamma, tau=0.005, actor_lr=3e-4, critic_lr=1e-3)


@dataclasses.dataclass
class ObjectFixationConfig:
    """Stage 1: object fixation from pixels (DDPG + inverting gradients, eq.-6 reward from the anomaly)."""

    out_dir: str = param("runs/fixate_object", "folder of the stage's artifact, checkpoint and logs",
                         affects_result=False)
    image_size: int = param(64, "rendered camera size, the detector's input (our choice; = stage 0's)")
    policy_image_size: int = param(32, "images the policy sees, area-downsampled (our choice: 4x cheaper convs)")
    policy_input: str = param("pixels", "what the policy sees: pixels (the paper: both camera images, through the "
                                        "keypoint encoder) | detector (ours: the reward's detector outputs, position "
                                        "and confidence per camera; still weakly supervised, the detector needs no "
                                        "label)", legacy="pixels")
    q_camera_input: str = param("critic", "which networks read q_camera beside the target's features: critic (our "
                                          "choice: the actor servos on the image alone, without a pull towards the "
                                          "training scenes' typical gaze; benchmarks/RESULTS.md) | both (the state "
                                          "the paper's MDP holds) | none", legacy="both")
    num_envs: int = param(4, "robots stepped per env call (our choice)")
    episode_length: int = param(30, "steps per fixation episode (our choice; the paper gives none)")
    action_bound: float = param(0.1, "max |Δq_camera| per joint and step, rad (our choice, ≈5.7°)")
    ball_share: float = param(0.25, "share of training and test scenes showing the touch task's ball on the table "
                                    "at a random reachable place, the scene q_fix is taken on (our choice; 0: "
                                    "random objects above the table only, as the paper describes stage 1)",
                              legacy=0.0)
    total_frames: int = param(48_000, "env steps in all (our choice, sized for a CPU; the paper: 200 000 "
                                      "iterations on a GPU)")
    frames_per_batch: int = param(120, "frames between update phases (our choice: one episode of 4 robots)")
    init_random_frames: int = param(2_400, "uniformly random warm-up frames (our choice)")
    updates_per_frame: float = param(0.5, "gradient updates per frame (our choice)")
    batch_size: int = param(32, "minibatch (our choice, = the paper's N_b of the touch stage)")
    buffer_size: int = param(50_000, "replay capacity, transitions of ≈12 KB (our choice)")
    noise_sigma: float = param(0.02, "Gaussian exploration std on Δq_camera, rad (our choice)")
    ddpg: DDPGConfig = node(lambda: _fixation_ddpg(gamma=0.2),
                            "the DDPG update (our choice: gamma 0.2, a fixation takes 2-3 steps of <= action_bound "
                            "and each step's reward depends only on where it ends, so a near-greedy value loses "
                            "nothing and sharpens the action gradient (0.9, then 0.5 before: benchmarks/RESULTS.md); "
                            "tau 0.005; actor_lr 3e-4; critic_lr 1e-3)")
    aux_lr: float = param(5e-3, "encoder Adam learning rate of the detector regression (our choice: 5e-3 for "
                                "stage 1, with the average below sharper than 1e-3 on five paired seeds of six, "
                                "the target lost in 0-7 % of the scenes against 0-11.5 %; 2e-3, 3e-3 and 1e-2 "
                                "between or behind: benchmarks/RESULTS.md)")
    aux_lr_final_share: float = param(1.0, "the detector regression's rate at the end of training as a share of "
                                           "aux_lr, reached linearly (our choice: 1.0, constant)", legacy=1.0)
    keypoints: int = param(8, "soft-argmax keypoints of the encoder (our choice)")
    channels: int = param(8, "conv channels of the encoder (our choice: 16 triples the FLOPs)")
    conv_precision: str = param("fp32", "the encoder's convolutions: fp32 | bf16 | auto (= bf16 where the CPU has "
                                        "it natively). Our choice: fp32 (bf16 speeds the updates, not the "
                                        "collection that bounds the stage)", legacy="fp32")
    policy_average: float = param(1e-3, "weight of each update in the average of the actor's parameters (encoder "
                                        "included) that is evaluated and kept, the trainer's policy_average (our "
                                        "choice: 1e-3, about the last 1000 of ≈ 11 000 updates; sharper on 4 seeds "
                                        "of 5 and the target lost less often on every seed: benchmarks/RESULTS.md; "
                                        "0: the actor itself)", legacy=0.0)
    eval_every_frames: int = param(6_000, "frames between noise-free evaluations (our choice)")
    eval_episodes: int = param(80, "episodes per periodic evaluation (our choice: picks the best policy)")
    eval_from_share: float = param(0.5, "evaluations from this share of total_frames on (our choice: the middle; "
                                        "no stage of seeds 0-2 had its best policy earlier)", legacy=0.0)
    eval_statistic: str = param("mean", "best-policy score over the evaluation's episodes: mean | median (our "
                                        "choice: the mean counts the scenes where the target was lost)",
                                legacy="median")
    test_scenes: int = param(200, "held-out scenes of the final evaluation (our choice: 200)")
    random_policy_scenes: int = param(50, "scenes of the final test's random-policy floor, at most test_scenes "
                                          "(our choice: 50, a reference, not the result; 0: test_scenes)", legacy=0)
    max_lost_share: float = param(0.1, "the final test fails (reported, with a warning) when the policy ends with "
                                       "the target out of view in more than this share of its scenes, whatever "
                                       "its median (our choice)", affects_result=False)
    checkpoint_every_frames: int = param(6_000, "frames between checkpoints (our choice)")
    seed: int = param(0, "seed of the envs, networks and noise")
    threads: int = param(1, "torch threads (1 is fastest on a shared 2-core CPU)", affects_result=False)
    wandb_mode: str = param("offline", "wandb: offline | online | disabled", affects_result=False)
    wandb_group: str = param("", "wandb group (our choice: none)", affects_result=False)
    wandb_project: str = param("stagewise_trl", "wandb project (our choice)", affects_result=False)
    wandb_entity: str = param("", "wandb entity: a user or team (empty: wandb's default)", affects_result=False)
    progress: bool = param(True, "tqdm progress bar", affects_result=False)
    overwrite: bool = param(False, "retrain even if out_dir holds an artifact of this config", affects_result=False)
    keep_checkpoint: bool = param(False, "keep the training checkpoint (replay buffer included) once the stage's "
                                         "artifact exists (our choice: removed, it is only needed to resume)",
                                  affects_result=False)

    target = "object"

    def __post_init__(self) -> None:
        require(isinstance(self.image_size, int) and self.image_size > 0, "image_size must be a positive int")
        require(self.policy_image_size > 0 and self.image_size % self.policy_image_size == 0
                and self.policy_image_size % 2 == 0,
                f"policy_image_size {self.policy_image_size} must be even and divide image_size {self.image_size}")
        for name in ("num_envs", "episode_length", "batch_size", "buffer_size", "keypoints", "channels",
                     "eval_episodes", "test_scenes", "threads"):
            require(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        require(0.0 <= self.ball_share <= 1.0, f"ball_share must lie in [0, 1], got {self.ball_share}")
        require(0.0 <= self.eval_from_share <= 1.0, f"eval_from_share must lie in [0, 1], got {self.eval_from_share}")
        require(0.0 <= self.max_lost_share <= 1.0, f"max_lost_share must lie in [0, 1], got {self.max_lost_share}")
        require(self.action_bound > 0 and self.noise_sigma >= 0 and self.aux_lr > 0,
                "action_bound and aux_lr must be > 0, noise_sigma >= 0")
        require(0.0 < self.aux_lr_final_share <= 1.0,
                f"aux_lr_final_share must lie in (0, 1], got {self.aux_lr_final_share}")
        choice("wandb_mode", self.wandb_mode, WANDB_MODES)
        choice("eval_statistic", self.eval_statistic, SCORE_STATISTICS)
        choice("conv_precision", self.conv_precision, CONV_PRECISIONS)
        choice("policy_input", self.policy_input, POLICY_INPUTS)
        choice("q_camera_input", self.q_camera_input, tuple(Q_CAMERA_INPUTS))
        require(self.ddpg.compile != "true", "ddpg.compile=true does not apply to the fixation stages: their actor "
                                            "and critic share an encoder, which the compiled update does not handle")
        self.trainer_config()  # validates the schedule (multiples of frames_per_batch, ...)

    @property
    def task(self) -> str:
        return TASK[self.target]

    def trainer_config(self) -> TrainerConfig:
        return TrainerConfig(
            total_frames=self.total_frames, frames_per_batch=self.frames_per_batch,
            init_random_frames=self.init_random_frames, updates_per_frame=self.updates_per_frame,
            batch_size=self.batch_size, buffer_size=self.buffer_size, eval_every_frames=self.eval_every_frames,
            eval_episodes=self.eval_episodes,
            eval_after_frames=int(self.eval_from_share * self.total_frames) // self.frames_per_batch * self.frames_per_batch,
            checkpoint_every_frames=self.checkpoint_every_frames,
            log_every_frames=self.frames_per_batch * 10, out_dir=str(Path(self.out_dir) / "train"),
            exp_name=f"fixate_{self.target}", wandb_mode=self.wandb_mode, wandb_group=self.wandb_group,
            wandb_project=self.wandb_project, wandb_entity=self.wandb_entity,
            seed=self.seed, num_threads=self.threads, progress=self.progress, policy_average=self.policy_average)

    def env_options(self) -> dict[str, Any]:
        """The MDP's options, shared by every fixation task (ball_fixation too)."""
        return dict(image_size=self.image_size, episode_length=self.episode_length, action_bound=self.action_bound)

    def scene_options(self) -> dict[str, Any]:
        """Options of the stage's own task (its scene distribution)."""
        return {"ball_share": self.ball_share}

    @property
    def artifact_path(self) -> Path:
        return Path(self.out_dir) / f"{self.task}.pt"


@dataclasses.dataclass
class HandFixationConfig(ObjectFixationConfig):
    """Stage 2: hand fixation from pixels (eq.-7 reward from the finger-move difference) and f_η."""

    out_dir: str = param("runs/fixate_hand", "folder of the stage's artifact, checkpoint and logs",
                         affects_result=False)
    sample_threshold: float = param(1.7, "a (q_robot, q_camera) pair joins D when the fixation reward is above "
                                         "this, in [-2, 2) (our choice: the two cameras' offsets sum to < 6.7 px "
                                         "at 64x64; 1.6-1.9 measured, benchmarks/RESULTS.md)")
    hand_eye_batch: int = param(32, "f_η minibatch N_bf (paper)")
    hand_eye_lr: float = param(1e-3, "f_η Adam learning rate (our choice)")
    hand_eye_final_steps: int = param(60_000, "f_η steps on the final D after stage 2 (our choice; D no longer "
                                              "grows)")
    hand_eye_final_batch: int = param(128, "their minibatch (our choice: 4× N_bf)", legacy=32)
    hand_eye_final_lr_share: float = param(0.01, "their rate falls on a cosine from hand_eye_lr to this share of it "
                                                 "(our choice, annealing the online fit's noise; 1: constant)",
                                           legacy=1.0)
    hand_eye_test_poses: int = param(500, "held-out arm poses scoring f_η against the analytic angles (issue)")
    ball_share: float = param(0.0, "unused: the hand scenes show no object (must be 0)", legacy=0.0)
    hand_eye_activation: str = param("tanh", "f_η's hidden activation: tanh | relu (our choice; the paper names "
                                             "none; ReLU's 5-unit layer can lose its units for good)",
                                     legacy="relu")
    ddpg: DDPGConfig = node(lambda: _fixation_ddpg(gamma=0.9),
                            "the DDPG update (our choice: gamma 0.9; the rest as stage 1's)")
    q_camera_input: str = param("both", "which networks read q_camera beside the target's features: both (our "
                                        "choice for stage 2) | critic | none", legacy="both")
    policy_average: float = param(0.0, "weight of each update in the average of the actor's parameters that is "
                                       "evaluated and kept (our choice for stage 2: 0, the actor itself)", legacy=0.0)
    aux_lr: float = param(1e-3, "encoder Adam learning rate of the detector regression (our choice for stage 2: "
                                "1e-3; 5e-3 with an average left f_eta no better on 3 seeds: benchmarks/RESULTS.md)")

    target = "hand"

    def scene_options(self) -> dict[str, Any]:
        return {}

    def __post_init__(self) -> None:
        super().__post_init__()
        require(self.ball_share == 0.0, f"ball_share={self.ball_share}: the hand scenes show no object (set 0)")
        require(-2.0 <= self.sample_threshold < 2.0,
                f"sample_threshold {self.sample_threshold} must lie in [-2, 2), the eq.-7 reward's range")
        require(self.hand_eye_batch >= 1 and self.hand_eye_lr > 0 and self.hand_eye_final_steps >= 0
                and self.hand_eye_final_batch >= 1 and self.hand_eye_test_poses >= 1,
                "hand-eye batches, lr, steps and test poses must be positive")
        require(0.0 < self.hand_eye_final_lr_share <= 1.0,
                f"hand_eye_final_lr_share {self.hand_eye_final_lr_share} must lie in (0, 1]: the share of "
                "hand_eye_lr the final fit ends at")
        choice("hand_eye_activation", self.hand_eye_activation, tuple(HAND_EYE_ACTIVATIONS))


# -- envs ----------------------------------------------------------------------------------------------
def privileged_leaves(env) -> list:
    """Every ``("privileged", ...)`` leaf key of ``env``: TorchRL's ExcludeTransform takes leaves, not a sub-TensorDict."""
    return [("privileged", *((k,) if isinstance(k, str) else k))
            for k in env.observation_spec["privileged"].keys(True, True)]


def _after_keys(target: str) -> list[str]:
    return ["pixels_left_after", "pixels_right_after"] if target == "hand" else []


def make_policy_env(cfg: ObjectFixationConfig, *, seed: int, num_envs: int | None = None, detector=None,
                    task: str | None = None, keep_privileged: bool = False, **options: Any) -> TransformedEnv:
    """The fixation env as the policy sees it: images downsampled to ``policy_image_size``.

    With ``detector``, the detector (on the full-size images) and the fixation reward run first, so the
    transitions carry the reward and the detector outputs (the encoder's regression labels, or the
    observation of a ``policy_input=detector`` policy, which needs it and no downsampling). Without
    ``keep_privileged`` the ``privileged`` truths are removed: that is the training env, where a
    detector-fed policy's transitions keep no images either.
    """
    reads_detector = cfg.policy_input == "detector"
    if reads_detector and detector is None:
        raise ValueError(f"{cfg.task}: a policy_input=detector policy reads the detector's outputs: pass its detector "
                         "(stages.fixation.make_detector, or fixation_detector of its artifact)")
    scene_options = cfg.scene_options() if task is None else {}
    env = make_env(task or cfg.task, num_envs=num_envs or cfg.num_envs, seed=seed,
                   **{**cfg.env_options(), **scene_options, **options})
    transforms = []
    if detector is not None:
        transforms += [detector, FixationReward(cfg.image_size, target=cfg.target)]
    if not reads_detector:
        transforms.append(DownsampleImages(factor=cfg.image_size // cfg.policy_image_size))
    dropped: list = _after_keys(cfg.target)
    if not keep_privileged:
        dropped += privileged_leaves(env)
        if reads_detector:
            dropped += ["pixels_left", "pixels_right"]
    if dropped:
        transforms.append(ExcludeTransform(*dropped))
    return TransformedEnv(env, Compose(*transforms))


def make_detector(cfg: ObjectFixationConfig, autoencoder_path: str | Path | None):
    if cfg.target == "hand":
        return DifferenceDetector()
    try:
        model = load_autoencoder(autoencoder_path, image_size=cfg.image_size)
    except ArtifactError as err:
        raise StageArtifactError(f"stage 0 (the object-free autoencoder) is needed by stage 1: {err}. Make it with: "
                                 f"python recipes/pretrain_autoencoder.py image_size={cfg.image_size} "
                                 f"out={autoencoder_path}") from err
    return AnomalyDetector(model)


def build_networks(cfg: ObjectFixationConfig, action_spec, detector):
    """(actor, critic, encoder): the pixel policy's encoder is trained on the detector; a detector-fed one has none."""
    if cfg.policy_input == "detector":
        actor, critic = make_detector_fixation_actor_critic(
            action_spec, detector_image_size=cfg.image_size, position_keys=detector.position_keys,
            confidence_keys=detector.confidence_keys, q_camera_input=cfg.q_camera_input)
        return actor, critic, None
    return make_target_fixation_actor_critic(action_spec, image_size=cfg.policy_image_size, channels=cfg.channels,
                                             keypoints=cfg.keypoints, conv_precision=cfg.conv_precision,
                                             q_camera_input=cfg.q_camera_input)


def _policy_detector(cfg: ObjectFixationConfig, detector):
    """A copy of ``detector`` for another env (a transform has one parent) where the policy reads it, else None."""
    return detector.clone() if cfg.policy_input == "detector" else None


# -- evaluation ------------------------------------------------------------------------------------------
@torch.no_grad()
def evaluate_fixation(cfg: ObjectFixationConfig, actor, *, scenes: int, seed: int, detector=None) -> dict[str, Any]:
    """Final fixation error (px) on ``scenes`` held-out scenes: the policy, the initial gaze, a random policy.

    ``detector``: the stage's detector (copied into the test envs). A ``policy_input=detector`` policy
    reads it; on stage 1 it also marks the scenes it is sure of at the start (``sure_*`` errors)."""
    from torchrl.envs import ExplorationType, set_exploration_type

    evaluation = FixationError(lambda: make_policy_env(cfg, seed=seed, num_envs=min(scenes, 10), keep_privileged=True,
                                                       detector=_policy_detector(cfg, detector)),
                               target=cfg.target, max_steps=cfg.episode_length, image_size=cfg.image_size)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        learned = evaluation.final_errors(actor, episodes=scenes, seed=seed)
    if cfg.target == "object" and detector is not None:
        learned.update(_sure_at_start(cfg, detector, scenes=scenes, seed=seed, learned=learned))
    # uniform actions over the bounds: the floor, on the first random_policy_scenes of the same scenes
    random = evaluation.final_errors(None, episodes=min(cfg.random_policy_scenes or scenes, scenes), seed=seed)
    evaluation.close()
    policy = fixation_summary(learned)
    initial = {k.replace("initial_", ""): v for k, v in policy.items() if k.startswith("initial_")}
    initial["within_2px_both"] = float(torch.stack([learned[f"initial_{c}"] for c in ("left", "right")]
                                                   ).le(2.0).all(0).float().mean())
    rand = fixation_summary(random)
    lost = policy["lost_share"]
    failed = lost > cfg.max_lost_share
    if failed:
        msg = (f"{cfg.task}: the policy lost the target in {lost:.0%} of its {scenes} test scenes (more than "
               f"max_lost_share={cfg.max_lost_share:.0%}); its median error "
               f"({policy['final_median_px_left']:.2f} / {policy['final_median_px_right']:.2f} px) leaves them out. "
               "Train the stage longer, or check its detector")
        log.warning(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return {"scenes": scenes, "failed": failed, "lost_share": lost,
            "policy": {k: v for k, v in policy.items() if not k.startswith("initial_")},
            "initial_gaze": initial,
            "random_policy": {k: v for k, v in rand.items() if not k.startswith("initial_")}}


def _sure_at_start(cfg: ObjectFixationConfig, detector, *, scenes: int, seed: int, learned: dict) -> dict:
    """``initial_sure`` of the test's scenes: the detector's first-frame confidence reaches 0.5 in a camera.

    The same scenes one step long, so the detector runs on their first frames only (on every test step
    it cost the test ≈ 10-20 s of its 25); checked to be the test's scenes by their initial errors, and
    left out, with a warning, where they are not (the test's figures do not depend on it)."""
    env = make_policy_env(dataclasses.replace(cfg, episode_length=1), seed=seed, num_envs=min(scenes, 10),
                          keep_privileged=True, detector=detector.clone())
    reward = next(t for t in env.transform.transforms if isinstance(t, FixationReward))  # its threshold is "sure"
    probe = FixationError(lambda: env, target=cfg.target, max_steps=1, image_size=cfg.image_size,
                          confidence_keys=detector.confidence_keys, min_confidence=reward.min_confidence)
    first = probe.final_errors(None, episodes=scenes, seed=seed)
    probe.close()
    if not all(torch.equal(first[f"initial_{c}"], learned[f"initial_{c}"]) for c in ("left", "right")):
        log.warning("%s: the sure-scene probe did not see the test's scenes; the test reports no sure_* errors",
                    cfg.task)
        return {}
    return {"initial_sure": first["initial_sure"]}


# -- the stages ------------------------------------------------------------------------------------------
def _train(cfg: ObjectFixationConfig, detector, on_batch=(), run_config=None):
    torch.manual_seed(cfg.seed)
    spec = make_env(cfg.task, image_size=8, action_bound=cfg.action_bound).action_spec  # (3,) Δq_camera
    actor, critic, encoder = build_networks(cfg, spec, detector)
    update = make_ddpg_update(actor, critic, spec, cfg.ddpg)
    if encoder is not None:  # the pixel policy's encoder learns where the detector sees the target
        update = AuxiliaryUpdate(update, DetectorRegression(encoder, position_keys=detector.position_keys,
                                                            confidence_keys=detector.confidence_keys,
                                                            detector_image_size=cfg.image_size), lr=cfg.aux_lr,
                                lr_final_share=cfg.aux_lr_final_share)
    evaluation = FixationError(lambda: make_policy_env(cfg, seed=cfg.seed + 777, keep_privileged=True,
                                                       detector=_policy_detector(cfg, detector)),
                               target=cfg.target, max_steps=cfg.episode_length, image_size=cfg.image_size,
                               statistic=cfg.eval_statistic)
    trainer = OffPolicyTrainer(
        cfg.trainer_config(), lambda: make_policy_env(cfg, seed=cfg.seed, detector=detector), actor, update,
        exploration=make_exploration(spec, cfg.noise_sigma, seed=cfg.seed + 1),
        replay_buffer=make_replay_buffer(cfg.buffer_size), evaluation=evaluation, on_batch=on_batch,
        run_config=run_config or {})
    t0 = time.perf_counter()
    summary = trainer.train()
    summary["wall_s"] = time.perf_counter() - t0
    trainer.close()
    if Path(summary.get("best_policy") or "").is_file():
        load_policy(summary["best_policy"], actor)  # the best evaluated policy, not the last
    elif trainer.kept_actor is not actor:  # unevaluated, averaged: the last average, as the trainer kept it
        actor.load_state_dict(trainer.kept_actor.state_dict())
    return actor, summary


def _stage_config(cfg: ObjectFixationConfig, **extra: Any) -> dict[str, Any]:
    # the key holds the precision the stage trains with (auto resolved on this machine)
    resolved = dataclasses.replace(cfg, conv_precision=resolve_conv_precision(cfg.conv_precision))
    return {"stage": cfg.task, **result_key(resolved), **extra}


def _payload(cfg, actor, summary, test, detector) -> dict[str, Any]:
    payload = {"actor": actor.state_dict(),
               "networks": {"policy_image_size": cfg.policy_image_size, "channels": cfg.channels,
                            "keypoints": cfg.keypoints, "conv_precision": resolve_conv_precision(cfg.conv_precision),
                            "policy_input": cfg.policy_input, "q_camera_input": cfg.q_camera_input},
               "env": {"task": cfg.task, **cfg.env_options()}, "config": to_dict(cfg),
               "train": {k: summary[k] for k in ("frames", "updates", "episodes", "best_score", "eval_history",
                                                 "wall_s") if k in summary},
               "test": test}
    if cfg.policy_input == "detector" and isinstance(detector, AnomalyDetector):
        # the policy reads this detector: its autoencoder travels with it (q_fix, replay)
        payload["detector"] = {"autoencoder": autoencoder_payload(detector.autoencoder)}
    return payload


def run_object_fixation(cfg: ObjectFixationConfig, autoencoder_path: str | Path) -> dict[str, Any]:
    """Stage 1, cached by its config and stage 0's artifact; returns the artifact payload (+ ``artifact``)."""
    torch.set_num_threads(cfg.threads)
    detector = make_detector(cfg, autoencoder_path)  # fails at once, naming stage 0, if it is missing
    config = _stage_config(cfg, autoencoder=artifact_key(load_artifact(autoencoder_path, kind="autoencoder")["config"]))

    def build() -> dict[str, Any]:
        actor, summary = _train(cfg, detector, run_config=config)
        test = evaluate_fixation(cfg, actor, scenes=cfg.test_scenes, seed=cfg.seed + TEST_SEED_OFFSET,
                                 detector=detector)
        return _payload(cfg, actor, summary, test, detector)

    out = cached_stage(cfg.artifact_path, kind=ARTIFACT_KIND["object"], config=config, build=build,
                       overwrite=cfg.overwrite)
    _drop_checkpoint(cfg)
    return {**out, "artifact": str(cfg.artifact_path)}


def run_hand_fixation(cfg: HandFixationConfig) -> dict[str, Any]:
    """Stage 2 and f_η, cached by config; the artifact holds the policy, D and f_η."""
    torch.set_num_threads(cfg.threads)
    config = _stage_config(cfg)

    def build() -> dict[str, Any]:
        learner = HandEyeLearner(cfg.sample_threshold, batch_size=cfg.hand_eye_batch, lr=cfg.hand_eye_lr,
                                 seed=cfg.seed + 3, activation=cfg.hand_eye_activation)
        detector = DifferenceDetector()
        actor, summary = _train(cfg, detector, on_batch=[learner], run_config=config)
        online = hand_eye_error_deg(learner.model, poses=cfg.hand_eye_test_poses, seed=cfg.seed + 60_000)
        if len(learner) >= cfg.hand_eye_batch:
            final_loss = learner.fit(cfg.hand_eye_final_steps, batch_size=cfg.hand_eye_final_batch,
                                     final_lr_share=cfg.hand_eye_final_lr_share)  # 0 steps: the online loss
        else:  # a too-short stage 2: f_η stays (nearly) untrained, which the reported error shows
            log.warning("stage 2: D holds %d pairs (< batch %d): f_eta was not fitted; train stage 2 longer",
                        len(learner), cfg.hand_eye_batch)
            final_loss = float("nan")
        fitted = hand_eye_error_deg(learner.model, poses=cfg.hand_eye_test_poses, seed=cfg.seed + 60_000)
        test = evaluate_fixation(cfg, actor, scenes=cfg.test_scenes, seed=cfg.seed + TEST_SEED_OFFSET,
                                 detector=detector)
        payload = _payload(cfg, actor, summary, test, detector)
        payload.update(hand_eye={"model": learner.model.state_dict(), "activation": cfg.hand_eye_activation,
                                 "dataset": {"q_robot": learner.q_robot, "q_camera": learner.q_camera},
                                 **learner.summary(), "final_loss": final_loss,
                                 "error_online": online, "error": fitted})
        return payload

    out = cached_stage(cfg.artifact_path, kind=ARTIFACT_KIND["hand"], config=config, build=build,
                       overwrite=cfg.overwrite)
    _drop_checkpoint(cfg)
    return {**out, "artifact": str(cfg.artifact_path)}


def _drop_checkpoint(cfg: ObjectFixationConfig) -> None:
    """Once the artifact exists, its training checkpoint (hundreds of MB of images) only costs disk."""
    checkpoint = Path(cfg.trainer_config().out_dir) / "checkpoint.pt"
    if not cfg.keep_checkpoint and checkpoint.is_file():
        checkpoint.unlink()
        log.info("removed %s: the stage's artifact exists (keep_checkpoint=true keeps it)", checkpoint)


def load_fixation_policy(path: str | Path, target: str = "object", *, image_size: int | None = None):
    """(actor, payload) from a stage-1/2 artifact; a missing or incompatible one names the stage and command."""
    from stagewise_trl.stages.cache import load_stage_artifact

    stage = {"object": "stage 1 (object fixation)", "hand": "stage 2 (hand fixation)"}[target]
    art = load_stage_artifact(path, kind=ARTIFACT_KIND[target], stage=stage, command=RECIPE[target],
                              required=("actor", "networks", "env"))
    payload = art["payload"]
    env = payload["env"]
    if image_size is not None and env["image_size"] != image_size:
        raise StageArtifactError(f"{stage} artifact {path} was trained on {env['image_size']}x{env['image_size']} "
                                 f"images, this run uses {image_size}x{image_size}. Make a matching one with: "
                                 f"{RECIPE[target]} image_size={image_size}")
    cfg = policy_config(payload)
    spec = make_env(env["task"], image_size=8, action_bound=env["action_bound"]).action_spec
    actor, _, _ = build_networks(cfg, spec, fixation_detector(payload, target, source=str(path)))
    actor.load_state_dict(payload["actor"])
    return actor.eval(), payload


def policy_config(payload: dict[str, Any], cls: type[ObjectFixationConfig] | None = None,
                  **overrides: Any) -> ObjectFixationConfig:
    """The policy's MDP and networks as a stage-1/2 artifact's payload saved them (``overrides`` on top), as a
    ``cls`` (default :class:`ObjectFixationConfig`; :class:`HandFixationConfig` for stage 2's env)."""
    env, nets = payload["env"], payload["networks"]
    return (cls or ObjectFixationConfig)(**{
        "image_size": env["image_size"], "action_bound": env["action_bound"], "episode_length": env["episode_length"],
        "policy_image_size": nets["policy_image_size"], "channels": nets["channels"], "keypoints": nets["keypoints"],
        "conv_precision": nets.get("conv_precision", "fp32"),  # as trained (older artifacts: fp32)
        "policy_input": nets.get("policy_input", "pixels"),
        "q_camera_input": nets.get("q_camera_input", "both"), **overrides})  # older artifacts: both read it


def fixation_detector(payload: dict[str, Any], target: str, *, source: str = "the artifact"):
    """The detector a ``policy_input=detector`` policy of a stage-1/2 payload reads (None for a pixel policy)."""
    if payload["networks"].get("policy_input", "pixels") != "detector":
        return None
    if target == "hand":
        return DifferenceDetector()
    if "detector" not in payload:
        raise StageArtifactError(f"stage 1 artifact {source}: its policy reads the object detector, but the artifact "
                                 f"does not hold the detector's autoencoder. Retrain it with: {RECIPE['object']}")
    return AnomalyDetector(autoencoder_from_payload(payload["detector"]["autoencoder"],
                                                    f"the detector of stage 1 artifact {source}"))
