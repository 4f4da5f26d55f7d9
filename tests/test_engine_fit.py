"""``fit`` on a tiny torchvision Mask R-CNN: resume equals an uninterrupted run, bad input, eval."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from torch import nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
from torchvision.ops import MultiScaleRoIAlign

from conftest import FEW_PROPOSALS
from uni6d_tv.engine import CHECKPOINT_NAME, LOG_NAME, TrainConfig, collate_fn, fit, load_checkpoint, train_one_epoch


def tiny_maskrcnn(seed: int = 0) -> MaskRCNN:
    """A torchvision Mask R-CNN with a two-layer backbone and slim heads: milliseconds a step."""
    torch.manual_seed(seed)
    width = 16
    backbone = nn.Sequential(
        nn.Conv2d(3, width, 3, stride=2, padding=1),
        nn.ReLU(),
        nn.Conv2d(width, width, 3, stride=2, padding=1),
        nn.ReLU(),
    )
    backbone.out_channels = width
    return MaskRCNN(
        backbone,
        min_size=64,
        max_size=80,
        rpn_anchor_generator=AnchorGenerator(sizes=((16, 32),), aspect_ratios=((1.0,),)),
        box_roi_pool=MultiScaleRoIAlign(["0"], output_size=7, sampling_ratio=2),
        box_head=TwoMLPHead(width * 7 * 7, 32),
        box_predictor=FastRCNNPredictor(32, 3),
        mask_roi_pool=MultiScaleRoIAlign(["0"], output_size=14, sampling_ratio=2),
        mask_head=MaskRCNNHeads(width, (width,), 1),
        mask_predictor=MaskRCNNPredictor(width, width, 3),
        rpn_batch_size_per_image=32,
        **FEW_PROPOSALS,
    )


class BoxesDataset(torch.utils.data.Dataset):
    """Images with one bright box each; the box colour is random, as augmentation would be."""

    def __init__(self, size: int = 4):
        self.size = size

    def __len__(self):
        return self.size

    def __getitem__(self, i):
        image = torch.rand(3, 64, 80, generator=torch.Generator().manual_seed(i)) * 0.2
        x0 = 8 + 6 * i
        image[:, 10:40, x0 : x0 + 30] += torch.rand(3, 1, 1)  # draws on the global RNG
        mask = torch.zeros(1, 64, 80, dtype=torch.uint8)
        mask[0, 10:40, x0 : x0 + 30] = 1
        box = torch.tensor([[x0, 10.0, x0 + 30, 40.0]])
        return image, {"boxes": box, "labels": torch.tensor([1 + i % 2]), "masks": mask}


def _config(**overrides):
    base = dict(epochs=2, batch_size=2, lr=0.002, warmup_epochs=10, progress=False, device="cpu")
    return TrainConfig(**{**base, **overrides})


def _log(run_dir):
    return [json.loads(line) for line in (run_dir / LOG_NAME).read_text().splitlines()]


def _weights(run_dir):
    return load_checkpoint(run_dir / CHECKPOINT_NAME)["model"]


def test_resumed_run_equals_uninterrupted_run(tmp_path):
    full = fit(tiny_maskrcnn(), BoxesDataset(), _config(), out_dir=tmp_path / "full")
    assert (full.epochs_done, full.global_step, full.stopped_early) == (2, 4, False)

    # stop mid-epoch 1 (after 3 of 4 iterations), then resume from a freshly built model
    # whose initial weights differ: everything must come from the checkpoint
    part = fit(tiny_maskrcnn(), BoxesDataset(), _config(max_iters=3), out_dir=tmp_path / "resumed")
    assert (part.epochs_done, part.global_step, part.stopped_early) == (1, 3, True)
    mid = load_checkpoint(tmp_path / "resumed" / CHECKPOINT_NAME)
    assert (mid["epoch"], mid["iteration"], mid["global_step"]) == (1, 1, 3)
    # the worker count is a run control: per-sample seeding makes the data independent of it
    with (tmp_path / "resumed" / LOG_NAME).open("a") as log:
        log.write('{"type": "iter", "epoch": 1, "iter": 2, "st')  # a record cut short by the kill
    rest = fit(tiny_maskrcnn(seed=1), BoxesDataset(), _config(workers=1), out_dir=tmp_path / "resumed", resume=True)
    assert (rest.epochs_done, rest.global_step, rest.stopped_early) == (2, 4, False)

    expected, got = _weights(tmp_path / "full"), _weights(tmp_path / "resumed")
    assert expected.keys() == got.keys()
    # same seed, same CPU kernels, same batches and RNG draws: bit-identical on one machine
    for name in expected:
        assert torch.equal(expected[name], got[name]), name
    changed = [n for n in expected if not torch.equal(expected[n], tiny_maskrcnn().state_dict()[n])]
    assert changed  # training did move the weights
    full_log, resumed_log = _log(tmp_path / "full"), _log(tmp_path / "resumed")
    strip = lambda records: [{k: v for k, v in r.items() if k != "time_s"} for r in records]  # noqa: E731
    assert strip(resumed_log) == strip(full_log)  # the redone iteration is logged once, epoch means whole


def test_resume_refuses_other_recipe_and_missing_checkpoint(tmp_path):
    fit(tiny_maskrcnn(), BoxesDataset(2), _config(epochs=1, max_iters=1), out_dir=tmp_path / "run")
    before = sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "run").iterdir())
    with pytest.raises(ValueError, match=r"recipe differs .*lr: 0.002 != 0.01"):
        fit(tiny_maskrcnn(), BoxesDataset(2), _config(epochs=1, lr=0.01), out_dir=tmp_path / "run", resume=True)
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "run").iterdir()) == before
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        fit(tiny_maskrcnn(), BoxesDataset(2), _config(), out_dir=tmp_path / "fresh", resume=True)
    assert not (tmp_path / "fresh").exists()


def test_bad_input_fails_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="train_dataset is empty"):
        fit(tiny_maskrcnn(), BoxesDataset(0), _config(), out_dir=tmp_path / "empty")
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(NotADirectoryError, match="is a file"):
        fit(tiny_maskrcnn(), BoxesDataset(), _config(), out_dir=tmp_path / "a_file" / "run")
    with pytest.raises(TypeError, match="map-style dataset"):
        fit(tiny_maskrcnn(), iter([]), _config(), out_dir=tmp_path / "iterable")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]


def test_non_finite_loss_stops_with_a_clear_error(tmp_path):
    class Exploding(BoxesDataset):
        def __getitem__(self, i):
            image, target = super().__getitem__(i)
            return image * math.inf, target

    with pytest.raises(FloatingPointError, match="training loss is nan at iteration 1"):
        fit(tiny_maskrcnn(), Exploding(2), _config(epochs=1), out_dir=tmp_path / "run")


def test_periodic_evaluation_is_logged_and_leaves_training_unchanged(tmp_path):
    calls = []

    def evaluator(model, dataset, device):
        assert not model.training
        calls.append(len(dataset))
        with torch.no_grad():
            outputs = model([dataset[0][0].to(device)])
        torch.rand(100)  # an evaluator drawing random numbers must not shift training
        return {"detections": float(len(outputs[0]["boxes"]))}

    config = _config(epochs=2, eval_every_epochs=1, checkpoint_every_iters=1)
    val = BoxesDataset(1)
    fit(tiny_maskrcnn(), BoxesDataset(), config, out_dir=tmp_path / "eval", val_dataset=val, evaluator=evaluator)
    fit(tiny_maskrcnn(), BoxesDataset(), _config(epochs=2), out_dir=tmp_path / "plain")
    assert calls == [1, 1]
    evals = [r for r in _log(tmp_path / "eval") if r["type"] == "eval"]
    assert [r["epoch"] for r in evals] == [0, 1] and all("detections" in r for r in evals)
    a, b = _weights(tmp_path / "eval"), _weights(tmp_path / "plain")
    assert all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="needs an evaluator"):
        fit(tiny_maskrcnn(), BoxesDataset(), config, out_dir=tmp_path / "x", val_dataset=BoxesDataset(1))


def test_aspect_ratio_grouping_and_workers_train(tmp_path):
    result = fit(
        tiny_maskrcnn(),
        BoxesDataset(3),
        _config(epochs=1, aspect_ratio_group_factor=3, workers=1, batch_size=2),
        out_dir=tmp_path / "run",
    )
    assert result.global_step == 2  # ceil(3 / 2) batches
    assert [r["iter"] for r in _log(tmp_path / "run") if r["type"] == "iter"] == [1, 2]


def test_mixed_precision_branch_steps_through_the_grad_scaler():
    """fit enables AMP on CUDA only; the same code path runs here with CPU autocast (bfloat16)."""
    model = tiny_maskrcnn()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    optimizer = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9)
    loader = torch.utils.data.DataLoader(BoxesDataset(2), batch_size=2, collate_fn=collate_fn)
    scaler = torch.amp.GradScaler("cpu", enabled=True)
    means = train_one_epoch(model, optimizer, loader, torch.device("cpu"), scaler=scaler, grad_clip_norm=1.0)
    assert means["iterations"] == 1 and math.isfinite(means["loss"])
    assert scaler.state_dict()["_growth_tracker"] == 1  # a step was taken, not skipped for inf gradients
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items())


KILLED_WORKER = textwrap.dedent(
    """
    import sys, time
    import torch
    torch.set_num_threads(1)  # as conftest sets it here: another thread count changes float sums
    sys.path.insert(0, {tests_dir!r})
    from test_engine_fit import BoxesDataset, _config, tiny_maskrcnn
    from uni6d_tv.engine import fit

    class SlowBoxes(BoxesDataset):
        def __getitem__(self, i):
            time.sleep(0.3)  # time for the test to kill the run mid-epoch
            return super().__getitem__(i)

    fit(tiny_maskrcnn(), SlowBoxes(), _config(batch_size=1, checkpoint_every_iters=1), out_dir=sys.argv[1])
    """
)


def test_killed_process_resumes_to_the_uninterrupted_result(tmp_path):
    """SIGKILL a training process right after a mid-epoch checkpoint, then resume it."""
    script = tmp_path / "worker.py"
    script.write_text(KILLED_WORKER.format(tests_dir=str(Path(__file__).resolve().parent)))
    run = tmp_path / "killed"
    worker = subprocess.Popen([sys.executable, str(script), str(run)], env={**os.environ, "CUDA_VISIBLE_DEVICES": ""})
    try:
        deadline = time.monotonic() + 240
        while not (run / CHECKPOINT_NAME).exists():
            assert worker.poll() is None, "the training process ended before writing a checkpoint"
            assert time.monotonic() < deadline, "no checkpoint within 240 s"
            time.sleep(0.02)
        worker.send_signal(signal.SIGKILL)
    finally:
        worker.wait()
    killed_at = load_checkpoint(run / CHECKPOINT_NAME)  # atomic writes: never a torn file
    assert killed_at["iteration"] > 0, "the kill was meant to land mid-epoch"

    config = _config(batch_size=1, checkpoint_every_iters=1)
    fit(tiny_maskrcnn(seed=3), BoxesDataset(), config, out_dir=run, resume=True)
    fit(tiny_maskrcnn(), BoxesDataset(), config, out_dir=tmp_path / "whole")
    expected, got = _weights(tmp_path / "whole"), _weights(run)
    assert all(torch.equal(expected[k], got[k]) for k in expected)
    assert not list(run.glob(".*.tmp"))
