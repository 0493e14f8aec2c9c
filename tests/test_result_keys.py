"""What a result depends on is marked at each field, and every cache / resume key is derived from the marks.

``data/result_keys_v1.json`` holds the keys that the earlier hand-kept field lists produced for the
recipe's laptop and paper configs: derived keys must equal them, so artifacts and checkpoints made
before the marks are still reused.
"""

import dataclasses
import json
from pathlib import Path

import pytest
from recipe_loader import load_recipe

from stagewise_trl.config import node, param, result_key
from stagewise_trl.hydra_config import compose
from stagewise_trl.models import make_touch_actor, make_touch_critic
from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update, make_td3_update
from stagewise_trl.stages.fixation import _stage_config
from stagewise_trl.stages.touch import run_key
from stagewise_trl.tasks import make_env
from stagewise_trl.trainer import resume_key

V1 = json.loads((Path(__file__).parent / "data" / "result_keys_v1.json").read_text())
# options added since, at their legacy values (what the v1 keys describe): stage1.ball_share=0 (the scenes
# before the ball share), touch.best_window=1 (the best policy picked on each evaluation alone), the fixation
# stages' eval_from_share=0 (evaluations from the start) and random_policy_scenes=0 (the floor on every
# test scene), touch.ddpg.lr_final_share=1 (constant rates, P1's before its decay), stage 1's gamma 0.9 with
# q_camera read by actor and critic, the actor itself kept and its detector regression at 1e-3; and stage 2's
# D and f_η as they were (threshold 1.8, then 5000 steps of batch 32 at the constant rate)
LEGACY = ["stage1.ball_share=0", "touch.best_window=1", "touch.ddpg.lr_final_share=1",
          "stage2.sample_threshold=1.8", "stage2.hand_eye_final_steps=5000", "stage2.hand_eye_final_batch=32",
          "stage2.hand_eye_final_lr_share=1.0",
          *(f"{stage}.{key}=0" for stage in ("stage1", "stage2") for key in ("eval_from_share", "random_policy_scenes")),
          "stage1.policy_input=pixels", "stage2.policy_input=pixels", "stage1.ddpg.gamma=0.9",
          "stage1.q_camera_input=both", "stage1.policy_average=0", "stage1.aux_lr=0.001"]
OVERRIDES = {"laptop_P1_ddpg": LEGACY, "paper_P2_td3": ["budget=paper", "protocol=P2", "algorithm=td3", *LEGACY]}
load_recipe("touch")  # registers the recipe's config for compose()


@pytest.mark.parametrize("name", sorted(OVERRIDES))
def test_derived_keys_equal_the_keys_of_the_hand_kept_lists(name):
    cfg = compose("touch", OVERRIDES[name])
    spec = make_env("touch").action_spec
    t = cfg.touch
    if t.algorithm == "td3":
        update = make_td3_update(make_touch_actor(spec), make_touch_critic(spec), spec, t.ddpg)
    else:
        update = make_ddpg_update(make_touch_actor(spec), make_touch_critic(spec), spec, t.ddpg,
                                  planned_updates=t.planned_updates())
    stage1_update = make_ddpg_update(make_touch_actor(spec), make_touch_critic(spec), spec, cfg.stage1.ddpg)
    derived = {"stage1": _stage_config(cfg.stage1), "stage2": _stage_config(cfg.stage2), "touch_run": run_key(t),
               "touch_trainer": resume_key(t.trainer_config(), update.hparams(), run_key(t)),
               "stage1_update": stage1_update.hparams()}
    assert json.loads(json.dumps(derived, sort_keys=True)) == V1[name]


def test_a_field_that_does_not_affect_the_result_leaves_every_key_unchanged():
    base = compose("touch", [])
    moved = compose("touch", ["threads=2", "progress=false", "wandb_mode=disabled", "out_dir=elsewhere",
                              "touch.vectorized=false", "touch.ddpg.compile=true"])
    assert run_key(moved.touch) == run_key(base.touch)
    assert _stage_config(moved.stage1) == _stage_config(base.stage1)
    assert resume_key(moved.touch.trainer_config(), {}, {}) == resume_key(base.touch.trainer_config(), {}, {})
    # a result field does change them, the nested update's by its own name
    tuned = compose("touch", ["touch.ddpg.tau=0.005", "stage1.ddpg.actor_lr=1e-4"])
    assert run_key(tuned.touch)["tau"] == 0.005 and run_key(base.touch)["tau"] == 0.001
    assert _stage_config(tuned.stage1)["actor_lr"] == 1e-4


def test_a_field_added_later_enters_the_key_only_away_from_its_legacy_value():
    cfg = compose("touch", [])
    assert _stage_config(cfg.stage1)["ball_share"] == 0.25  # the default since the option: stage 1 trains anew
    assert "ball_share" not in _stage_config(compose("touch", ["stage1.ball_share=0"]).stage1)
    assert "ball_share" not in _stage_config(cfg.stage2)
    assert "loss_function" not in run_key(cfg.touch)  # the update's l2 loss from before the field existed
    assert run_key(dataclasses.replace(cfg.touch, ddpg=DDPGConfig(loss_function="l1", compile="auto")))[
        "loss_function"] == "l1"
    # the update's own resume key always held it
    spec = make_env("touch").action_spec
    assert make_ddpg_update(make_touch_actor(spec), make_touch_critic(spec), spec).hparams()["loss_function"] == "l2"


def test_a_resumed_run_may_extend_its_length_but_not_change_what_it_learns():
    from stagewise_trl.trainer import TrainerConfig

    short, longer = TrainerConfig(total_frames=1000), TrainerConfig(total_frames=2000)
    assert resume_key(short, {}, {}) == resume_key(longer, {}, {})
    assert resume_key(short, {}, {}) != resume_key(TrainerConfig(total_frames=1000, batch_size=64), {}, {})
    assert "total_frames" in result_key(short)  # it changes the result: a sweep folder tells it apart


def test_a_nested_config_may_not_repeat_a_parent_field():
    @dataclasses.dataclass
    class Clash:
        gamma: float = param(0.5, "a field the node also has")
        ddpg: DDPGConfig = node(DDPGConfig, "the update")

    with pytest.raises(TypeError, match=r"repeats the fields \['gamma'\]"):
        result_key(Clash())
