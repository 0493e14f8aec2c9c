"""InvertingGradientDDPGLoss: the gradient at the actor output is the inverted one (Hausknecht & Stone)."""

import copy

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Unbounded
from torchrl.modules import Actor, ValueOperator
from torchrl.objectives import DDPGLoss, SoftUpdate

from stagewise_trl.models import make_touch_actor, make_touch_critic
from stagewise_trl.objectives import FastSoftUpdate, InvertingGradientDDPGLoss

LOW = torch.tensor([-0.5, -1.0, -1.0, -0.1, -1.0, -1.0, -1.0])
HIGH = torch.tensor([2.0, 1.0, 1.0, 0.1, 1.0, 1.0, 1.0])
SPEC = Bounded(low=LOW, high=HIGH, shape=(7,))
B = 32


def _batch(seed=0):
    g = torch.Generator().manual_seed(seed)

    def r(*s):
        return torch.randn(*s, generator=g)

    return TensorDict({"q_camera": r(B, 3), "q_robot": r(B, 7), "action": r(B, 7) * 0.5,
                       "next": {"q_camera": r(B, 3), "q_robot": r(B, 7), "reward": r(B, 1),
                                "done": r(B, 1) > 0.5, "terminated": r(B, 1) > 0.8}}, [B])


class OffsetNet(nn.Module):
    """Linear policy with a big bias so that some actions leave the bounds."""

    def __init__(self, bias):
        super().__init__()
        self.lin = nn.Linear(10, 7)
        nn.init.normal_(self.lin.weight, std=0.05)
        with torch.no_grad():
            self.lin.bias.copy_(bias)

    def forward(self, qc, qr):
        return self.lin(torch.cat([qc, qr], -1))


def _expected_inverted(critic_net, obs_c, obs_r, action):
    """dL/da by hand: L = -mean Q, g = dQ/da, factor from the bound g points at."""
    a = action.detach().clone().requires_grad_(True)
    q = critic_net(obs_c, obs_r, a).sum()
    (g,) = torch.autograd.grad(q, a)
    width = HIGH - LOW
    factor = torch.where(g > 0, (HIGH - a.detach()) / width, (a.detach() - LOW) / width)
    return -(g * factor) / a.shape[0], -g / a.shape[0]


@pytest.mark.parametrize("fast", [True, False])
def test_actor_output_gradient_is_inverted(fast):
    torch.manual_seed(0)
    # dims 0 and 3 start outside their bounds (above high / below low)
    actor = Actor(OffsetNet(torch.tensor([2.6, 0.0, 0.0, -0.7, 0.0, 0.0, 0.0])),
                  in_keys=["q_camera", "q_robot"], spec=SPEC)
    critic = make_touch_critic(SPEC)
    loss = InvertingGradientDDPGLoss(actor, critic, fast=fast)
    td = _batch()
    captured = {}
    lin = actor.module.lin

    def hook(_module, _inp, out):
        if out.requires_grad:  # the target-network pass runs without grad
            out.register_hook(lambda g: captured.setdefault("grad", g.clone()))

    handle = lin.register_forward_hook(hook)
    out = loss(td)
    handle.remove()
    captured.clear()
    handle = lin.register_forward_hook(hook)
    loss_actor = loss(td)["loss_actor"]
    handle.remove()
    loss_actor.backward()
    with torch.no_grad():
        action = actor.module(td["q_camera"], td["q_robot"])
    assert (action[:, 0] > HIGH[0]).all() and (action[:, 3] < LOW[3]).all()
    expected, raw = _expected_inverted(critic.module, td["q_camera"], td["q_robot"], action)
    assert torch.allclose(captured["grad"], expected, atol=1e-9, rtol=1e-5)
    assert not torch.allclose(captured["grad"], raw)  # inversion actually changed it
    assert all(p.grad is None or p.grad.abs().sum() == 0 for p in critic.parameters())  # critic untouched
    assert torch.isfinite(out["loss_value"])


class LinearQ(nn.Module):
    """Q = sum(w * a): dQ/da = w everywhere, so the sign of the push is known."""

    def __init__(self, w):
        super().__init__()
        self.register_buffer("w", w)
        self.dummy = nn.Linear(1, 1)  # a parameter, so DDPGLoss has something to target

    def forward(self, qc, qr, a):
        return (a * self.w).sum(-1, keepdim=True) + 0 * self.dummy(qc[..., :1])


