"""AnomalyDetector / DifferenceDetector / locate_peak on drawn images, a synthetic env and the real envs."""

from __future__ import annotations

import math

import pytest
import torch
from _perception_synth import BlobEnv, background, draw_blob, to_uint8, train_tiny_autoencoder
from tensordict import TensorDict
from torchrl.data import Bounded, LazyTensorStorage, SamplerWithoutReplacement, TensorDictReplayBuffer
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import check_env_specs

from stagewise_trl.artifacts import ArtifactError, save_artifact
from stagewise_trl.models import ConvAutoencoder, load_autoencoder, save_autoencoder
from stagewise_trl.transforms import (
    AnomalyDetector,
    DifferenceDetector,
    FixationReward,
    kde_density,
    locate_peak,
    opening,
)

torch.set_num_threads(1)


def gaussian_map(h, w, x0, y0, sigma=1.5, amp=1.0):
    rows = torch.arange(h, dtype=torch.float32)[:, None]
    cols = torch.arange(w, dtype=torch.float32)[None, :]
    return amp * torch.exp(-((cols - x0) ** 2 + (rows - y0) ** 2) / (2 * sigma ** 2))


@pytest.fixture(scope="module")
def tiny_ae():
    return train_tiny_autoencoder(size=32, steps=300)


# -- locate_peak -------------------------------------------------------------------------------

