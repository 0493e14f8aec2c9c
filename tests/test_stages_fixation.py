"""Stages 1 and 2 end to end on tiny budgets (artifacts, metrics, caching), q_fix, and their bad input.

The learning goals are shown by the full runs (README); here every piece must run and be finite.
"""

import dataclasses
import math

import pytest
import torch
from tensordict import TensorDict

from stagewise_trl.config import ConfigError
from stagewise_trl.hand_eye import HandEyeLearner
from stagewise_trl.models.fixation import resolve_conv_precision
from stagewise_trl.stages import autoencoder as stage0
from stagewise_trl.stages.cache import StageArtifactError
from stagewise_trl.stages.fixation import (
    ARTIFACT_KIND,
    HandFixationConfig,
    ObjectFixationConfig,
    load_fixation_policy,
    run_hand_fixation,
    run_object_fixation,
)
from stagewise_trl.stages.qfix import compute_q_fix, compute_q_fix_pool

torch.set_num_threads(1)

TINY = dict(image_size=32, policy_image_size=16, num_envs=2, episode_length=8, total_frames=64,
            frames_per_batch=16, init_random_frames=32, eval_every_frames=32, eval_episodes=2, test_scenes=4,
            checkpoint_every_frames=32, buffer_size=500, batch_size=8, channels=4, keypoints=2,
            wandb_mode="disabled", progress=False)


def _finite(tree):
    if isinstance(tree, dict):
        return all(_finite(v) for v in tree.values())
    if isinstance(tree, (list, tuple)):
        return all(_finite(v) for v in tree)
    return not isinstance(tree, float) or math.isfinite(tree)


@pytest.fixture(scope="module")
def autoencoder(tmp_path_factory):
    out = tmp_path_factory.mktemp("stage0") / "ae_32.pt"
    stage0.run(stage0.PretrainAutoencoderConfig(image_size=32, num_images=40, epochs=1, steps_per_episode=2,
                                                num_envs=2, out=str(out), log_dir=str(out.parent), progress=False))
    return out


def test_stage_1_runs_end_to_end_and_is_cached(tmp_path, autoencoder):
    cfg = ObjectFixationConfig(out_dir=str(tmp_path / "s1"), **TINY)
    out = run_object_fixation(cfg, autoencoder)
    assert not out["reused"] and (tmp_path / "s1" / "object_fixation.pt").is_file()
    test = out["test"]
    assert test["scenes"] == 4 and set(test) >= {"policy", "initial_gaze", "random_policy"}
    assert _finite(test) and 0 <= test["policy"]["final_median_px_left"] <= 23
    assert 0 <= test["policy"]["sure_share"] <= 1  # stage 1's test marks the scenes its detector was sure of
    assert out["train"]["frames"] == 64 and out["train"]["eval_history"]
    assert (tmp_path / "s1" / "train" / "logs").is_dir()
    again = run_object_fixation(cfg, autoencoder)
    assert again["reused"] and again["test"] == test
    # q_fix from the stage-1 artifact on the touch scene's ball
    q = compute_q_fix(out["artifact"], starts=3, steps=5)
    assert len(q["q_fix"]) == 3 and _finite(q) and q["starts"] == 3
    # the detector servo continues the policy's episode: the policy's own gaze is the one above
    with pytest.raises(ValueError, match=r"servo_iterations=1.*needs the stage-0 autoencoder: pass autoencoder="):
        compute_q_fix(out["artifact"], starts=3, steps=5, servo_iterations=1)
    servoed = compute_q_fix(out["artifact"], starts=3, steps=5, servo_iterations=1, autoencoder=autoencoder)
    assert servoed["policy"]["q_fix"] == q["q_fix"] and servoed["policy"]["error_deg"] == q["error_deg"]
    assert servoed["servo"]["iterations"] == 1 and len(servoed["servo"]["history"]) <= 1 and _finite(servoed)
    # ball=random's pool: one env fixates the positions in turn; its first episode is compute_q_fix's own
    other = (0.5, -0.2)
    pool = compute_q_fix_pool(out["artifact"], [(0.6, 0.1), other], starts=3, steps=5)
    assert pool["q_fix"][0] == q["q_fix"] and pool["error_deg"][0] == q["error_deg"]
    assert pool["ball_xy"] == [[0.6, 0.1], list(other)] and _finite(pool)
    assert pool["q_fix"][1] != q["q_fix"]  # the second episode showed the other ball (qfix checks where it was)
    actor, payload = load_fixation_policy(out["artifact"], "object")
    assert payload["env"]["image_size"] == 32
    # the policy is rebuilt with the convolution precision it trained with
    assert payload["networks"]["conv_precision"] == "fp32" == actor.module.encoder.conv_precision
    bf16 = run_object_fixation(dataclasses.replace(cfg, out_dir=str(tmp_path / "s1_bf16"), conv_precision="bf16"),
                               autoencoder)
    assert load_fixation_policy(bf16["artifact"], "object")[0].module.encoder.conv_precision == "bf16"
    with pytest.raises(StageArtifactError, match=r"trained on 32x32 images.*recipes/fixate_object.py image_size=64"):
        load_fixation_policy(out["artifact"], "object", image_size=64)


