"""``uni6d demo``: the mean-pose baseline, the settings, the output folder checks, and a tiny run end to end."""

import argparse
import json
import math
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings as hypothesis_settings, strategies as st

from uni6d_tv.cli.demo import settings_from_args
from uni6d_tv.demo import DemoData, DemoSettings, MeanPoseBaseline, chordal_mean_rotation, demo_objects, run_demo
from uni6d_tv.demo import cpu
from uni6d_tv.engine import TrainConfig, load_model
from uni6d_tv.geometry import project, quaternion_to_rotation_matrix


# fewer images, epochs and points than --quick: the whole run in seconds
TINY = {
    "data": {"num_train": 6, "num_test": 3, "eval_points": 100, "num_overlays": 2, "workers": 1},
    "train": {"epochs": 1, "batch_size": 2, "lr_milestones": [], "rt_weights": [1], "rt_weight_milestones": [0]},
    "model": {"num_model_points": 64, "kwargs": {"loss_weights": {"abc": 2.0}}},
}  # fmt: skip


def _subprocess_env():
    # OpenMP threads that busy-wait collapse when the CI machine's cores are all taken
    return {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}


def _axis_angle(axis, angle):
    axis = torch.as_tensor(axis, dtype=torch.float64)
    axis = axis / axis.norm()
    half = torch.tensor(angle / 2, dtype=torch.float64)
    return quaternion_to_rotation_matrix(torch.cat((half.cos()[None], half.sin() * axis)))


def _is_rotation(R):
    identity = torch.eye(3, dtype=R.dtype)
    return torch.allclose(R @ R.T, identity, atol=1e-9) and abs(float(torch.linalg.det(R)) - 1) < 1e-9


# --- chordal mean ----------------------------------------------------------------------------------


def test_chordal_mean_of_a_symmetric_spread_is_its_centre():
    centre = _axis_angle([1.0, 2.0, -0.5], 1.1)
    spread = torch.stack([centre @ _axis_angle([0.0, 0.0, 1.0], a) for a in (-0.7, -0.2, 0.0, 0.2, 0.7)])
    assert torch.allclose(chordal_mean_rotation(spread), centre, atol=1e-9)


def test_chordal_mean_of_one_rotation_is_itself():
    R = _axis_angle([0.3, -1.0, 0.2], 2.5)
    assert torch.allclose(chordal_mean_rotation(R[None]), R, atol=1e-9)


quaternions = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda q: sum(x * x for x in q) > 1e-2
)


@hypothesis_settings(max_examples=40, deadline=None)
@given(st.lists(quaternions, min_size=1, max_size=8), quaternions)
def test_chordal_mean_is_a_rotation_and_left_equivariant(qs, q_left):
    rotations = quaternion_to_rotation_matrix(torch.tensor(qs, dtype=torch.float64))
    Q = quaternion_to_rotation_matrix(torch.tensor(q_left, dtype=torch.float64))
    mean = chordal_mean_rotation(rotations)
    assert _is_rotation(mean)
    # the mean of a rotated set is the rotated mean, unless the set's mean is degenerate
    singular = torch.linalg.svdvals(rotations.mean(0))
    if singular[1] - singular[2] > 1e-3 and singular[2] > 1e-3:
        assert torch.allclose(chordal_mean_rotation(Q @ rotations), Q @ mean, atol=1e-6)


def test_chordal_mean_rejects_empty_input():
    with pytest.raises(ValueError, match=r"non-empty \[N, 3, 3\]"):
        chordal_mean_rotation(torch.zeros(0, 3, 3))


# --- the baseline ----------------------------------------------------------------------------------


def _targets():
    R1, R2 = _axis_angle([0, 0, 1.0], 0.3), _axis_angle([0, 0, 1.0], -0.3)
    return [
        {"labels": torch.tensor([1, 2]), "rotations": torch.stack([R1, _axis_angle([1.0, 0, 0], 1.0)]),
         "translations": torch.tensor([[0.1, 0.0, 0.6], [0.0, 0.1, 1.0]])},
        {"labels": torch.tensor([1]), "rotations": R2[None], "translations": torch.tensor([[-0.1, 0.0, 0.8]])},
    ]  # fmt: skip


