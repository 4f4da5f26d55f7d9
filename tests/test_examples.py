"""The drop-in examples run: the torchvision-style training loop, then prediction on one RGB-D pair."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from uni6d_tv.engine import load_model

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"


def _run(script, *args, timeout=240):
    # OpenMP threads that busy-wait collapse when the CI machine's cores are all taken
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / script), *map(str, args)], capture_output=True, text=True, env=env, timeout=timeout
    )
    assert result.returncode == 0, f"{script} failed:\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}"
    return result.stdout


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("torchvision_style")
    stdout = _run("train_torchvision_style.py", "--quick", "--out", out)
    return out, stdout


def test_torchvision_style_training_runs_and_saves_a_loadable_model(trained):
    out, stdout = trained
    # the tutorial's log lines, the evaluation tables, and the saved model
    assert "Epoch: [0] [0/" in stdout and "loss_rt" in stdout and "loss_mask" in stdout
    assert "COCO bbox mAP" in stdout and "ADD-S AUC" in stdout
    model, spec, checkpoint = load_model(out / "model.pt", arch_prefix="uni6d")
    assert spec.arch == "uni6d_resnet18_fpn"
    # three objects; BOPDataset's default labels are the BOP obj_ids, so the classes run to the largest id
    labels = {int(label) for label in checkpoint["metadata"]["class_names"]}
    assert len(labels) == 3
    assert model.roi_heads.box_predictor.cls_score.out_features == max(labels) + 1
    for name, value in model.state_dict().items():
        if isinstance(value, torch.Tensor) and value.is_floating_point():
            assert torch.isfinite(value).all(), name


def test_predict_rgbd_writes_an_overlay(trained):
    out, _ = trained
    scene = out / "tiny_data" / "train_synt" / "000000"
    camera = json.loads((scene / "scene_camera.json").read_text())["0"]
    fx, _, cx, _, fy, cy = camera["cam_K"][:6]
    overlay = out / "overlay.png"
    stdout = _run(
        "predict_rgbd.py", "--checkpoint", out / "model.pt", "--rgb", scene / "rgb" / "000000.png",
        "--depth", scene / "depth" / "000000.png", "--K", f"{fx},{fy},{cx},{cy}",
        "--depth-scale", camera["depth_scale"] / 1000, "--score-threshold", 0.0, "--out", overlay,
    )  # fmt: skip
    assert "detections with score >= 0.0" in stdout and f"saved {overlay}" in stdout
    from PIL import Image

    with Image.open(overlay) as picture:
        assert (picture.size, picture.mode) == ((128, 96), "RGB")


def test_predict_rgbd_refuses_a_missing_image(trained, tmp_path):
    out, _ = trained
    env = {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}
    result = subprocess.run(
        [sys.executable, str(EXAMPLES / "predict_rgbd.py"), "--checkpoint", str(out / "model.pt"),
         "--rgb", str(tmp_path / "missing.png"), "--depth", str(tmp_path / "missing_depth.png"),
         "--K", "100,100,50,40", "--out", str(tmp_path / "overlay.png")],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert result.returncode != 0 and "does not exist" in result.stderr
    assert not (tmp_path / "overlay.png").exists()


SHARED_YCBV = REPO.parent / "shared" / "data" / "ycbv"


@pytest.mark.skipif(not (SHARED_YCBV / "real_video").is_dir(), reason="needs ../shared/data/ycbv/real_video (reference data)")
def test_refine_real_frame_draws_the_outlines_and_improves_the_pose(tmp_path):
    out = tmp_path / "refined.png"
    stdout = _run(
        "refine_real_frame.py", "--frame", SHARED_YCBV / "real_video" / "0001" / "000001", "--models",
        SHARED_YCBV / "models", "--instance", "1", "--degrees", "10", "--cm", "2", "--out", out,
    )  # fmt: skip
    errors = {line.split(":")[0].strip(): float(line.split()[-2]) for line in stdout.splitlines() if " cm" in line and "ADD" in line}
    assert errors["ground truth"] == 0.0 and errors["refined"] < errors["start"]
    import cv2

    image = cv2.imread(str(out))
    assert image is not None and image.shape[:2] == (480, 640)
    # the three outlines are drawn: pure red, green and white pixels
    assert (image == (0, 0, 255)).all(-1).any() and (image == (0, 220, 0)).all(-1).any()