def test_kde_density_matches_direct_sum():
    g = torch.Generator().manual_seed(0)
    e = torch.rand(7, 9, generator=g)
    h = 1.3
    dens = kde_density(e, h)
    direct = torch.zeros(7, 9)
    for i in range(7):
        for j in range(9):
            for a in range(7):
                for b in range(9):
                    direct[i, j] += e[a, b] * math.exp(-((i - a) ** 2 + (j - b) ** 2) / (2 * h * h))
    torch.testing.assert_close(dens, direct / (2 * math.pi * h * h), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("x0,y0", [(10.3, 20.7), (31.5, 31.5), (50.25, 5.6), (3.9, 58.2), (40.0, 12.0)])
def test_symmetric_blob_found_sub_pixel(x0, y0):
    peak = locate_peak(gaussian_map(64, 64, x0, y0), bandwidth=2.0)
    assert peak.position.shape == (2,)
    assert torch.allclose(peak.position, torch.tensor([x0, y0]), atol=0.01), peak.position
    assert peak.confidence.item() > 0.8                            # mass 9 vs reference 4


def test_disc_blob_with_background_noise():
    g = torch.Generator().manual_seed(1)
    img = draw_blob(torch.zeros(64, 64, 3), torch.tensor([22.4, 40.7]), 3.0, (1.0, 0.5, 0.0))
    e = img.sum(-1) + 0.03 * torch.rand(64, 64, generator=g)
    peak = locate_peak(e, bandwidth=2.0)
    assert (peak.position - torch.tensor([22.4, 40.7])).norm() < 0.2


def test_locate_peak_batched_and_non_square():
    positions = torch.tensor([[[5.5, 3.25], [30.0, 10.5]], [[12.75, 15.0], [0.0, 0.0]]])
    maps = torch.stack([torch.stack([gaussian_map(20, 40, *p.tolist()) for p in row]) for row in positions])
    maps[1, 1] = 0.0                                               # one empty map in the batch
    peak = locate_peak(maps, bandwidth=1.5)
    assert peak.position.shape == (2, 2, 2) and peak.confidence.shape == (2, 2, 1)
    ok = torch.tensor([[True, True], [True, False]])
    assert torch.allclose(peak.position[ok], positions[ok], atol=0.01)
    assert peak.confidence[1, 1].item() == 0.0                     # nothing found: not reported as sure
    assert torch.isfinite(peak.position).all()


def test_no_anomaly_gives_low_confidence():
    g = torch.Generator().manual_seed(2)
    noise = 0.03 * torch.rand(4, 64, 64, generator=g)              # diffuse residual, no object
    assert (locate_peak(noise, reference_mass=4.0).confidence < 0.2).all()
    blob = noise + gaussian_map(64, 64, 30.0, 20.0, sigma=2.0, amp=1.5)
    assert (locate_peak(blob, reference_mass=4.0).confidence > 0.9).all()


def test_opening_removes_edge_lines_keeps_blobs():
    e = torch.zeros(2, 40, 40)
    e[:, 10:12, :] = 3.0                                           # a long 2-px edge line: more mass than the blob
    e[:, 25:30, 14:19] = 1.0                                       # a 5x5 object, centre (16, 27)
    assert locate_peak(e, bandwidth=2.0).position[0, 1] < 12       # without erosion the line wins
    opened = opening(e, 1)
    assert opened[:, 9:13].abs().max() == 0
    assert torch.equal(opened[:, 20:35], e[:, 20:35])              # the blob keeps its full extent
    torch.testing.assert_close(locate_peak(opened, bandwidth=2.0).position, torch.tensor([[16.0, 27.0]] * 2))
    assert torch.equal(opening(e, 0), e)


@pytest.mark.parametrize("radius", [1, 2, 3, 5])
@pytest.mark.parametrize("shape", [(4, 2, 64, 64), (3, 17, 23), (64, 64), (5, 1, 7)])
def test_opening_equals_the_square_min_then_max_of_max_pool2d_to_the_bit(radius, shape):
    # the reference: erosion and dilation by max_pool2d over the whole (2r+1)^2 square at once
    e = torch.rand(*shape, generator=torch.Generator().manual_seed(radius)) ** 4 * 3
    k, h, w = 2 * radius + 1, shape[-2], shape[-1]
    x = e.reshape(-1, 1, h, w)
    x = -torch.nn.functional.max_pool2d(-x, k, stride=1, padding=radius)
    reference = torch.nn.functional.max_pool2d(x, k, stride=1, padding=radius).reshape(shape)
    assert torch.equal(opening(e, radius), reference)


def _reference_mean_shift(e: torch.Tensor, bandwidth: float, steps: int) -> torch.Tensor:
    """The documented climb, written plainly in float64: grid argmax, then ``steps`` mean-shift steps."""
    e = e.double()
    h, w = e.shape
    rows, cols = torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64)
    k = lambda d: torch.exp(-0.5 * (d / bandwidth) ** 2)  # noqa: E731
    dens = k(rows[:, None] - rows[None, :]) @ e @ k(cols[:, None] - cols[None, :])
    i = int(dens.argmax())
    y, x = float(i // w), float(i % w)
    for _ in range(steps):
        weight = e * k(rows - y)[:, None] * k(cols - x)[None, :]
        if float(weight.sum()) <= 0:
            break
        x, y = float((weight * cols).sum() / weight.sum()), float((weight * rows[:, None]).sum() / weight.sum())
    return torch.tensor([x, y])


@pytest.mark.parametrize("target", ["object", "hand"])
def test_locate_peak_finds_the_kde_mode_on_the_real_scenes_within_a_tenth_of_a_pixel(target):
    # the error maps the stages' detectors see: an untrained autoencoder's residual (noisy, many
    # bumps) for the object scenes, the finger-move difference for the hand
    from stagewise_trl.models import ConvAutoencoder
    from stagewise_trl.tasks import make_env

    torch.manual_seed(0)
    env = make_env(f"{target}_fixation", num_envs=4, image_size=32, seed=3)
    td = env.rollout(3, break_when_any_done=False).reshape(-1)
    if target == "object":
        detector = AnomalyDetector(ConvAutoencoder(image_size=32))
    else:
        detector = DifferenceDetector(bandwidth=3.0)
    maps = detector.filtered_error_maps(td)                        # (12, 2, 32, 32)
    peak = locate_peak(maps, detector.bandwidth, detector.iterations, detector.reference_mass)
    flat_maps, flat_pos = maps.reshape(-1, 32, 32), peak.position.reshape(-1, 2)
    for m, pos in zip(flat_maps, flat_pos):  # the same climb, stopped early only where it has converged
        assert (pos.double() - _reference_mean_shift(m, detector.bandwidth, detector.iterations)).abs().max() < 0.1
    env.close()


def test_locate_peak_rejects_bad_options():
    with pytest.raises(ValueError, match="bandwidth"):
        locate_peak(torch.zeros(8, 8), bandwidth=0.0)


# -- DifferenceDetector ------------------------------------------------------------------------

def _difference_td(xy_left, xy_right, batch=()):
    bg = background(torch.full(batch, 0.4), 48)
    td = {}
    for name, xy in (("left", xy_left), ("right", xy_right)):
        before = draw_blob(bg, torch.tensor([xy[0] + 1.0, xy[1]]).expand(*batch, 2), 1.0, (0.9, 0.9, 0.9))
        after = draw_blob(bg, torch.tensor([xy[0] - 1.0, xy[1]]).expand(*batch, 2), 1.0, (0.9, 0.9, 0.9))
        td[f"pixels_{name}"], td[f"pixels_{name}_after"] = to_uint8(before), to_uint8(after)
    return TensorDict(td, batch_size=batch)


def test_difference_detector_finds_the_move():
    det = DifferenceDetector()
    td = det(_difference_td((14.3, 30.6), (33.0, 9.5), batch=(3,)))
    assert td["hand_px_left"].shape == (3, 2) and td["hand_px_left"].dtype == torch.float32
    assert td["hand_conf_right"].shape == (3, 1)
    assert (td["hand_px_left"] - torch.tensor([14.3, 30.6])).norm(dim=-1).max() < 0.15
    assert (td["hand_px_right"] - torch.tensor([33.0, 9.5])).norm(dim=-1).max() < 0.15
    assert (td["hand_conf_left"] > 0.9).all()


def test_difference_detector_no_change_low_confidence():
    img = to_uint8(background(torch.tensor([0.3, 0.8]), 32))
    td = TensorDict({"pixels_left": img, "pixels_right": img, "pixels_left_after": img.clone(),
                     "pixels_right_after": img.clone()}, batch_size=[2])
    out = DifferenceDetector()(td)
    assert (out["hand_conf_left"] == 0).all() and (out["hand_conf_right"] == 0).all()


def test_difference_detector_channels_first():
    td = _difference_td((10.0, 12.0), (20.0, 30.0))
    td = td.apply(lambda x: x.movedim(-1, -3))
    out = DifferenceDetector(channels_last=False)(td)
    assert (out["hand_px_left"] - torch.tensor([10.0, 12.0])).norm() < 0.15


# -- AnomalyDetector with a trained autoencoder ---------------------------------------------------

def test_anomaly_detector_finds_blob_and_not_background(tiny_ae):
    xy = torch.tensor([[8.3, 20.6], [25.0, 11.2]])
    bg = background(torch.tensor([0.2, 0.7]), 32)
    with_blob = to_uint8(draw_blob(bg, xy, 2.5))
    td = TensorDict({"pixels_left": with_blob, "pixels_right": to_uint8(bg)}, batch_size=[2])
    out = AnomalyDetector(tiny_ae, reference_mass=1.5)(td)
    assert (out["object_px_left"] - xy).norm(dim=-1).max() < 0.75
    assert (out["object_conf_left"] > 0.8).all()
    assert (out["object_conf_right"] < 0.3).all()                # no object: low confidence


def test_anomaly_detector_wrong_image_size(tiny_ae):
    td = TensorDict({"pixels_left": torch.zeros(16, 16, 3, dtype=torch.uint8),
                     "pixels_right": torch.zeros(16, 16, 3, dtype=torch.uint8)}, batch_size=[])
    with pytest.raises(ValueError, match="32x32.*16x16"):
        AnomalyDetector(tiny_ae)(td)


def test_forward_needs_inputs(tiny_ae):
    with pytest.raises(KeyError, match="pixels_left"):
        AnomalyDetector(tiny_ae)(TensorDict({"q_camera": torch.zeros(3)}, batch_size=[]))


# -- artifacts ---------------------------------------------------------------------------------

def test_autoencoder_artifact_roundtrip(tmp_path, tiny_ae):
    path = save_autoencoder(tmp_path / "ae.pt", tiny_ae, config={"image_size": 32}, metrics={"val_loss": 0.1})
    loaded = load_autoencoder(path, image_size=32)
    assert not any(p.requires_grad for p in loaded.parameters()) and not loaded.training
    x = torch.rand(2, 3, 32, 32)
    assert torch.equal(loaded(x), tiny_ae(x))
    det = AnomalyDetector(str(path))                               # a path works too
    assert det.autoencoder.image_size == 32


def test_bad_autoencoder_artifacts(tmp_path, tiny_ae):
    missing = tmp_path / "nope.pt"
    with pytest.raises(ArtifactError, match="nope.pt"):
        load_autoencoder(missing)
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"\x80\x02 this is not a torch file")
    with pytest.raises(ArtifactError, match="corrupt.pt.*corrupt"):
        load_autoencoder(corrupt)
    path = save_autoencoder(tmp_path / "ae32.pt", tiny_ae)
    with pytest.raises(ArtifactError, match=r"ae32.pt.*32x32.*64x64"):
        load_autoencoder(path, image_size=64)
    other = save_artifact(tmp_path / "ckpt.pt", {"x": 1}, kind="checkpoint")
    with pytest.raises(ArtifactError, match="ckpt.pt.*'checkpoint'"):
        load_autoencoder(other)
    broken = save_artifact(tmp_path / "broken.pt", {"state_dict": {}, "model_config": {"image_size": 32},
                                                    "image_size": 32}, kind="autoencoder")
    with pytest.raises(ArtifactError, match="broken.pt"):
        load_autoencoder(broken)