def test_stage_2_grows_D_and_fits_f_eta(tmp_path):
    cfg = HandFixationConfig(out_dir=str(tmp_path / "s2"), sample_threshold=-2.0, hand_eye_batch=4,
                             hand_eye_final_steps=5, hand_eye_test_poses=10, **TINY)
    out = run_hand_fixation(cfg)
    hand_eye = out["hand_eye"]
    d = hand_eye["dataset"]
    assert d["q_robot"].shape[1] == 7 and d["q_camera"].shape[0] == d["q_robot"].shape[0] > 0
    # threshold -2 is the reward's minimum: every step is a candidate, only exactly -2 is rejected
    assert hand_eye["candidates"] == 64 and hand_eye["dataset_size"] + hand_eye["rejected"] == 64
    assert _finite({k: v for k, v in hand_eye.items() if k not in ("model", "dataset")})
    assert hand_eye["error"]["poses"] == 10 and len(hand_eye["error"]["median_deg_per_joint"]) == 3
    assert hand_eye["activation"] == "tanh"  # so f_η is rebuilt as it was trained (recipes/touch.py)


def test_a_detector_fed_stage_1_carries_its_detector_and_stores_no_images(tmp_path, autoencoder):
    from torchrl.envs.utils import check_env_specs

    from stagewise_trl.artifacts import load_artifact, save_artifact
    from stagewise_trl.stages.fixation import ARTIFACT_KIND, fixation_detector, make_detector, make_policy_env

    cfg = ObjectFixationConfig(out_dir=str(tmp_path / "s1"), policy_input="detector", **TINY)
    out = run_object_fixation(cfg, autoencoder)
    assert _finite(out["test"]) and out["networks"]["policy_input"] == "detector"
    # the policy reads the detector's outputs only: its training transitions carry no image
    env = make_policy_env(cfg, seed=0, detector=make_detector(cfg, autoencoder))
    assert set(env.observation_spec.keys(True, True)) == {"q_camera", "object_px_left", "object_conf_left",
                                                 "object_px_right", "object_conf_right"}
    check_env_specs(env)
    env.close()
    # the artifact holds the detector: it rebuilds the same autoencoder, and q_fix runs from the file alone
    actor, payload = load_fixation_policy(out["artifact"], "object")
    assert actor.in_keys == ["object_px_left", "object_conf_left", "object_px_right", "object_conf_right", "q_camera"]
    rebuilt = fixation_detector(payload, "object").autoencoder
    trained = stage0.load_autoencoder(autoencoder)
    assert all(torch.equal(a, b) for a, b in zip(rebuilt.state_dict().values(), trained.state_dict().values()))
    q = compute_q_fix(out["artifact"], starts=2, steps=4)
    assert len(q["q_fix"]) == 3 and _finite(q)
    from stagewise_trl.stages.play import play_fixation

    replay = play_fixation(out["artifact"], stage=1, episodes=2, video=tmp_path / "s1.mp4")
    assert (tmp_path / "s1.mp4").stat().st_size > 0 and replay["scenes"] == 2
    # the pixel policy of the same config is another stage (its own key), and reads no detector
    assert fixation_detector({"networks": {}}, "object") is None
    # an artifact whose detector went missing names what it lacks and the command
    blob = load_artifact(out["artifact"], kind=ARTIFACT_KIND["object"])
    del blob["payload"]["detector"]
    broken = save_artifact(tmp_path / "broken.pt", blob["payload"], kind=ARTIFACT_KIND["object"], config=blob["config"])
    with pytest.raises(StageArtifactError, match=r"does not hold the detector's autoencoder.*recipes/fixate_object.py"):
        load_fixation_policy(broken, "object")