def test_baseline_fits_class_means():
    baseline = MeanPoseBaseline.fit(_targets())
    assert baseline.depths == pytest.approx({1: 0.7, 2: 1.0})
    assert torch.allclose(baseline.rotations[1], torch.eye(3, dtype=torch.float64), atol=1e-9)
    assert baseline.default_depth == pytest.approx(0.8)


def test_baseline_places_the_mean_pose_on_the_box_ray():
    baseline = MeanPoseBaseline.fit(_targets())
    K = torch.tensor([[200.0, 0.0, 80.0], [0.0, 210.0, 60.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    prediction = {
        "boxes": torch.tensor([[10.0, 20.0, 50.0, 40.0], [100.0, 60.0, 121.0, 90.0], [0.0, 0.0, 4.0, 4.0]]),
        "labels": torch.tensor([1, 2, 7]),
        "scores": torch.tensor([0.9, 0.8, 0.7]),
    }
    out = baseline(prediction, K)
    assert out["scores"] is prediction["scores"] and out["rotations"].shape == (3, 3, 3)
    # pixel-edge boxes: the centre pixel of [10, 50) x [20, 40) is (29.5, 29.5)
    centres = torch.tensor([[29.5, 29.5], [110.0, 74.5], [1.5, 1.5]], dtype=torch.float64)
    assert torch.allclose(project(out["translations"].double(), K), centres, atol=1e-4)
    # class 7 never appeared in training: the overall means stand in
    assert out["translations"][:, 2].tolist() == pytest.approx([0.7, 1.0, 0.8], abs=1e-6)
    assert torch.allclose(out["rotations"][1].double(), baseline.rotations[2], atol=1e-6)
    assert torch.allclose(out["rotations"][2].double(), baseline.default_rotation, atol=1e-6)


def test_baseline_of_no_detections():
    baseline = MeanPoseBaseline.fit(_targets())
    empty = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.int64), "scores": torch.zeros(0)}
    out = baseline(empty, torch.eye(3))
    assert out["rotations"].shape == (0, 3, 3) and out["translations"].shape == (0, 3)


def test_baseline_needs_instances():
    with pytest.raises(ValueError, match="at least one instance"):
        MeanPoseBaseline.fit([{"labels": torch.zeros(0, dtype=torch.int64), "rotations": torch.zeros(0, 3, 3),
                               "translations": torch.zeros(0, 3)}])  # fmt: skip


# --- settings and output folders -------------------------------------------------------------------


def _args(**overrides):
    base = dict(quick=False, settings=None, workers=None, real_frames=None)
    return argparse.Namespace(**{**base, **overrides})


def test_settings_from_args():
    assert settings_from_args(_args()) == DemoSettings.full()
    assert settings_from_args(_args(quick=True)) == DemoSettings.quick()
    assert DemoSettings.quick().data.workers == 1  # the demo's data is made in this process
    tuned = settings_from_args(_args(quick=True, settings='{"data": {"num_train": 7}}', workers=2))
    assert (tuned.data.num_train, tuned.data.workers) == (7, 2) and tuned.train == DemoSettings.quick().train
    # the demo's schedule is in real epochs: epochs alone sets the schedule's scale too
    shorter = settings_from_args(_args(quick=True, settings='{"train": {"epochs": 3}}'))
    assert (shorter.train.epochs, shorter.train.schedule_epochs) == (3, 3)
    with pytest.raises(ValueError, match="workers must be an integer >= 1"):
        DemoData(workers=0)
    with pytest.raises(ValueError, match="unknown demo settings"):
        settings_from_args(_args(settings='{"data": {"num_trains": 7}}'))
    with pytest.raises(ValueError, match="not valid JSON"):
        settings_from_args(_args(settings="{num_train: 7"))
    with pytest.raises(ValueError, match="positive integer"):
        DemoSettings(train=replace(DemoSettings.full().train, epochs=0))


def test_texture_setting_paints_the_objects():
    for texture in ("pattern", "gradient"):
        objects, _ = demo_objects(DemoSettings.full().data.objects[:2], None, texture)
        assert {obj.appearance.kind for obj in objects} == {"procedural" if texture == "pattern" else "gradient"}
    with pytest.raises(ValueError, match="texture must be one of"):
        demo_objects(DemoSettings.full().data.objects[:1], None, "stripes")


def test_quick_is_smaller_than_full():
    quick, full = DemoSettings.quick(), DemoSettings.full()
    assert quick.data.num_train * quick.train.epochs < full.data.num_train * full.train.epochs
    assert quick.data.image_size == full.data.image_size and quick.data.objects == full.data.objects
    assert quick.model == full.model


def test_presets_keep_their_training_runs_and_model():
    """The presets' recipes, as the demo trained them before the settings became a Recipe."""
    shared = dict(batch_size=4, optimizer="adamw", lr=0.001, warmup_epochs=1.0, rt_weights=(1.0, 5.0),
                  grad_clip_norm=10.0, amp=False, device="cpu")  # fmt: skip
    presets = {DemoSettings.full: (24, 18), DemoSettings.quick: (9, 7), DemoSettings.real: (16, 12),
               DemoSettings.real_quick: (6, 5)}  # fmt: skip
    for preset, (epochs, milestone) in presets.items():
        expected = TrainConfig(epochs=epochs, schedule_epochs=epochs, lr_milestones=(milestone,),
                               rt_weight_milestones=(0, milestone), **shared)  # fmt: skip
        assert preset().train == expected, preset.__name__
        assert preset().model == DemoSettings.full().model, preset.__name__
    model = DemoSettings.full().model
    assert (model.arch, model.num_model_points) == ("uni6d_resnet18_fpn", 256)
    assert {k: model.kwargs[k] for k in ("fpn_channels", "representation_size", "mask_head_layers", "loss_weights")} == {
        "fpn_channels": 64, "representation_size": 256, "mask_head_layers": [128, 128], "loss_weights": {"abc": 1.0}}


def test_earlier_outputs_are_kept_without_overwrite(tmp_path):
    (tmp_path / "results.txt").write_text("an earlier run")
    with pytest.raises(FileExistsError, match="--overwrite"):
        run_demo(tmp_path, settings=DemoSettings.from_dict(TINY), progress=False)
    assert (tmp_path / "results.txt").read_text() == "an earlier run"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results.txt"]


def test_unwritable_output_folder_is_refused(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    result = subprocess.run(
        [sys.executable, "-m", "uni6d_tv.cli", "demo", "--out", str(blocker / "demo"), "--no-progress"],
        capture_output=True, text=True, env=_subprocess_env(), timeout=120,
    )  # fmt: skip
    assert result.returncode == 2
    assert "uni6d demo: error:" in result.stderr and "is a file" in result.stderr
    assert blocker.read_text() == "not a folder"


# --- a tiny run ------------------------------------------------------------------------------------


def test_tiny_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "uni6d_tv.cli", "demo", "--out", str(out), "--seed", "3", "--no-progress",
         "--settings", json.dumps(TINY)],
        capture_output=True, text=True, env=_subprocess_env(), timeout=300,
    )  # fmt: skip
    assert result.returncode in (0, 1), result.stderr[-3000:]
    text = result.stdout
    assert "ADD-S AUC" in text and "baseline" in text
    # the verdict matches the exit status: 0 when the model beats the baseline, 1 when not
    assert ("does NOT beat the baseline" in text) == (result.returncode == 1)

    summary = json.loads((out / "summary.json").read_text())
    for name, path in summary["paths"].items():
        assert Path(path).exists(), name
        assert str(path) in text, f"the {name} path is not printed"
    for who in ("model", "baseline"):
        for key in ("add_s_auc", "add_or_add_s_auc", "add_s_accuracy"):
            assert 0.0 <= summary[who][key] <= 1.0 and math.isfinite(summary[who][key])
    assert summary["learned"] == (summary["model"]["add_s_auc"] > summary["baseline"]["add_s_auc"])
    # one row per pose source, on the same detections; the model's own source among them
    assert set(summary["pose_sources"]) == {"rt", "abc", "rt+icp", "abc+icp", "auto"}
    assert summary["pose_sources"][summary["pose_source"]]["add_s_auc"] == summary["model"]["add_s_auc"]
    assert summary["pose_sources"]["rt"]["ms_added"] == 0
    assert "Every pose source on the same detections" in text and "Best pose source:" in text
    assert set(summary["coco"]) == {"bbox", "segm"}
    assert 0.0 <= summary["bop"]["bop_ar"] <= 1.0 and "AR_MSSD" in text
    assert summary["seconds"]["total"] > 0

    assert "ADD-S AUC" in (out / "results.md").read_text()
    assert (out / "results.txt").read_text().strip() == text.strip()
    header = (out / "results_model.csv").read_text().splitlines()[0]
    assert header.startswith("name,class_id,symmetric,count,misses,add_s_auc")
    from uni6d_tv.metrics import bop_results_filename

    bop_results = Path(summary["paths"]["bop_results"])
    assert bop_results_filename("uni6d-demo", "data", "train_synt") == bop_results.name
    assert bop_results.read_text().startswith("scene_id,im_id,obj_id,score,R,t,time")
    # `uni6d score` on the demo's outputs takes the held-out targets written beside the results
    # (not the training scene of the same split folder): it prints the demo's AR, with no warning
    scored = subprocess.run(
        [sys.executable, "-m", "uni6d_tv.cli", "score", "--data", str(out / "data"), "--split", "train_synt",
         "--results", str(bop_results)],
        capture_output=True, text=True, env=_subprocess_env(), timeout=300,
    )  # fmt: skip
    assert scored.returncode == 0, scored.stderr[-3000:]
    assert "warning" not in scored.stdout and "test_targets_bop19.json (beside --results)" in scored.stdout
    assert scored.stdout.split("all (pooled)")[1].split()[4] == f"{100 * summary['bop']['bop_ar']:.2f}"

    overlays = sorted((out / "overlays").glob("*.png"))
    assert len(overlays) == TINY["data"]["num_overlays"] == len(summary["overlays"])
    from PIL import Image

    width, height = DemoSettings.full().data.image_size
    with Image.open(overlays[0]) as picture:  # ground truth | model | baseline, drawn twice the size, titled
        assert picture.mode == "RGB" and picture.size[0] == 3 * 2 * width + 8
        assert 2 * height + 10 < picture.size[1] < 2 * height + 60
        title_bar = np.asarray(picture)[: picture.size[1] - 2 * height]
        assert (title_bar == 255).all(axis=2).any() and (title_bar == 32).all(axis=2).mean() > 0.5

    model, spec, checkpoint = load_model(out / "train" / "last.pt", arch_prefix="uni6d")
    assert spec.arch == "uni6d_resnet18_fpn"
    assert model.loss_weights["abc"] == TINY["model"]["kwargs"]["loss_weights"]["abc"]
    assert checkpoint["metadata"]["class_names"][1] == DemoSettings.full().data.objects[0]


@pytest.mark.parametrize("busy, cores, expected", [(0.1, 2, 2), (0.9, 2, 1), (1.6, 2, 1), (3.0, 8, 5), (9.0, 4, 1)])
def test_idle_cores_leaves_the_busy_cores_alone(monkeypatch, busy, cores, expected):
    monkeypatch.setattr(cpu, "_busy_cores", lambda seconds: busy)
    monkeypatch.setattr(cpu.os, "cpu_count", lambda: cores)
    monkeypatch.setattr(torch, "get_num_threads", lambda: cores)
    assert cpu.idle_cores() == expected


def test_busy_cores_measures_this_machine():
    busy = cpu._busy_cores(0.05)
    assert 0.0 <= busy <= (os.cpu_count() or 1) + 1e-6