# -- transforms in envs and replay buffers -------------------------------------------------------

OUT_KEYS = ["object_px_left", "object_px_right", "object_conf_left", "object_conf_right",
            "hand_px_left", "hand_px_right", "hand_conf_left", "hand_conf_right"]


def _perception(ae, size):
    return Compose(AnomalyDetector(ae), DifferenceDetector(), FixationReward(size),
                   FixationReward(size, target="hand", out_key="hand_fixation_reward"))


@pytest.mark.parametrize("batch", [(), (3,)])
def test_compose_in_env_and_specs(tiny_ae, batch):
    env = TransformedEnv(BlobEnv(image_size=32, batch_size=batch), _perception(tiny_ae, 32))
    check_env_specs(env)
    spec = env.observation_spec["object_px_left"]
    assert isinstance(spec, Bounded) and spec.shape == (*batch, 2) and spec.dtype == torch.float32
    assert torch.equal(spec.space.high, torch.tensor([31.0, 31.0]).expand(*batch, 2))
    assert env.observation_spec["hand_conf_right"].shape == (*batch, 1)
    assert env.reward_keys == ["reward"]
    td = env.reset()
    assert all(k in td.keys() for k in OUT_KEYS)                  # computed at reset too
    torch.manual_seed(0)                                           # the random actions
    roll = env.rollout(4)
    true = roll["next", "privileged", "blob_px_left"]
    inside = ((true >= 3) & (true <= 28)).all(-1)                  # a blob cut by the border is biased
    err = (roll["next", "object_px_left"] - true).norm(dim=-1)
    assert inside.sum() >= 3 and err[inside].max() < 0.75
    # the "after" blob is drawn 2 px right of the object: the difference is centred there
    hand_true = roll["next", "privileged", "blob_px_right"] + torch.tensor([2.0, 0.0])
    assert (roll["next", "hand_px_right"] - hand_true).norm(dim=-1).max() < 0.75