def test_a_detector_fed_stage_2_runs_and_its_env_needs_the_detector(tmp_path):
    from stagewise_trl.stages.fixation import make_policy_env

    cfg = HandFixationConfig(out_dir=str(tmp_path / "s2"), policy_input="detector", sample_threshold=-2.0,
                             hand_eye_batch=4, hand_eye_final_steps=5, hand_eye_test_poses=10, **TINY)
    out = run_hand_fixation(cfg)
    assert _finite(out["test"]) and out["hand_eye"]["dataset_size"] > 0 and "detector" not in out
    actor, _ = load_fixation_policy(out["artifact"], "hand")
    assert actor.in_keys[0] == "hand_px_left"
    with pytest.raises(ValueError, match="policy_input=detector policy reads the detector's outputs: pass its detector"):
        make_policy_env(cfg, seed=0)
    with pytest.raises(ConfigError, match="unknown policy_input 'keypoints'; valid: 'pixels', 'detector'"):
        ObjectFixationConfig(policy_input="keypoints")


def test_missing_stage_0_names_the_stage_the_file_and_the_command(tmp_path):
    cfg = ObjectFixationConfig(out_dir=str(tmp_path / "s1"), **TINY)
    with pytest.raises(StageArtifactError, match=r"stage 0.*not found.*recipes/pretrain_autoencoder.py"):
        run_object_fixation(cfg, tmp_path / "missing.pt")
    assert not (tmp_path / "s1").exists()


def test_a_missing_stage_1_artifact_names_the_command(tmp_path):
    with pytest.raises(StageArtifactError, match=r"stage 1 \(object fixation\).*recipes/fixate_object.py"):
        compute_q_fix(tmp_path / "nope.pt")


@pytest.mark.parametrize("threshold", [2.0, 2.5, -3.0])
def test_a_threshold_outside_the_reward_range_fails_at_start_up(threshold):
    with pytest.raises(ConfigError, match=r"sample_threshold .* must lie in \[-2, 2\)"):
        HandFixationConfig(sample_threshold=threshold)
    with pytest.raises(ValueError, match=r"must lie in \[-2, 2\)"):
        HandEyeLearner(threshold)


def test_policy_image_size_must_divide_the_detector_image_size():
    with pytest.raises(ConfigError, match="policy_image_size 24 must be even and divide image_size 64"):
        ObjectFixationConfig(policy_image_size=24)


