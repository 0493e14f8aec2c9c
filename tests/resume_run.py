"""Subprocess entry for the kill-and-resume test: a short toy-env training run configured from argv."""

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))

from toy_env import make_toy_trainer  # noqa: E402

from stagewise_trl.config import parse_config  # noqa: E402
from stagewise_trl.trainer import TrainerConfig  # noqa: E402

if __name__ == "__main__":
    torch.set_num_threads(1)
    cfg = parse_config(TrainerConfig, sys.argv[1:])
    trainer = make_toy_trainer(cfg)
    summary = trainer.train()
    print("DONE", summary["frames"], summary["updates"], summary["resumed_from"], flush=True)