def test_replay_buffer_gives_the_env_values(tiny_ae):
    env = TransformedEnv(BlobEnv(image_size=32, seed=3), _perception(tiny_ae, 32))
    roll = env.rollout(10)
    derived = OUT_KEYS + ["hand_fixation_reward"]
    raw = roll.exclude(*derived, *[("next", k) for k in derived + ["reward"]])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(50), sampler=SamplerWithoutReplacement(shuffle=False),
                                batch_size=10, transform=env.transform.clone())
    rb.extend(raw)
    sample = rb.sample()
    assert torch.equal(sample["index"], torch.arange(10))
    for k in derived:
        for key in (k, ("next", k)):
            if k.startswith("object"):
                # the autoencoder's convs round differently for another batch size: ~1e-5 px
                torch.testing.assert_close(sample[key], roll[key], rtol=0, atol=1e-4)
            else:
                assert torch.equal(sample[key], roll[key]), key
    torch.testing.assert_close(sample["next", "reward"], roll["next", "reward"], rtol=0, atol=1e-5)


# -- the real envs ---------------------------------------------------------------------------------

def _make_env(*args, **kwargs):
    from stagewise_trl.tasks import make_env

    return make_env(*args, **kwargs)


@pytest.mark.parametrize("num_envs", [1, 2])
def test_object_fixation_env_specs(num_envs):
    base = _make_env("object_fixation", num_envs=num_envs, image_size=32, seed=0)
    # an untrained autoencoder is a valid one for the specs and the data flow
    torch.manual_seed(0)
    env = TransformedEnv(base, Compose(AnomalyDetector(ConvAutoencoder(32)), FixationReward(32)))
    check_env_specs(env)
    roll = env.rollout(3)
    assert roll["next", "object_px_left"].shape == (*env.batch_size, 3, 2)
    assert ((roll["next", "reward"] >= -2) & (roll["next", "reward"] <= 2)).all()