def test_hand_eye_learner_keeps_only_pairs_above_the_threshold_and_fits_online():
    gen = torch.Generator().manual_seed(0)
    learner = HandEyeLearner(1.0, batch_size=8, lr=1e-2, seed=0)
    w = torch.randn(7, 3, generator=gen) * 0.3

    def batch(n):
        q_robot = torch.rand(n, 7, generator=gen) * 2 - 1
        reward = torch.rand(n, 1, generator=gen) * 4 - 2
        return TensorDict({"next": {"q_robot": q_robot, "q_camera": q_robot @ w, "reward": reward}}, [n])

    first = batch(200)
    learner(first)
    kept = int((first["next", "reward"] > 1.0).sum())
    assert len(learner) == kept and learner.rejected == 200 - kept and learner.updates == kept - 8 + 1
    assert torch.equal(learner.q_robot, first["next", "q_robot"][first["next", "reward"].squeeze(-1) > 1.0])
    for _ in range(30):
        learner(batch(200))
    test = torch.rand(100, 7, generator=gen) * 2 - 1
    err = (learner.model(test) - test @ w).abs().mean()
    assert err < 0.1, err
    # checkpointed: a restored learner continues with the same D and generator
    clone = HandEyeLearner(1.0, batch_size=8, lr=1e-2, seed=5)
    clone.load_state_dict(learner.state_dict())
    assert torch.equal(clone.q_camera, learner.q_camera) and clone.updates == learner.updates
    with pytest.raises(KeyError, match="no \\('next', 'q_robot'\\)"):
        learner(TensorDict({"next": {"reward": torch.zeros(2, 1)}}, [2]))


def test_final_fit_anneals_its_rate_and_ends_nearer_the_map_than_a_constant_rate():
    gen = torch.Generator().manual_seed(1)
    w = torch.randn(7, 3, generator=gen) * 0.3
    q_robot = torch.rand(2000, 7, generator=gen) * 2 - 1
    noisy = q_robot @ w + 0.05 * torch.randn(2000, 3, generator=gen)  # D's targets scatter around the map
    test = torch.rand(500, 7, generator=gen) * 2 - 1

    def fitted(**fit_kwargs):
        learner = HandEyeLearner(1.0, batch_size=8, lr=1e-2, seed=0)
        learner.q_robot, learner.q_camera = q_robot, noisy
        rates = []
        step = learner._step
        learner._step = lambda batch: rates.append((learner.optimizer.param_groups[0]["lr"], batch)) or step(batch)
        learner.fit(1500, **fit_kwargs)
        assert learner.optimizer.param_groups[0]["lr"] == 1e-2  # the optimizer is left at the learner's rate
        return (learner.model(test) - test @ w).pow(2).mean().sqrt(), rates

    constant, rates = fitted()
    assert {r for r, _ in rates} == {1e-2} and {b for _, b in rates} == {8}
    annealed, rates = fitted(batch_size=32, final_lr_share=0.01)
    assert rates[0] == (1e-2, 32) and rates[-1][0] == pytest.approx(1e-4, rel=0.01)
    assert all(a[0] >= b[0] for a, b in zip(rates, rates[1:]))
    assert annealed < 0.8 * constant, (annealed, constant)
    with pytest.raises(ValueError, match=r"final_lr_share 0 must lie in \(0, 1\]"):
        HandEyeLearner(1.0, batch_size=8).fit(1, final_lr_share=0)
    with pytest.raises(ConfigError, match=r"hand_eye_final_lr_share 1.5 must lie in \(0, 1\]"):
        HandFixationConfig(hand_eye_final_lr_share=1.5)


def test_fixation_error_runs_as_many_episodes_as_asked_not_one_rollout_per_episode():
    # a batched env gives one episode per sub-env per rollout: 5 episodes on 2 robots are 3 rollouts
    # (the loop once counted rollouts as episodes and ran 10x the final evaluation's episodes)
    from stagewise_trl.evaluation import FixationError
    from stagewise_trl.tasks import make_env

    env = make_env("object_fixation", num_envs=2, image_size=16, episode_length=3, seed=5)
    rollouts = []
    rollout = env.rollout
    env.rollout = lambda *a, **k: rollouts.append(1) or rollout(*a, **k)
    evaluation = FixationError(lambda: env, max_steps=3)
    errors = evaluation.final_errors(None, episodes=5, seed=7)
    assert len(rollouts) == 3
    assert all(v.shape == (5,) for v in errors.values())
    summary = evaluation(None, episodes=2, seed=7)
    assert len(rollouts) == 4 and 0 <= summary["final_median_px_left"]
    evaluation.close()