@pytest.mark.parametrize("fast", [True, False])
def test_out_of_bound_actions_are_pushed_back_in(fast):
    torch.manual_seed(1)
    # Q increases with a on every dim; dims 0 starts above high, dim 3 below low, others inside.
    w = torch.ones(7)
    actor = Actor(OffsetNet(torch.tensor([2.6, 0.0, 0.9, -0.4, 0.0, 0.0, 0.0])),
                  in_keys=["q_camera", "q_robot"], spec=SPEC)
    critic = ValueOperator(LinearQ(w), in_keys=["q_camera", "q_robot", "action"])
    loss = InvertingGradientDDPGLoss(actor, critic, fast=fast)
    opt = torch.optim.SGD(actor.parameters(), lr=0.05)
    td = _batch(3)

    def mean_action():
        with torch.no_grad():
            return actor.module(td["q_camera"], td["q_robot"]).mean(0)

    start = mean_action()
    for _ in range(400):
        opt.zero_grad()
        loss(td)["loss_actor"].backward()
        opt.step()
    end = mean_action()
    assert end[0] < start[0] and end[0] <= HIGH[0] + 0.05  # above high although Q wants more: pushed down
    assert end[3] > start[3]  # below low, Q wants more: moves up (the ordinary direction)
    assert end[2] > start[2] and end[2] <= HIGH[2] + 0.05  # inside: rises to the bound, not past it
    # a plain DDPGLoss (no inversion) would drive dim 0 further up
    actor2 = Actor(OffsetNet(torch.tensor([2.6, 0.0, 0.9, -0.4, 0.0, 0.0, 0.0])),
                   in_keys=["q_camera", "q_robot"], spec=SPEC)
    plain = DDPGLoss(actor2, ValueOperator(LinearQ(w), in_keys=["q_camera", "q_robot", "action"]))
    before = actor2.module(td["q_camera"], td["q_robot"]).mean(0)[0].item()
    plain(td)["loss_actor"].backward()
    torch.optim.SGD(actor2.parameters(), lr=0.05).step()
    assert actor2.module(td["q_camera"], td["q_robot"]).mean(0)[0].item() > before


def test_fast_path_matches_torchrl_path():
    torch.manual_seed(2)
    actor, critic = make_touch_actor(SPEC), make_touch_critic(SPEC)
    loss = InvertingGradientDDPGLoss(actor, critic)
    SoftUpdate(loss, tau=0.1)
    for p in loss.target_value_network_params.values(True, True):
        p.data.add_(0.01)  # targets differ from online nets
    results = []
    for fast in (True, False):
        loss.fast = fast
        loss.zero_grad(set_to_none=True)
        td = _batch(5)
        out = loss(td)
        (out["loss_actor"] + out["loss_value"]).backward()
        results.append((out.detach(), [p.grad.clone() for p in loss.parameters() if p.grad is not None], td))
    (o1, g1, td1), (o2, g2, td2) = results
    for key in ("loss_actor", "loss_value", "target_value", "pred_value", "td_error"):
        assert torch.allclose(o1[key], o2[key], atol=1e-6), key
    assert len(g1) == len(g2) > 0
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(g1, g2, strict=True))
    assert torch.allclose(td1["td_error"], td2["td_error"])
    # the lean path's target/detached copies share storage but never collect gradients
    loss.fast = True
    loss(_batch(6))["loss_actor"].backward()
    for name in ("target_actor", "target_critic", "detached_critic"):
        assert all(p.grad is None and not p.requires_grad for p in loss._lean[name].parameters()), name


def test_fast_path_follows_loaded_state_and_soft_updates():
    torch.manual_seed(3)
    loss = InvertingGradientDDPGLoss(make_touch_actor(SPEC), make_touch_critic(SPEC))
    updater = FastSoftUpdate(loss, tau=0.5)
    td = _batch(7)
    loss(td)  # builds the lean path
    other = InvertingGradientDDPGLoss(make_touch_actor(SPEC), make_touch_critic(SPEC))
    other.make_value_estimator(gamma=0.99)
    loss.load_state_dict(other.state_dict())
    for p in loss.value_network_params.values(True, True):
        p.data.mul_(1.5)
    updater.step()
    fast = loss(td.clone())["target_value"]
    loss.fast = False
    slow = loss(td.clone())["target_value"]
    assert torch.allclose(fast, slow, atol=1e-6)


