"""The shared stage cache: two runs asking for one stage at once build it once, and nothing is corrupt."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from stagewise_trl.config import ConfigError, usable_cores
from stagewise_trl.models import load_autoencoder
from stagewise_trl.stages import autoencoder as stage0

ROOT = Path(__file__).parents[1]

RUN_STAGE0 = """
import json, sys
import stagewise_trl
from stagewise_trl.stages import autoencoder as stage0
cfg = stage0.PretrainAutoencoderConfig(image_size=32, num_images=40, epochs=1, steps_per_episode=2, num_envs=2,
                                       out=sys.argv[1], log_dir=sys.argv[2], progress=False)
m = stage0.run(cfg)
print("RESULT", json.dumps({"reused": m["reused"], "train_time_s": m["train_time_s"]}))
"""


def test_two_processes_on_one_empty_cache_train_the_stage_once(tmp_path):
    out = tmp_path / "cache" / "autoencoder_32.pt"
    env = {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "MUJOCO_GL": "egl", "PATH": "/usr/bin:/bin"}
    procs = [subprocess.Popen([sys.executable, "-c", RUN_STAGE0, str(out), str(tmp_path / f"log{i}")],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env) for i in range(2)]
    outputs = [p.communicate(timeout=240)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outputs
    results = [json.loads(o.split("RESULT", 1)[1]) for o in outputs]
    assert sorted(r["reused"] for r in results) == [False, True], results  # one trained, one waited and reused
    assert results[0]["train_time_s"] == results[1]["train_time_s"]  # the same artifact, not two
    assert load_autoencoder(out, image_size=32).image_size == 32
    assert sorted(p.name for p in out.parent.iterdir()) == ["autoencoder_32.pt", "autoencoder_32.pt.lock"]


def test_stage_0_collects_the_same_renders_whatever_ran_before():
    cfg = stage0.PretrainAutoencoderConfig(image_size=32, num_images=24, steps_per_episode=2, num_envs=2,
                                           progress=False)
    torch.manual_seed(123)
    first = stage0.collect_object_free_images(cfg)
    torch.rand(7)  # another state of the global generator, as another stage or test would leave it
    assert torch.equal(first, stage0.collect_object_free_images(cfg))


def test_stage_0_trains_the_same_weights_on_one_thread_and_on_every_core():
    # what lets the chain give stage 0 every core (stage0.threads=0) while threads stay out of the result key:
    # the same weights to the bit where the CPU's convolution kernels reduce alike on any thread count, to float
    # rounding where oneDNN splits a weight gradient's reduction by thread (seen on an AVX-512 CPU)
    from stagewise_trl.models.autoencoder import ConvAutoencoder

    cfg = stage0.PretrainAutoencoderConfig(image_size=64, epochs=2, batch_size=64, num_images=200, progress=False)
    images = torch.randint(0, 256, (200, 64, 64, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(5))
    x = stage0.to_float_image(images[:64])
    weights, grads, before = [], [], torch.get_num_threads()
    try:
        for threads in (1, max(2, usable_cores())):
            torch.set_num_threads(threads)
            torch.manual_seed(0)
            net = ConvAutoencoder(64, cfg.channels, cfg.latent_dim)
            stage0._loss(cfg, net(x), x).backward()
            grads.append({n: p.grad for n, p in net.named_parameters()})
            model, _ = stage0.train(cfg, images)
            weights.append(model.state_dict())
    finally:
        torch.set_num_threads(before)
    assert all(torch.allclose(g, grads[1][n], rtol=1e-4, atol=1e-8) for n, g in grads[0].items())
    if all(torch.equal(g, grads[1][n]) for n, g in grads[0].items()):
        assert all(torch.equal(v, weights[1][k]) for k, v in weights[0].items())
    else:  # two epochs of Adam grow the rounding, and no more
        assert all(torch.allclose(v.float(), weights[1][k].float(), rtol=1e-2, atol=1e-3) for k, v in weights[0].items())
    with pytest.raises(ConfigError, match=r"threads must be >= 0 \(0: one per core\), got -1"):
        stage0.PretrainAutoencoderConfig(threads=-1)


def test_stage_0_logs_its_losses_to_wandb_offline(tmp_path):
    cfg = stage0.PretrainAutoencoderConfig(image_size=32, num_images=40, epochs=1, steps_per_episode=2, num_envs=2,
                                           out=str(tmp_path / "ae.pt"), log_dir=str(tmp_path / "logs"),
                                           progress=False, wandb_mode="offline", wandb_project="stage0_check")
    metrics = stage0.run(cfg)
    (record,) = (tmp_path / "logs" / "wandb").glob("offline-run-*/run-*.wandb")
    data = record.read_bytes()
    assert b"val/loss" in data and b"final/val_loss" in data and b"stage0_check" in data
    assert metrics["val_loss"] > 0


def test_a_stage_0_artifact_from_before_a_new_field_is_reused_at_its_legacy_value_and_refused_off_it(tmp_path, caplog):
    import dataclasses
    import logging

    from stagewise_trl.config import to_dict
    from stagewise_trl.models import save_autoencoder

    out = tmp_path / "ae.pt"
    cfg = stage0.PretrainAutoencoderConfig(image_size=32, num_images=40, epochs=1, steps_per_episode=2, num_envs=2,
                                           lr_schedule="constant", out=str(out), log_dir=str(tmp_path / "logs"),
                                           progress=False, wandb_mode="disabled")
    metrics = stage0.run(cfg)
    # the artifact as a version without the schedule field wrote it (it trained at a constant rate)
    older = {k: v for k, v in to_dict(cfg).items() if k != "lr_schedule"}
    save_autoencoder(out, load_autoencoder(out, image_size=32), config=older, metrics=metrics)
    assert stage0.run(cfg)["reused"]  # the field at its legacy value: the same autoencoder
    caplog.set_level(logging.WARNING, logger="stagewise_trl.stages.autoencoder")
    assert not stage0.run(dataclasses.replace(cfg, lr_schedule="cosine"))["reused"]
    assert "lr_schedule: saved='<missing>' current='cosine'" in caplog.text
    with pytest.raises(ConfigError, match=r"unknown lr_schedule 'step'.*'constant', 'cosine'"):
        dataclasses.replace(cfg, lr_schedule="step")


def test_stage_0_renders_a_share_of_its_views_from_the_heads_whole_range():
    near = stage0.PretrainAutoencoderConfig(image_size=32, num_images=24, steps_per_episode=2, num_envs=2)
    mixed = dataclasses.replace(near, head_range_share=0.5)
    a, b = stage0.collect_object_free_images(near), stage0.collect_object_free_images(mixed)
    assert a.shape == b.shape == (24, 32, 32, 3)
    # the near-target views are the same renders; the rest start anywhere in the head's range
    assert torch.equal(a[:12], b[:12]) and not torch.equal(a[12:], b[12:])
    with pytest.raises(ConfigError, match=r"head_range_share must lie in \[0, 1\], got 1.5"):
        dataclasses.replace(near, head_range_share=1.5)


def test_a_config_mismatch_error_survives_the_trip_from_a_second_process():
    # a stage trained in the chain's second process raises it to the first (stages/chain.py)
    import pickle

    from stagewise_trl.artifacts import ConfigMismatchError

    back = pickle.loads(pickle.dumps(ConfigMismatchError("stage 2 artifact of another config", ["lr", "seed"])))
    assert type(back) is ConfigMismatchError and str(back) == "stage 2 artifact of another config"
    assert back.differences == ["lr", "seed"]