def test_the_mean_score_counts_a_lost_target_which_the_median_ignores():
    from stagewise_trl.evaluation import fixation_summary

    # 4 scenes: three fixated within 1 px, one where the target left the image (d_max = 44.5 px)
    errors = {f"{when}_{c}": torch.tensor([1.0, 1.0, 1.0, 44.5]) for when in ("final", "initial")
              for c in ("left", "right")}
    median, mean = fixation_summary(errors), fixation_summary(errors, statistic="mean")
    assert median["neg_fixation_error_px"] == -1.0
    assert mean["neg_fixation_error_px"] == pytest.approx(-(3 + 44.5) / 4) == -mean["final_mean_px"]
    with pytest.raises(ValueError, match="valid: median, mean"):
        fixation_summary(errors, statistic="p90")
    with pytest.raises(ConfigError, match="eval_statistic"):
        ObjectFixationConfig(eval_statistic="p90")


def test_the_sure_split_reports_the_errors_of_the_scenes_the_detector_was_sure_of():
    from stagewise_trl.evaluation import fixation_summary

    # 5 scenes: the detector sure of 3 at the start (fixated within 1-3 px), unsure of 2 (one lost)
    final = torch.tensor([1.0, 2.0, 3.0, 20.0, 44.5])
    errors = {**{f"{when}_{c}": final for when in ("final", "initial") for c in ("left", "right")},
              "final_lost": torch.tensor([False, False, False, False, True]),
              "initial_sure": torch.tensor([True, True, True, False, False])}
    out = fixation_summary(errors)
    assert out["sure_share"] == pytest.approx(0.6) and out["sure_lost_share"] == 0.0
    assert out["sure_final_median_px_left"] == 2.0 == out["sure_final_median_px_right"]
    assert out["sure_final_p90_px_left"] == pytest.approx(torch.tensor([1.0, 2.0, 3.0]).quantile(0.9).item())
    assert out["final_median_px_left"] == 3.0 and out["lost_share"] == pytest.approx(0.2)  # all scenes, as before
    none_sure = fixation_summary({**errors, "initial_sure": torch.zeros(5, dtype=torch.bool)})
    assert none_sure["sure_share"] == 0.0 and "sure_final_median_px_left" not in none_sure
    assert "sure_share" not in fixation_summary({k: v for k, v in errors.items() if k != "initial_sure"})


def test_the_sure_probe_is_left_out_where_it_did_not_see_the_tests_scenes(autoencoder, caplog):
    from stagewise_trl.stages.fixation import _sure_at_start, make_detector

    cfg = ObjectFixationConfig(**TINY)
    detector = make_detector(cfg, autoencoder)
    probe = _sure_at_start(cfg, detector, scenes=3, seed=4, learned={f"initial_{c}": torch.full((3,), -1.0)
                                                                      for c in ("left", "right")})
    assert probe == {} and "did not see the test's scenes" in caplog.text


def test_fixation_error_marks_sure_scenes_from_the_detectors_first_frame():
    from torchrl.envs import TransformedEnv

    from stagewise_trl.evaluation import FixationError
    from stagewise_trl.tasks import make_env
    from stagewise_trl.transforms import DifferenceDetector

    detector = DifferenceDetector()

    def env_fn():
        return TransformedEnv(make_env("hand_fixation", num_envs=2, image_size=16, episode_length=2, seed=5),
                              detector.clone())

    keys = detector.confidence_keys
    errors = FixationError(env_fn, target="hand", max_steps=2, confidence_keys=keys,
                           min_confidence=0.0).final_errors(None, episodes=3, seed=1)
    assert errors["initial_sure"].tolist() == [True] * 3  # every confidence reaches 0
    first = env_fn()
    first.set_seed(1)
    start = first.reset()
    expected = torch.cat([start[k].reshape(2, -1) for k in keys], -1).ge(0.5).any(-1)
    sure = FixationError(env_fn, target="hand", max_steps=2, confidence_keys=keys).final_errors(None, episodes=2, seed=1)
    assert sure["initial_sure"].tolist() == expected.tolist()
    with pytest.raises(KeyError, match=r"FixationError \(its env's detector\): missing input key"):
        FixationError(lambda: make_env("hand_fixation", num_envs=2, image_size=16, episode_length=2, seed=5),
                      target="hand", max_steps=2, confidence_keys=keys).final_errors(None, episodes=2, seed=1)
    with pytest.raises(ValueError, match=r"min_confidence must be a finite number in \[0, 1\], got 1.5"):
        FixationError(env_fn, target="hand", min_confidence=1.5)


