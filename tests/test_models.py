"""Network sizes, key wiring and the fixation actor's shared (detached) encoder."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from stagewise_trl.models import (
    HandEyeMLP,
    make_fixation_actor_critic,
    make_touch_actor,
    make_touch_critic,
)
from stagewise_trl.objectives import InvertingGradientDDPGLoss
from stagewise_trl.objectives.update import DDPGUpdate


def _linear_sizes(module):
    return [(m.in_features, m.out_features) for m in module.modules() if isinstance(m, torch.nn.Linear)]


def test_touch_networks_have_paper_sizes_and_linear_output():
    spec = Bounded(low=-0.09, high=0.09, shape=(7,))
    actor, critic = make_touch_actor(spec), make_touch_critic(spec)
    assert _linear_sizes(actor) == [(10, 200), (200, 150), (150, 7)]
    assert _linear_sizes(critic) == [(17, 250), (250, 200), (200, 1)]
    assert not isinstance(list(actor.module.net)[-1], (torch.nn.Tanh, torch.nn.ReLU))
    td = TensorDict({"q_camera": torch.randn(5, 3), "q_robot": torch.randn(5, 7)}, [5])
    actor(td)
    critic(td)
    assert td["action"].shape == (5, 7) and td["state_action_value"].shape == (5, 1)
    assert _linear_sizes(HandEyeMLP()) == [(7, 10), (10, 5), (5, 3)]
    assert HandEyeMLP()(torch.randn(4, 7)).shape == (4, 3)
    # tanh by default (ReLU's 5-unit layer died in a seed); relu rebuilds older artifacts' f_η
    assert any(isinstance(m, torch.nn.Tanh) for m in HandEyeMLP().modules())
    assert any(isinstance(m, torch.nn.ReLU) for m in HandEyeMLP(activation="relu").modules())
    with pytest.raises(ValueError, match="valid: tanh, relu"):
        HandEyeMLP(activation="gelu")


def _pixel_batch(b, size=32):
    return TensorDict({"pixels_left": torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8),
                       "pixels_right": torch.randint(0, 256, (b, size, size, 3), dtype=torch.uint8),
                       "q_camera": torch.randn(b, 3), "action": torch.rand(b, 3) * 0.1 - 0.05}, [b])


def test_fixation_actor_reads_critic_encoder_without_gradient():
    spec = Bounded(low=-0.05, high=0.05, shape=(3,))
    actor, critic = make_fixation_actor_critic(spec, image_size=(32, 32))
    assert actor.module.encoder is critic.module.encoder
    td = _pixel_batch(4)
    critic(td.clone())
    out = actor(td.clone())
    assert out["action"].shape == (4, 3)
    out["action"].sum().backward()
    assert all(p.grad is None for p in critic.module.encoder.parameters())
    assert all(p.grad is not None for p in actor.module.pi.parameters())
    # leading batch dims are kept ([T, B] from a collector)
    td2 = _pixel_batch(6).reshape(2, 3)
    assert actor(td2)["action"].shape == (2, 3, 3)


def _fixation_loss(seed):
    torch.manual_seed(seed)
    spec = Bounded(low=-0.05, high=0.05, shape=(3,))
    actor, critic = make_fixation_actor_critic(spec, image_size=(32, 32))
    loss = InvertingGradientDDPGLoss(actor, critic)
    loss.make_value_estimator(gamma=0.99)
    return actor, critic, loss


def _fixation_transition_batch(b=8):
    td = _pixel_batch(b)
    td["next"] = _pixel_batch(b).exclude("action")
    td["next", "reward"] = torch.randn(b, 1)
    td["next", "done"] = torch.zeros(b, 1, dtype=torch.bool)
    td["next", "terminated"] = torch.zeros(b, 1, dtype=torch.bool)
    return td


def test_fixation_networks_train_in_the_loss_with_shared_params_once():
    actor, critic, loss = _fixation_loss(0)
    update = DDPGUpdate(loss, actor_lr=1e-3, critic_lr=1e-3, tau=0.01)
    ids = [id(p) for g in update.optimizer.param_groups for p in g["params"]]
    assert len(ids) == len(set(ids))  # the shared encoder appears once (critic group)
    td = _fixation_transition_batch()
    enc_before = critic.module.encoder.convs[0].weight.detach().clone()
    pi_before = actor.module.pi[0].weight.detach().clone()
    fast = update(td.clone())
    loss.fast = False
    slow = loss(td.clone())
    assert torch.isfinite(fast["loss_value"]) and torch.isfinite(slow["loss_value"])
    assert not torch.equal(enc_before, critic.module.encoder.convs[0].weight)
    assert not torch.equal(pi_before, actor.module.pi[0].weight)


def test_encoder_reuse_inside_the_loss_gives_the_same_losses_and_gradients():
    actor, critic, loss = _fixation_loss(1)
    for params in (loss.target_actor_network_params, loss.target_value_network_params):
        for p in params.values(True, True):
            p.data.add_(0.01)  # targets differ from the online nets (both copies of the shared encoder alike)
    td = _fixation_transition_batch()
    calls = {"n": 0}
    online_convs = critic.module.encoder.convs

    def count(_module, _inputs, _output):  # the loss's copies (targets, detached critic) carry it too
        calls["n"] += 1

    online_convs.register_forward_hook(count)
    results = {}
    for name, run in (("cached", lambda t: loss(t)), ("uncached", lambda t: loss._forward(t))):
        loss.zero_grad(set_to_none=True)
        calls["n"] = 0
        out = run(td.clone())
        (out["loss_actor"] + out["loss_value"]).backward()
        results[name] = (out.detach(), {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None},
                         calls["n"])
    loss.fast = False
    loss.zero_grad(set_to_none=True)
    out = loss(td.clone())
    (out["loss_actor"] + out["loss_value"]).backward()
    results["torchrl"] = (out.detach(), {n: p.grad.clone() for n, p in loss.named_parameters() if p.grad is not None},
                          None)
    ref_out, ref_grads, _ = results["uncached"]
    for name in ("cached", "torchrl"):
        out, grads, _ = results[name]
        for key in ("loss_actor", "loss_value", "target_value"):
            assert torch.allclose(out[key], ref_out[key], atol=1e-6), (name, key)
        assert grads.keys() == ref_grads.keys()
        assert all(torch.allclose(grads[k], ref_grads[k], atol=1e-6) for k in grads), name
    # conv passes: s for Q(s,a), pi(s), Q(s,pi(s)) and s' for pi'(s'), Q'(s',.) = 5 without reuse;
    # with it, once on s and once on s' (target actor and critic share the target encoder copy)
    assert results["uncached"][2] == 5 and results["cached"][2] == 2


def _pixel_transition_batch(seed=0, n=8):
    g = torch.Generator().manual_seed(seed)

    def obs():
        return {**{f"pixels_{c}": torch.randint(0, 256, (n, 32, 32, 3), generator=g, dtype=torch.uint8)
                   for c in ("left", "right")},
                "q_camera": torch.randn(n, 3, generator=g) * 0.3,
                **{f"object_px_{c}": torch.rand(n, 2, generator=g) * 63 for c in ("left", "right")},
                **{f"object_conf_{c}": torch.rand(n, 1, generator=g) for c in ("left", "right")}}

    return TensorDict({**obs(), "action": torch.randn(n, 3, generator=g) * 0.05,
                       "next": {**obs(), "reward": torch.randn(n, 1, generator=g),
                                "done": torch.zeros(n, 1, dtype=torch.bool),
                                "terminated": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def test_auxiliary_update_runs_the_encoder_once_on_the_batch_and_trains_as_rl_then_auxiliary():
    import copy

    from stagewise_trl.models.fixation import make_target_fixation_actor_critic
    from stagewise_trl.objectives.auxiliary import AuxiliaryUpdate, DetectorRegression
    from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update

    spec = Bounded(low=-0.1, high=0.1, shape=(3,))
    torch.manual_seed(3)
    nets = make_target_fixation_actor_critic(spec)
    twin_actor, twin_critic, twin_encoder = copy.deepcopy(nets)
    actor, critic, encoder = nets
    joint = AuxiliaryUpdate(make_ddpg_update(actor, critic, spec, DDPGConfig(tau=0.01)), DetectorRegression(encoder))
    rl = make_ddpg_update(twin_actor, twin_critic, spec, DDPGConfig(tau=0.01))
    aux_loss = DetectorRegression(twin_encoder)
    aux_opt = torch.optim.Adam(list(aux_loss.parameters()), lr=joint.lr)
    passes = {"n": 0}
    encoder.convs.register_forward_hook(lambda *_: passes.__setitem__("n", passes["n"] + 1))
    for step in range(3):
        batch = _pixel_transition_batch(step)
        passes["n"] = 0
        out = joint(batch.clone())
        # online encoder on s once (the auxiliary loss's pass, read detached by DDPG), target copy on s' once
        assert passes["n"] == 2
        reference = rl(batch.clone())  # the order before: the RL update, then the auxiliary step
        aux = aux_loss(batch.clone())
        aux_opt.zero_grad(set_to_none=True)
        aux["loss_aux"].backward()
        aux_opt.step()
        for key in ("loss_actor", "loss_value"):
            assert torch.allclose(out[key], reference[key], atol=1e-6), (step, key)
        assert torch.allclose(out["loss_aux"], aux["loss_aux"], atol=1e-6)
    for mine, theirs in ((joint.update.loss, rl.loss), (encoder, twin_encoder)):
        for (name, p), (_, q) in zip(mine.named_parameters(), theirs.named_parameters(), strict=True):
            assert torch.allclose(p, q, atol=1e-6), name


def test_bf16_convolutions_give_the_encoder_s_output_closely_and_train_its_float32_weights():
    from stagewise_trl.models.fixation import TargetEncoder, resolve_conv_precision

    torch.manual_seed(4)
    fp32 = TargetEncoder(32, 8, 8)
    bf16 = TargetEncoder(32, 8, 8, conv_precision="bf16")
    bf16.load_state_dict(fp32.state_dict())
    g = torch.Generator().manual_seed(0)
    left, right = (torch.randint(0, 256, (6, 32, 32, 3), generator=g, dtype=torch.uint8) for _ in range(2))
    out32, out16 = fp32._encode(left, right), bf16._encode(left, right)
    assert out16.dtype == torch.float32 and torch.allclose(out32, out16, atol=2e-2)
    out16.square().sum().backward()
    weight = bf16.convs[0].weight
    assert weight.dtype == torch.float32 and weight.grad is not None and weight.grad.dtype == torch.float32
    assert torch.isfinite(weight.grad).all() and weight.grad.abs().sum() > 0
    assert fp32.conv_precision == "fp32" and bf16.conv_precision == "bf16"
    native = torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()
    assert resolve_conv_precision("auto") == ("bf16" if native and torch.backends.mkldnn.is_available() else "fp32")
    with pytest.raises(ValueError, match="unknown conv precision 'fp16'; valid: 'auto', 'fp32', 'bf16'"):
        TargetEncoder(conv_precision="fp16")


def test_auxiliary_update_passes_the_runs_progress_to_the_rl_update_and_keeps_its_own_rate():
    from stagewise_trl.models.fixation import make_target_fixation_actor_critic
    from stagewise_trl.objectives.auxiliary import AuxiliaryUpdate, DetectorRegression
    from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update

    spec = Bounded(low=-0.1, high=0.1, shape=(3,))
    actor, critic, encoder = make_target_fixation_actor_critic(spec)
    joint = AuxiliaryUpdate(make_ddpg_update(actor, critic, spec, DDPGConfig(lr_final_share=0.5)),
                            DetectorRegression(encoder))
    joint.set_progress(1.0)
    assert [g["lr"] for g in joint.update.optimizer.param_groups] == pytest.approx([0.5e-4, 0.5e-3])
    assert joint.optimizer.param_groups[0]["lr"] == joint.lr


def test_auxiliary_rate_decays_linearly_with_the_runs_progress_and_enters_the_hparams_only_when_it_decays():
    from stagewise_trl.models.fixation import make_target_fixation_actor_critic
    from stagewise_trl.objectives.auxiliary import AuxiliaryUpdate, DetectorRegression
    from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update

    spec = Bounded(low=-0.1, high=0.1, shape=(3,))
    actor, critic, encoder = make_target_fixation_actor_critic(spec)
    constant = AuxiliaryUpdate(make_ddpg_update(actor, critic, spec, DDPGConfig()), DetectorRegression(encoder),
                               lr=3e-3)
    decayed = AuxiliaryUpdate(make_ddpg_update(actor, critic, spec, DDPGConfig()), DetectorRegression(encoder),
                              lr=3e-3, lr_final_share=0.25)
    for progress, share in ((0.0, 1.0), (0.5, 0.625), (1.0, 0.25), (1.5, 0.25)):
        decayed.set_progress(progress)
        constant.set_progress(progress)
        assert decayed.optimizer.param_groups[0]["lr"] == pytest.approx(3e-3 * share)
        assert constant.optimizer.param_groups[0]["lr"] == pytest.approx(3e-3)
    assert "aux_lr_final_share" not in constant.hparams() and decayed.hparams()["aux_lr_final_share"] == 0.25
    with pytest.raises(ValueError, match=r"lr_final_share must be in \(0, 1\], got 0.0"):
        AuxiliaryUpdate(constant.update, DetectorRegression(encoder), lr_final_share=0.0)
