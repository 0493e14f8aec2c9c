"""Checkpoints that stay cheap: the replay buffer's filled rows only, and no training checkpoint left
beside a stage's finished artifact."""

from __future__ import annotations

import io

import pytest
import torch
from tensordict import TensorDict

from stagewise_trl.replay import load_replay_state, make_replay_buffer, replay_state
from stagewise_trl.stages.fixation import ObjectFixationConfig, _drop_checkpoint


def _rows(n: int, offset: float = 0.0) -> TensorDict:
    return TensorDict({"obs": torch.arange(n, dtype=torch.float32).unsqueeze(-1) + offset,
                       "next": {"reward": torch.randn(n, 1), "done": torch.zeros(n, 1, dtype=torch.bool)}}, [n])


def _as_bytes(state) -> bytes:
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def _saved_size(state) -> int:
    return len(_as_bytes(state))


@pytest.mark.parametrize("memmap", [False, True])
def test_a_saved_buffer_holds_its_filled_rows_and_loads_back_exactly(tmp_path, memmap):
    def make(name):
        return make_replay_buffer(100_000, scratch_dir=tmp_path / name if memmap else None)

    rb = make("a")
    rb.extend(_rows(50))
    state = replay_state(rb)
    assert _saved_size(state) < _saved_size(rb.state_dict()) / 100  # 50 of 100 000 rows
    again = make("b")
    load_replay_state(again, torch.load(io.BytesIO(_as_bytes(state)), weights_only=False))
    assert len(again) == 50
    torch.manual_seed(3)
    a = rb.sample(64)
    torch.manual_seed(3)
    b = again.sample(64)
    assert (a == b).all()
    rb.extend(_rows(7, 1000.0))  # both go on writing at the same row
    again.extend(_rows(7, 1000.0))
    assert len(again) == 57 and (again[50:57]["obs"] == rb[50:57]["obs"]).all()


def test_a_full_buffer_is_saved_as_it_is():
    rb = make_replay_buffer(20)
    rb.extend(_rows(30))  # wrapped around: every row is filled
    state = replay_state(rb)
    assert "capacity" not in state["_storage"]
    again = make_replay_buffer(20)
    load_replay_state(again, state)
    assert (again[:]["obs"] == rb[:]["obs"]).all()


def test_a_buffer_of_another_capacity_is_refused():
    rb = make_replay_buffer(100)
    rb.extend(_rows(5))
    with pytest.raises(ValueError, match="capacity 100, this one 50"):
        load_replay_state(make_replay_buffer(50), replay_state(rb))


@pytest.mark.parametrize("keep", [False, True])
def test_a_finished_stage_drops_its_training_checkpoint_unless_kept(tmp_path, keep):
    cfg = ObjectFixationConfig(out_dir=str(tmp_path), keep_checkpoint=keep)
    checkpoint = tmp_path / "train" / "checkpoint.pt"
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"state")
    _drop_checkpoint(cfg)
    assert checkpoint.exists() == keep
