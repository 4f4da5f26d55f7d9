"""Unit tests of the training engine's parts: config, schedules, checkpoints, data order."""

import math
import os
import random

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from uni6d_tv import ChannelConfig
from uni6d_tv.engine import (
    ModelSpec,
    SeededDataset,
    TrainConfig,
    build_lr_scheduler,
    build_optimizer,
    check_writable_dir,
    load_checkpoint,
    rt_weight_at,
    save_checkpoint,
)
from uni6d_tv.engine import checkpoint as checkpoint_module
from uni6d_tv.engine.checkpoint import rng_state, set_rng_state
from uni6d_tv.engine.data import GroupedBatchSampler, SkipBatches, aspect_ratio_groups


def _lrs(config, iters_per_epoch):
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.SGD([param], lr=config.lr)
    scheduler = build_lr_scheduler(optimizer, config, iters_per_epoch)
    out = []
    for _ in range(config.epochs * iters_per_epoch):
        out.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return out


# --- config ------------------------------------------------------------------------------------


def test_config_round_trips_through_json(tmp_path):
    config = TrainConfig(epochs=7, lr_milestones=(2, 4), rt_weights=(1, 3), rt_weight_milestones=(0, 20), max_iters=5)
    config.save(tmp_path / "c.json")
    loaded = TrainConfig.load(tmp_path / "c.json")
    assert loaded == config
    assert loaded.recipe_differences(config) == []
    changed = TrainConfig.from_dict({**config.to_dict(), "lr": 0.1, "max_iters": None})
    assert config.recipe_differences(changed) == ["lr: 0.0075 != 0.1"]  # max_iters is a run control


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"epochs": 0}, "epochs"),
        ({"lr": -1.0}, "lr"),
        ({"rt_weights": (1, 2)}, "same length"),
        ({"rt_weight_milestones": (1, 15, 25, 35)}, "start at epoch 0"),
        ({"lr_milestones": (25, 15)}, "increasing"),
        ({"device": "tpu"}, "device"),
        ({"max_iters": 0}, "max_iters"),
        ({"grad_clip_norm": 0.0}, "grad_clip_norm"),
        ({"optimizer": "adam"}, "optimizer must be one of"),
    ],
)
def test_config_rejects_bad_values(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**kwargs)


def test_config_rejects_unknown_fields():
    with pytest.raises(ValueError, match="unknown TrainConfig fields \\['learning_rate'\\]"):
        TrainConfig.from_dict({"learning_rate": 0.1})


def test_optimizer_is_the_configured_one_at_the_configured_rate():
    params = [torch.nn.Parameter(torch.ones(3))]
    sgd = build_optimizer(params, TrainConfig())
    assert type(sgd) is torch.optim.SGD
    assert sgd.defaults["momentum"] == 0.9 and sgd.defaults["weight_decay"] == 1e-4 and sgd.defaults["lr"] == 0.0075
    adamw = build_optimizer(params, TrainConfig(optimizer="adamw", lr=1e-3, weight_decay=0.05))
    assert type(adamw) is torch.optim.AdamW
    assert adamw.defaults["lr"] == 1e-3 and adamw.defaults["weight_decay"] == 0.05
    # the schedule drives either one
    scheduler = build_lr_scheduler(adamw, TrainConfig(optimizer="adamw", lr=1e-3, warmup_epochs=0, epochs=2, schedule_epochs=2, lr_milestones=(1,)), 1)
    adamw.step()
    scheduler.step()
    assert adamw.param_groups[0]["lr"] == pytest.approx(1e-4)


# --- schedules ---------------------------------------------------------------------------------


def test_lr_schedule_is_the_papers_recipe():
    config = TrainConfig()  # 40 epochs, warm-up 4, drops at 15/25/35
    lrs = _lrs(config, iters_per_epoch=2)
    warmup = 8
    assert lrs[0] == pytest.approx(config.lr * config.warmup_factor)
    factor = config.warmup_factor
    expected_warmup = [config.lr * (factor + (1 - factor) * i / warmup) for i in range(warmup)]
    assert lrs[:warmup] == pytest.approx(expected_warmup)
    assert lrs[warmup : 30] == pytest.approx([config.lr] * (30 - warmup))
    assert lrs[30:50] == pytest.approx([config.lr * 0.1] * 20)
    assert lrs[50:70] == pytest.approx([config.lr * 0.01] * 20)
    assert lrs[70:] == pytest.approx([config.lr * 0.001] * 10)


def test_rt_weight_schedule_follows_paper_and_scales_with_epochs():
    paper = TrainConfig()
    assert [rt_weight_at(e, paper) for e in (0, 14, 15, 24, 25, 34, 35, 39)] == [1, 1, 5, 5, 10, 10, 20, 20]
    short = TrainConfig(epochs=20)  # milestones 7.5, 12.5, 17.5 rounded up
    assert [rt_weight_at(e, short) for e in (0, 7, 8, 12, 13, 17, 18, 19)] == [1, 1, 5, 5, 10, 10, 20, 20]
    lrs = _lrs(short, iters_per_epoch=1)
    assert lrs[7] == pytest.approx(short.lr) and lrs[8] == pytest.approx(short.lr * 0.1)
    one_epoch = TrainConfig(epochs=1)
    assert rt_weight_at(0, one_epoch) == 1  # no milestone is reached earlier than in the paper


@settings(max_examples=25, deadline=None)
@given(epochs=st.integers(1, 60), epoch=st.integers(0, 59))
def test_rt_weight_never_runs_ahead_of_the_paper(epochs, epoch):
    epoch = min(epoch, epochs - 1)
    config = TrainConfig(epochs=epochs)
    fraction = epoch / epochs
    reached = [w for w, m in zip(config.rt_weights, config.rt_weight_milestones) if m / 40 <= fraction + 1e-12]
    assert rt_weight_at(epoch, config) <= reached[-1]


