"""The code that a GPU runs, reached on the CPU: device-parametrised copies, synchronisation, AMP, channels_last.

Each test takes the device as a parameter: the CPU always, CUDA as well where there is one.
The CPU stand-ins run the same code as the CUDA runs: autocast in bfloat16 (CUDA: float16),
a GradScaler, ``non_blocking`` copies, and ``torch.cuda.synchronize`` only on CUDA.
"""

import math

import pytest
import torch

from test_model import render_scene, SCENE_A, SCENE_B, small_model
from uni6d_tv import encode_rgbd
from uni6d_tv.engine import train_one_epoch
from uni6d_tv.engine.data import collate_fn
from uni6d_tv.engine.device import synchronize, to_device

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def test_synchronize_calls_cuda_only_for_cuda(monkeypatch):
    calls = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: calls.append(device))
    synchronize(torch.device("cpu"))
    assert calls == []
    synchronize(torch.device("cuda", 0))  # the CUDA branch, with CUDA's call stubbed
    assert calls == [torch.device("cuda", 0)]


@pytest.mark.parametrize("device", DEVICES + ["meta"])
def test_to_device_moves_every_tensor_of_nested_targets(device):
    frame, target = render_scene(SCENE_A)
    batch = ([frame], [dict(target, image_id=7, name="a")])
    images, targets = to_device(batch, torch.device(device))
    assert images[0].device.type == device and isinstance(images, list)
    assert all(v.device.type == device for v in targets[0].values() if isinstance(v, torch.Tensor))
    assert targets[0]["image_id"] == 7 and targets[0]["name"] == "a"
    assert frame.device.type == "cpu"  # a copy, the input is left where it was


def _samples():
    return [render_scene(SCENE_A), render_scene(SCENE_B)]


@pytest.mark.parametrize("device", DEVICES)
def test_uni6d_trains_with_autocast_and_a_grad_scaler(device):
    """fit turns AMP on for CUDA (float16); here the same epoch runs with the device's autocast dtype."""
    device = torch.device(device)
    model = small_model().to(device)
    before = {k: v.clone() for k, v in model.state_dict().items() if isinstance(v, torch.Tensor)}
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=0.01, momentum=0.9)
    loader = torch.utils.data.DataLoader(_samples(), batch_size=2, collate_fn=collate_fn)
    scaler = torch.amp.GradScaler(device.type, enabled=True)
    means = train_one_epoch(model, optimizer, loader, device, scaler=scaler, grad_clip_norm=10.0)
    assert means["iterations"] == 1 and math.isfinite(means["loss"])
    assert {"loss_rt", "loss_abc", "loss_mask"} <= set(means)
    assert scaler.state_dict()["_growth_tracker"] == 1  # the step was taken, not skipped for inf gradients
    assert any(not torch.equal(before[k], v) for k, v in model.state_dict().items() if k in before)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("channels_last", [False, True])
def test_uni6d_predicts_with_autocast_as_in_fp32(device, channels_last):
    """Inference under autocast (bfloat16 on the CPU, float16 on CUDA), channels_last or not: as
    many detections as in fp32, finite, and the poses in float32 (boxes and scores keep
    torchvision's autocast dtype)."""
    device = torch.device(device)
    torch.manual_seed(0)
    model = small_model(box_score_thresh=-1.0).eval().to(device)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    rgb, depth = torch.rand(48, 64, 3, device=device), 0.8 + 0.2 * torch.rand(48, 64, device=device)
    K = torch.tensor([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    frame = encode_rgbd(rgb, depth, K)  # encoded on the images' device
    assert frame.device.type == device.type
    with torch.no_grad():
        reference = model([frame])[0]
        with torch.autocast(device.type):
            mixed = model([frame])[0]
    assert len(mixed["boxes"]) == len(reference["boxes"]) == model.roi_heads.detections_per_img
    for key in ("boxes", "scores", "masks", "rotations", "translations", "quaternions"):
        assert mixed[key].device.type == device.type and torch.isfinite(mixed[key]).all(), key
    for key in ("rotations", "translations", "quaternions"):
        assert mixed[key].dtype == torch.float32, key
    torch.testing.assert_close(mixed["quaternions"].norm(dim=-1), torch.ones(len(mixed["boxes"]), device=device))