def test_fast_path_reads_gamma_at_every_call_not_when_it_was_built():
    torch.manual_seed(4)
    loss = InvertingGradientDDPGLoss(make_touch_actor(SPEC), make_touch_critic(SPEC))
    loss.make_value_estimator(gamma=0.99)
    td = _batch(8)
    before = loss(td.clone())["target_value"]  # builds the lean path with gamma 0.99
    loss.value_estimator.gamma.fill_(0.5)  # a user lowers the discount later, in place
    fast = loss(td.clone())["target_value"]
    loss.fast = False
    slow = loss(td.clone())["target_value"]
    assert not torch.allclose(before, fast)
    assert torch.allclose(fast, slow, atol=1e-6)


def test_fast_soft_update_equals_lerp():
    torch.manual_seed(4)
    loss = InvertingGradientDDPGLoss(make_touch_actor(SPEC), make_touch_critic(SPEC))
    reference = InvertingGradientDDPGLoss(make_touch_actor(SPEC), make_touch_critic(SPEC))
    reference.load_state_dict(loss.state_dict())
    fast, slow = FastSoftUpdate(loss, tau=0.01), SoftUpdate(reference, tau=0.01)
    for p, q in zip(loss.parameters(), reference.parameters(), strict=True):
        p.data.add_(1.0)
        q.data.add_(1.0)
    for _ in range(3):
        fast.step()
        slow.step()
    sd1, sd2 = loss.state_dict(), reference.state_dict()
    assert sd1.keys() == sd2.keys()
    assert all(torch.allclose(sd1[k], sd2[k]) for k in sd1)
    assert not torch.allclose(sd1["target_value_network_params.module.net.0.weight"],
                              sd1["value_network_params.module.net.0.weight"])


def test_bounds_come_from_the_spec_and_must_exist():
    actor, critic = make_touch_actor(SPEC), make_touch_critic(SPEC)
    loss = InvertingGradientDDPGLoss(actor, critic)
    assert torch.equal(loss.action_low, LOW) and torch.equal(loss.action_high, HIGH)
    unbounded = Actor(OffsetNet(torch.zeros(7)), in_keys=["q_camera", "q_robot"], spec=Unbounded(shape=(7,)))
    with pytest.raises(ValueError, match="bounds"):
        InvertingGradientDDPGLoss(unbounded, make_touch_critic(SPEC))
    explicit = InvertingGradientDDPGLoss(unbounded, make_touch_critic(SPEC), low=-torch.ones(7), high=torch.ones(7))
    assert torch.equal(explicit.action_high, torch.ones(7))
    plain = TensorDictModule(OffsetNet(torch.zeros(7)), in_keys=["q_camera", "q_robot"], out_keys=["action"])
    via_spec = InvertingGradientDDPGLoss(plain, make_touch_critic(SPEC), action_spec=SPEC)
    assert torch.equal(via_spec.action_low, LOW)


def test_td3_actor_gradient_is_inverted_like_ddpg():
    from stagewise_trl.objectives import InvertingGradientTD3Loss

    torch.manual_seed(1)
    actor = Actor(OffsetNet(torch.tensor([2.6, 0.0, 0.0, -0.7, 0.0, 0.0, 0.0])),
                  in_keys=["q_camera", "q_robot"], spec=SPEC)
    w = torch.tensor([1.0, -1.0, 0.5, -0.5, 1.0, 1.0, -1.0])
    critic = ValueOperator(LinearQ(w), in_keys=["q_camera", "q_robot", "action"])
    loss = InvertingGradientTD3Loss(actor, critic, action_spec=SPEC)
    loss.make_value_estimator(gamma=0.99)
    td = _batch(3)
    captured = {}

    def hook(_module, _inp, out):
        if out.requires_grad:
            out.register_hook(lambda g: captured.setdefault("grad", g.clone()))

    handle = actor.module.lin.register_forward_hook(hook)
    loss_actor, _ = loss.actor_loss(td)
    handle.remove()
    loss_actor.backward()
    with torch.no_grad():
        a = actor.module(td["q_camera"], td["q_robot"])
    width = HIGH - LOW
    factor = torch.where(w > 0, (HIGH - a) / width, (a - LOW) / width)  # dQ/da = w
    expected = -(w * factor) / B
    assert torch.allclose(captured["grad"], expected, atol=1e-9, rtol=1e-5)
    assert (captured["grad"][:, 0] > 0).all()  # above its high bound with w > 0: pushed back down
    # target smoothing in action units: 0.2 / 0.5 of the mean half-range
    half = float(((HIGH - LOW) / 2).mean())
    assert loss.policy_noise == pytest.approx(0.2 * half) and loss.noise_clip == pytest.approx(0.5 * half)