# --- checkpoints -------------------------------------------------------------------------------


def _checkpoint(value):
    return {"format": checkpoint_module.CHECKPOINT_FORMAT, "model_spec": None, "model": {"w": torch.full((3,), value)}}


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    save_checkpoint(_checkpoint(1.0), path)

    def crash_midway(obj, f):
        f.write(b"partial bytes")
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint_module.torch, "save", crash_midway)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(_checkpoint(2.0), path)
    monkeypatch.undo()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]  # no temporary left behind
    assert torch.equal(load_checkpoint(path)["model"]["w"], torch.ones(3))


def test_load_checkpoint_rejects_other_files(tmp_path):
    torch.save({"conv.weight": torch.zeros(2)}, tmp_path / "plain.pt")
    with pytest.raises(ValueError, match="is not a uni6d_tv checkpoint"):
        load_checkpoint(tmp_path / "plain.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a readable PyTorch checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_model_spec_stores_channels_and_tensors_weights_only(tmp_path):
    channels = ChannelConfig.parse("rgbd+uv+pe", pe_dim=8)
    spec = ModelSpec("uni6d_resnet18_fpn", {"channels": channels, "object_points": torch.rand(3, 5, 3), "min_size": 64})
    save_checkpoint({**_checkpoint(0.0), "model_spec": spec.to_dict()}, tmp_path / "c.pt")
    loaded = ModelSpec.from_dict(load_checkpoint(tmp_path / "c.pt")["model_spec"])
    assert loaded.kwargs["channels"] == channels
    assert loaded.differences(spec) == []
    other = ModelSpec("uni6d_resnet50_fpn", {**spec.kwargs, "channels": ChannelConfig.parse("rgbd")})
    diff = spec.differences(other)
    assert diff[0] == "architecture 'uni6d_resnet18_fpn' != 'uni6d_resnet50_fpn'"
    assert "channels: 'rgbd+uv+pe' != 'rgbd'" in diff


def test_model_spec_refuses_unstorable_kwargs():
    with pytest.raises(TypeError, match="cannot be stored in a checkpoint"):
        ModelSpec("x", {"fn": print}).to_dict()


def test_rng_state_round_trip():
    saved = rng_state()
    expected = (torch.rand(3), np.random.rand(3), random.random())
    torch.rand(5), np.random.rand(5), random.random()
    set_rng_state(saved)
    again = (torch.rand(3), np.random.rand(3), random.random())
    assert torch.equal(expected[0], again[0]) and np.array_equal(expected[1], again[1]) and expected[2] == again[2]


# --- output folder checks ----------------------------------------------------------------------


def test_writable_dir_check_creates_nothing(tmp_path):
    target = tmp_path / "a" / "b"
    assert check_writable_dir(target) == target
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "file").write_text("x")
    with pytest.raises(NotADirectoryError, match="is a file"):
        check_writable_dir(tmp_path / "file" / "run")
    with pytest.raises(NotADirectoryError, match="exists and is not a folder"):
        check_writable_dir(tmp_path / "file")


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write to read-only-permission folders")
def test_writable_dir_check_refuses_read_only_folder(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        with pytest.raises(PermissionError, match="not writable"):
            check_writable_dir(locked / "run")
    finally:
        locked.chmod(0o700)
    assert list(locked.iterdir()) == []


# --- data order ----------------------------------------------------------------------------------


class _RandomDataset(torch.utils.data.Dataset):
    def __init__(self, sizes):
        self.sizes = sizes

    def __len__(self):
        return len(self.sizes)

    def get_height_and_width(self, i):
        return self.sizes[i]

    def __getitem__(self, i):
        return torch.rand(2), float(np.random.rand()) + random.random()


def test_seeded_dataset_depends_only_on_seed_epoch_index():
    data = SeededDataset(_RandomDataset([(4, 4)] * 3), seed=5)
    outer = torch.get_rng_state()
    a = data[1]
    torch.rand(10)  # whatever the caller's RNG does in between
    b = data[1]
    assert torch.equal(a[0], b[0]) and a[1] == b[1]
    data.set_epoch(1)
    assert not torch.equal(data[1][0], a[0])
    assert not torch.equal(data[0][0], data[2][0])
    torch.set_rng_state(outer)
    before = torch.rand(1)
    torch.set_rng_state(outer)
    data[0]
    assert torch.equal(torch.rand(1), before)  # sampling leaves the caller's RNG alone


@settings(max_examples=30, deadline=None)
@given(
    sizes=st.lists(st.sampled_from([(48, 64), (64, 48), (64, 64), (32, 96)]), min_size=1, max_size=23),
    batch_size=st.integers(1, 5),
)
def test_grouped_batches_cover_every_index_once(sizes, batch_size):
    dataset = _RandomDataset(sizes)
    groups = aspect_ratio_groups(dataset, factor=3)
    sampler = torch.randperm(len(sizes), generator=torch.Generator().manual_seed(0)).tolist()
    batches = list(GroupedBatchSampler(sampler, groups, batch_size))
    assert len(batches) == len(GroupedBatchSampler(sampler, groups, batch_size)) == math.ceil(len(sizes) / batch_size)
    assert sorted(i for b in batches for i in b) == list(range(len(sizes)))
    mixed = [b for b in batches if len({groups[i] for i in b}) > 1]
    assert len(mixed) <= len(set(groups)) - 1  # only the leftovers at the end mix groups
    assert all(batches.index(b) >= len(batches) - len(set(groups)) for b in mixed)
    skipped = list(SkipBatches(GroupedBatchSampler(sampler, groups, batch_size), 1))
    assert skipped == batches[1:]