def test_a_field_added_later_keeps_older_artifacts_at_its_default():
    # an artifact made before eval_statistic existed must still be reused at the value it had (median)
    from stagewise_trl.stages.fixation import _stage_config

    assert "eval_statistic" not in _stage_config(ObjectFixationConfig(eval_statistic="median"))
    assert "hand_eye_activation" not in _stage_config(HandFixationConfig(hand_eye_activation="relu"))
    assert _stage_config(HandFixationConfig())["hand_eye_activation"] == "tanh"  # the new default retrains
    assert _stage_config(ObjectFixationConfig(eval_statistic="mean"))["eval_statistic"] == "mean"
    # conv_precision: the key holds the resolved precision; fp32 is what older artifacts trained with
    assert "conv_precision" not in _stage_config(ObjectFixationConfig(conv_precision="fp32"))
    assert _stage_config(ObjectFixationConfig(conv_precision="bf16"))["conv_precision"] == "bf16"
    # aux_lr_final_share: a constant auxiliary rate (1.0) is what older artifacts trained with
    assert "aux_lr_final_share" not in _stage_config(ObjectFixationConfig())
    assert _stage_config(ObjectFixationConfig(aux_lr_final_share=0.1))["aux_lr_final_share"] == 0.1
    with pytest.raises(ConfigError, match=r"aux_lr_final_share must lie in \(0, 1\], got 0.0"):
        ObjectFixationConfig(aux_lr_final_share=0.0)
    resolved = _stage_config(ObjectFixationConfig(conv_precision="auto")).get("conv_precision", "fp32")
    assert resolved == resolve_conv_precision("auto")
    with pytest.raises(ConfigError, match="unknown conv_precision 'fp16'; valid: 'auto', 'fp32', 'bf16'"):
        ObjectFixationConfig(conv_precision="fp16")


def test_a_policy_that_loses_the_target_fails_its_test_whatever_its_median():
    from tensordict.nn import TensorDictModule

    from stagewise_trl.stages.fixation import evaluate_fixation

    cfg = HandFixationConfig(image_size=32, policy_image_size=16, episode_length=12, max_lost_share=0.1)

    class LookAway(torch.nn.Module):  # pans and tilts as far as each step allows
        def forward(self, q_camera):
            return torch.full_like(q_camera, cfg.action_bound)

    actor = TensorDictModule(LookAway(), in_keys=["q_camera"], out_keys=["action"])
    with pytest.warns(RuntimeWarning, match=r"lost the target in \d+% of its 6 test scenes"):
        test = evaluate_fixation(cfg, actor, scenes=6, seed=3)
    assert test["failed"] and test["lost_share"] > 0.1 == cfg.max_lost_share
    assert test["policy"]["lost_share"] == test["lost_share"]
    assert not evaluate_fixation(HandFixationConfig(image_size=32, policy_image_size=16, episode_length=1),
                                 TensorDictModule(lambda q: torch.zeros_like(q), in_keys=["q_camera"],
                                                  out_keys=["action"]), scenes=6, seed=3)["failed"]