def test_td3_target_noise_share_sets_the_smoothing_and_ddpg_refuses_it():
    from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update, make_td3_update

    half = float(((SPEC.space.high - SPEC.space.low) / 2).mean())
    update = make_td3_update(make_touch_actor(SPEC), make_touch_critic(SPEC), SPEC, DDPGConfig(target_noise_share=0.1))
    assert update.loss.policy_noise == pytest.approx(0.1 * half) and update.loss.noise_clip == pytest.approx(0.25 * half)
    draws = update.loss.target_noise(torch.zeros(20_000, 7))
    assert draws.abs().max() <= 0.25 * half + 1e-7 and draws.std() == pytest.approx(0.1 * half, rel=0.05)
    assert update.hparams()["target_noise_share"] == 0.1
    assert "target_noise_share" not in make_td3_update(make_touch_actor(SPEC), make_touch_critic(SPEC), SPEC).hparams()
    with pytest.raises(ValueError, match="target_noise_share=0.1 is TD3's target-policy noise; ddpg has none"):
        make_ddpg_update(make_touch_actor(SPEC), make_touch_critic(SPEC), SPEC, DDPGConfig(target_noise_share=0.1))
    from stagewise_trl.stages.touch import TouchConfig

    with pytest.raises(ValueError, match="ddpg has none"):  # at start-up, before any stage trains
        TouchConfig(algorithm="ddpg", ddpg=DDPGConfig(target_noise_share=0.1))
    TouchConfig(algorithm="td3", ddpg=DDPGConfig(target_noise_share=0.1))
    with pytest.raises(ValueError, match="target_noise_share must be >= 0"):
        DDPGConfig(target_noise_share=-0.1)


# -- torch.compile: the same numbers, and a failed compilation falls back to eager ---------------------
def _update_pair(compile_second: bool, algorithm: str = "ddpg"):
    import copy

    from stagewise_trl.objectives.update import DDPGConfig, make_ddpg_update, make_td3_update

    make = make_ddpg_update if algorithm == "ddpg" else make_td3_update
    torch.manual_seed(5)
    nets = (make_touch_actor(SPEC), make_touch_critic(SPEC))
    twins = copy.deepcopy(nets)
    torch.manual_seed(6)  # TD3Loss draws the second critic's initial weights: the same for both
    eager = make(*nets, SPEC, DDPGConfig())
    torch.manual_seed(6)
    return eager, make(*twins, SPEC, DDPGConfig(compile=compile_second))


_COMPARED = {"ddpg": ("loss_actor", "loss_value", "pred_value", "target_value", "td_error"),
             "td3": ("loss_actor", "loss_qvalue", "pred_value", "target_value", "next_state_value")}


def _assert_same_training(eager, other, steps=3):
    keys = _COMPARED["td3" if "loss_qvalue" in eager._value_key else "ddpg"]
    for i in range(steps):
        torch.manual_seed(100 + i)  # TD3's target-policy noise: the same draw for both
        a = eager(_batch(10 + i))
        torch.manual_seed(100 + i)
        b = other(_batch(10 + i))
        for key in keys:
            assert torch.allclose(a[key], b[key], atol=1e-5, rtol=1e-4), (i, key)
    pa, pb = list(eager.loss.parameters()), list(other.loss.parameters())
    assert len(pa) == len(pb) > 0
    assert all(torch.allclose(x, y, atol=1e-5) for x, y in zip(pa, pb, strict=True))
    sa, sb = eager.optimizer.state_dict()["state"], other.optimizer.state_dict()["state"]
    assert sa.keys() == sb.keys()
    for k in sa:  # TD3: the actor's Adam steps only on its turns, in both
        assert all(torch.allclose(sa[k][f], sb[k][f], atol=1e-6) for f in ("step", "exp_avg", "exp_avg_sq")), k