def test_hand_fixation_env_specs_and_replay():
    base = _make_env("hand_fixation", num_envs=1, image_size=32, seed=0)
    env = TransformedEnv(base, Compose(DifferenceDetector(), FixationReward(32, target="hand")))
    check_env_specs(env)
    roll = env.rollout(5)
    raw = roll.exclude(*[k for k in env.transform[0].out_keys], *[("next", k) for k in env.transform[0].out_keys])
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=SamplerWithoutReplacement(shuffle=False),
                                batch_size=5, transform=env.transform.clone())
    rb.extend(raw)
    sample = rb.sample()
    for k in env.transform[0].out_keys:
        assert torch.equal(sample["next", k], roll["next", k]), k
    assert torch.equal(sample["next", "reward"], roll["next", "reward"])


# -- the stage-0 recipe, end to end on a tiny config ----------------------------------------------

def _pretrain_recipe():
    from recipe_loader import load_recipe

    return load_recipe("pretrain_autoencoder")


@pytest.mark.slow
def test_pretrain_recipe_end_to_end(tmp_path):
    from stagewise_trl.config import ConfigError
    from stagewise_trl.hydra_config import compose

    recipe = _pretrain_recipe()  # registers its config
    out = tmp_path / "ae.pt"
    argv = ["image_size=32", "num_images=48", "epochs=1", "steps_per_episode=2", "num_envs=2", f"out={out}",
            f"log_dir={tmp_path / 'csv'}"]
    metrics = recipe.main(compose("pretrain_autoencoder", argv))
    assert out.is_file() and metrics["num_params"] > 0 and metrics["train_time_s"] > 0
    assert (tmp_path / "csv" / "pretrain_autoencoder" / "scalars" / "val" / "loss.csv").is_file()
    ae = load_autoencoder(out, image_size=32)
    assert ae.image_size == 32
    # same config again: nothing is retrained, the stored metrics come back
    assert recipe.main(compose("pretrain_autoencoder", argv))["train_time_s"] == metrics["train_time_s"]
    # a new calibration quantile recalibrates the same weights instead of retraining
    recalibrated = recipe.main(compose("pretrain_autoencoder", argv + ["calibration_quantile=0.6"]))
    assert recalibrated["train_time_s"] == metrics["train_time_s"]
    assert recalibrated["reference_mass"] < metrics["reference_mass"]
    assert float(load_autoencoder(out).object_free_peak_mass) == pytest.approx(recalibrated["reference_mass"])
    with pytest.raises(ConfigError):
        compose("pretrain_autoencoder", ["image_size=30"])  # not a multiple of 16: fails at start-up


@pytest.mark.slow
def test_trained_autoencoder_finds_objects_in_the_real_env(tmp_path):
    # A short stage 0 (≈70 s; the recipe's default takes ~13 min) must already locate objects on
    # fresh real scenes in most views: measured over 64 views with seeds 0-2, median 1.2-2.1 px
    # (the full-length autoencoder's accuracy, 0.35 px, is benchmarks/detection_accuracy.py's).
    from stagewise_trl.hydra_config import compose

    path = tmp_path / "ae.pt"
    recipe = _pretrain_recipe()  # registers its config
    # at a constant rate: a cosine schedule anneals 700 updates too early (median 14 px, measured)
    recipe.main(compose("pretrain_autoencoder", ["num_images=3000", "epochs=15", "lr=1e-3", "lr_schedule=constant",
                                                 f"out={path}", f"log_dir={tmp_path / 'csv'}"]))
    base = _make_env("object_fixation", num_envs=8, image_size=64, seed=4242)
    env = TransformedEnv(base, Compose(AnomalyDetector(load_autoencoder(path, image_size=64)), FixationReward(64)))
    errs = []
    for _ in range(4):
        td = env.reset()
        for cam in ("left", "right"):
            vis = td["privileged", f"object_visible_{cam}"].squeeze(-1)
            err = (td[f"object_px_{cam}"] - td["privileged", f"object_px_{cam}"]).norm(dim=-1)
            errs.append(err[vis])
    errs = torch.cat(errs)
    assert errs.numel() >= 48 and errs.median() < 3.0
    free = TransformedEnv(_make_env("object_fixation", num_envs=8, image_size=64, seed=4243, with_object=False),
                          AnomalyDetector(load_autoencoder(path, image_size=64)))
    conf = torch.cat([free.reset()[f"object_conf_{c}"] for c in ("left", "right")])
    assert conf.median() < 0.5                                     # no object: mostly unsure