def test_networks_that_do_not_read_q_camera_ignore_it_and_load_as_trained(tmp_path, autoencoder):
    from stagewise_trl.artifacts import load_artifact, save_artifact
    from stagewise_trl.stages.fixation import ARTIFACT_KIND, build_networks

    images = torch.randint(0, 256, (5, 16, 16, 3), dtype=torch.uint8)
    gaze = TensorDict(pixels_left=images, pixels_right=images.flip(1), q_camera=torch.zeros(5, 3),
                      action=torch.full((5, 3), 0.05), batch_size=[5])
    turned = gaze.clone().set("q_camera", torch.full((5, 3), 0.3))
    runs = {}
    for choice in ("both", "critic", "none"):
        cfg = ObjectFixationConfig(out_dir=str(tmp_path / choice), q_camera_input=choice, **TINY)
        out = run_object_fixation(cfg, autoencoder)
        assert _finite(out["test"]) and out["networks"]["q_camera_input"] == choice
        actor, _ = load_fixation_policy(out["artifact"], "object")  # rebuilt with the inputs it trained with
        _, critic, _ = build_networks(cfg, actor.spec["action"], None)
        with torch.no_grad():
            runs[choice] = [(actor(td.clone())["action"], critic(td.clone())["state_action_value"])
                            for td in (gaze, turned)]
    # the same images: the same move (and value) wherever the head points, unless the network reads q_camera
    for choice, (actor_reads, critic_reads) in {"both": (True, True), "critic": (False, True),
                                                "none": (False, False)}.items():
        (a0, q0), (a1, q1) = runs[choice]
        assert torch.equal(a0, a1) != actor_reads and torch.equal(q0, q1) != critic_reads, choice
    with pytest.raises(ConfigError, match=r"unknown q_camera_input 'actor'; valid: 'both', 'critic', 'none'"):
        ObjectFixationConfig(q_camera_input="actor")
    # an artifact from before the option: both networks read q_camera, and it loads so
    blob = load_artifact(tmp_path / "both" / "object_fixation.pt", kind=ARTIFACT_KIND["object"])
    del blob["payload"]["networks"]["q_camera_input"]
    older = save_artifact(tmp_path / "older.pt", blob["payload"], kind=ARTIFACT_KIND["object"], config=blob["config"])
    assert load_fixation_policy(older, "object")[0].module.reads_q_camera


def test_stage_1_with_a_parameter_average_keeps_the_average_encoder_included(tmp_path, autoencoder):
    from stagewise_trl.artifacts import load_artifact
    from stagewise_trl.stages.fixation import _stage_config

    plain = ObjectFixationConfig(out_dir=str(tmp_path / "plain"), policy_average=0.0,
                                 **{**TINY, "eval_every_frames": 6400})
    averaged = dataclasses.replace(plain, out_dir=str(tmp_path / "avg"), policy_average=0.2)
    assert "policy_average" not in _stage_config(plain) and _stage_config(averaged)["policy_average"] == 0.2
    assert ObjectFixationConfig().policy_average == 1e-3 and HandFixationConfig().policy_average == 0.0
    with pytest.raises(ConfigError, match=r"policy_average must lie in \[0, 1\), got 1.0"):
        dataclasses.replace(plain, policy_average=1.0)
    runs = {name: run_object_fixation(cfg, autoencoder) for name, cfg in (("plain", plain), ("avg", averaged))}
    # without evaluations the stage keeps the last policy: the average (the encoder's weights too), not the actor
    for name, out in runs.items():
        last = load_artifact(tmp_path / name / "train" / "last_policy.pt", kind="policy")["payload"]["actor"]
        kept = load_artifact(out["artifact"], kind=ARTIFACT_KIND["object"])["payload"]["actor"]
        assert kept.keys() == last.keys() and all(torch.equal(kept[k], last[k]) for k in kept)
    plain_actor = load_artifact(runs["plain"]["artifact"], kind=ARTIFACT_KIND["object"])["payload"]["actor"]
    averaged_actor = load_artifact(runs["avg"]["artifact"], kind=ARTIFACT_KIND["object"])["payload"]["actor"]
    encoder = [k for k in plain_actor if "encoder" in k]
    assert encoder and not all(torch.equal(plain_actor[k], averaged_actor[k]) for k in encoder)