@pytest.mark.slow  # compiles the whole update: up to a minute on 2 cores with a cold inductor cache
@pytest.mark.parametrize("algorithm", ["ddpg", "td3"])
def test_compiled_update_trains_like_the_eager_one(algorithm):
    import copy

    eager, compiled = _update_pair(True, algorithm)
    _assert_same_training(eager, compiled)  # TD3: actor turns at updates 0 and 2, the critics alone at 1
    assert compiled.compiled and compiled.compile_seconds > 0
    assert not eager.compiled and eager.compile_seconds is None
    # a resume replaces the loss's and the optimizer's tensors: the compiled step follows the new ones
    compiled.load_state_dict(copy.deepcopy(compiled.state_dict()))
    assert compiled.loss._lean is None
    _assert_same_training(eager, compiled, steps=2)
    # one checkpoint format: the eager update resumes from the compiled one's state and trains alike
    eager.load_state_dict(copy.deepcopy(compiled.state_dict()))
    _assert_same_training(eager, compiled, steps=2)
    assert eager.count == compiled.count == 7
    # a non-finite loss stops before any tensor changes, as the eager update does (TD3: on either turn)
    from stagewise_trl.objectives.update import NonFiniteError

    for _ in range(2 if algorithm == "td3" else 1):
        before = copy.deepcopy(compiled.state_dict())
        bad = _batch(99)
        bad["next", "reward"][0] = float("nan")
        with pytest.raises(NonFiniteError, match="non-finite loss"):
            compiled(bad)
        after = compiled.state_dict()
        assert after["count"] == before["count"]
        for x, y in zip(before["loss"].values(), after["loss"].values(), strict=True):
            assert torch.equal(x, y)
        for (_, sx), (_, sy) in zip(before["optimizer"]["state"].items(), after["optimizer"]["state"].items(),
                                    strict=True):
            assert all(torch.equal(sx[k], sy[k]) for k in ("step", "exp_avg", "exp_avg_sq"))
        compiled.count += 1  # the other turn next (TD3)
        eager.count += 1
    # a second compiled update in the process reuses the compiled code (its tensors are the code's
    # inputs, not constants) and trains its own networks, like its eager twin
    eager2, compiled2 = _update_pair(True, algorithm)
    _assert_same_training(eager2, compiled2, steps=2)
    assert compiled2.compile_seconds < compiled.compile_seconds


_FAILING_COMPILER = """
import sys, warnings
sys.path.insert(0, {tests!r})
import torch._inductor.config as inductor_config
inductor_config.cpp.cxx = ("/nonexistent/c++",)  # a machine without a working C++ compiler
from test_inverting_ddpg import _assert_same_training, _update_pair
eager, fallback = _update_pair(True)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    _assert_same_training(eager, fallback)
print("WARNINGS", sum("torch.compile of the DDPG update failed" in str(w.message) for w in caught))
print("COMPILED", fallback.compiled)
"""


@pytest.mark.slow
def test_a_failed_compilation_warns_once_and_runs_eagerly():
    # a fresh process: in this one, kernels compiled by other tests would be reused without a compiler
    import subprocess
    import sys
    from pathlib import Path

    code = _FAILING_COMPILER.format(tests=str(Path(__file__).parent))
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "WARNINGS 1" in run.stdout and "COMPILED False" in run.stdout, run.stdout + run.stderr[-2000:]


def test_compile_is_refused_where_it_does_not_apply():
    from stagewise_trl.objectives.update import DDPGConfig, DDPGUpdate, make_ddpg_update, make_td3_update
    from stagewise_trl.stages.touch import TouchConfig

    with pytest.raises(ValueError, match="fast_loss"):
        DDPGConfig(compile=True, fast_loss=False)
    class UnstackedCritic(nn.Module):  # no stacked_forward: TD3's lean path (and so its compiled one) does not apply
        def __init__(self):
            super().__init__()
            self.net = nn.Linear(17, 1)

        def forward(self, q_camera, q_robot, action):
            return self.net(torch.cat([q_camera, q_robot, action], -1))

    critic = ValueOperator(UnstackedCritic(), in_keys=["q_camera", "q_robot", "action"])
    with pytest.raises(ValueError, match="InvertingGradientTD3Loss; fast=True"):
        make_td3_update(make_touch_actor(SPEC), critic, SPEC, DDPGConfig(compile=True))
    ddpg = make_ddpg_update(make_touch_actor(SPEC), make_touch_critic(SPEC), SPEC)
    with pytest.raises(ValueError, match="policy_delay=1"):  # DDPG's compiled update has no delayed actor
        DDPGUpdate(ddpg.loss, actor_lr=1e-4, critic_lr=1e-3, tau=0.001, policy_delay=2, compile=True)
    # the fixation networks share the encoder between actor and critic: refused at construction
    from stagewise_trl.models.fixation import make_target_fixation_actor_critic
    from stagewise_trl.objectives.update import make_ddpg_update

    pixel_spec = Bounded(low=-0.1, high=0.1, shape=(3,))
    actor, critic, _ = make_target_fixation_actor_critic(pixel_spec)
    with pytest.raises(ValueError, match="without shared parameters"):
        make_ddpg_update(actor, critic, pixel_spec, DDPGConfig(compile=True))
    assert TouchConfig(ddpg=DDPGConfig(compile=True), algorithm="td3").compiled


def test_touch_compile_auto_compiles_only_runs_planned_long_enough_to_repay_it():
    from stagewise_trl.config import ConfigError
    from stagewise_trl.objectives.update import COMPILE_MIN_UPDATES, DDPGConfig, make_ddpg_update
    from stagewise_trl.stages.touch import TouchConfig

    def builds_compiled(cfg):  # the update the stage builds (compilation itself waits for the first call)
        update = make_ddpg_update(make_touch_actor(SPEC), make_touch_critic(SPEC), SPEC, cfg.ddpg,
                                  planned_updates=cfg.planned_updates())
        return update.compiled

    laptop, paper = TouchConfig(), TouchConfig(train_episodes=4000)
    assert laptop.ddpg.compile == "auto" and laptop.planned_updates() < COMPILE_MIN_UPDATES <= paper.planned_updates()
    assert not laptop.compiled and not builds_compiled(laptop)
    assert paper.compiled and builds_compiled(paper)
    assert TouchConfig(train_episodes=4000, algorithm="td3").compiled  # TD3 compiles too
    assert not TouchConfig(protocol="P2", algorithm="td3", train_episodes=1000).compiled  # 99 000 planned
    assert not TouchConfig(train_episodes=4000, ddpg=DDPGConfig(compile="false")).compiled
    forced = TouchConfig(ddpg=DDPGConfig(compile=True))  # a bool (Python, or YAML's true) reads as its name
    assert forced.ddpg.compile == "true" and forced.compiled
    with pytest.raises(ConfigError, match="unknown compile 'sometimes'; valid: 'auto', 'true', 'false'"):
        TouchConfig(ddpg=DDPGConfig(compile="sometimes"))


def test_td3_lean_path_trains_like_torchrl_td3():
    """TD3's lean path (twin critics in one stacked pass) against TorchRL's TD3Loss path: the same
    losses, target-noise draws and parameters over updates that include delayed actor steps."""
    from stagewise_trl.objectives.update import DDPGConfig, make_td3_update

    torch.manual_seed(4)
    nets = (make_touch_actor(SPEC), make_touch_critic(SPEC))
    runs = {}
    for fast in (True, False):
        actor, critic = copy.deepcopy(nets)
        torch.manual_seed(5)  # TD3Loss draws the second critic's initial weights
        update = make_td3_update(actor, critic, SPEC, DDPGConfig(fast_loss=fast, tau=0.05))
        assert (update.loss.lean() is not None) == fast
        torch.manual_seed(11)  # the target-policy noise comes from the global generator, in the same order
        outs = [update(_batch(20 + i)) for i in range(5)]
        runs[fast] = (outs, update.loss.state_dict())
    (lean_outs, lean_state), (ref_outs, ref_state) = runs[True], runs[False]
    for a, b in zip(lean_outs, ref_outs, strict=True):
        for key in ("loss_actor", "loss_qvalue", "pred_value", "target_value", "next_state_value"):
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    assert lean_state.keys() == ref_state.keys()
    for key in lean_state:
        torch.testing.assert_close(lean_state[key], ref_state[key], rtol=1e-5, atol=1e-6, msg=key)
    assert not torch.equal(lean_state["qvalue_network_params.module.net.0.weight"],
                           nets[1].state_dict()["module.net.0.weight"].expand(2, -1, -1))  # they trained
