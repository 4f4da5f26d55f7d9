"""``uni6d check``: the ground truth of a dataset against its depth, masks and models.

A synthetic BOP split passes; the same split with its depth scale off by 10 (an injected unit
error) or one instance's pose moved 3 cm (a perturbed pose) is flagged there, and only there.
The shared real YCB-Video frames pass.
"""

import json
import shutil
from pathlib import Path

import pytest

from uni6d_tv.cli import main
from uni6d_tv.datasets import BOPDataset, YCBVideoDataset, load_ycbv_models
from uni6d_tv.datasets.checks import check_dataset
from uni6d_tv.synth.generate import generate_dataset
from uni6d_tv.synth.objects import procedural_objects
from uni6d_tv.synth.scene import SceneConfig

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="module")
def clean_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("check") / "synth"
    generate_dataset(root, num_images=2, size=(128, 96), objects=procedural_objects()[:3], split="test", workers=1,
                     progress=False, scene_config=SceneConfig(objects_per_image=(2, 3)))  # fmt: skip
    return root


def _edited(clean_split, tmp_path, name, edit):
    root = tmp_path / "edited"
    shutil.copytree(clean_split, root)
    path = root / "test" / "000000" / name
    content = json.loads(path.read_text())
    edit(content)
    path.write_text(json.dumps(content))
    return root


def test_a_clean_synthetic_split_passes(clean_split):
    report = check_dataset(BOPDataset(clean_split, "test", check_units=False))
    assert report.images == 2 and len(report.instances) >= 4
    assert report.passed, report.to_text()
    for instance in report.instances:
        assert instance.surface_m < 5e-3 and instance.iou > 0.8, instance
        assert 0.8 < instance.depth_ratio < 1.1
    assert report.to_text().rstrip().endswith("PASS")


def test_depth_in_the_wrong_units_is_flagged(clean_split, tmp_path):
    def depth_scale_times_10(cameras):
        for camera in cameras.values():
            camera["depth_scale"] *= 10

    report = check_dataset(BOPDataset(_edited(clean_split, tmp_path, "scene_camera.json", depth_scale_times_10), "test", check_units=False))
    assert not report.passed
    for instance in report.instances:
        assert any(flag.startswith("depth units") for flag in instance.flags), instance
        assert 8 < instance.depth_ratio < 11  # the object surface lies a little before its centre


def test_a_perturbed_pose_is_flagged_and_only_that_one(clean_split, tmp_path):
    moved = []

    def move_the_first_instance(gt):
        first = gt["0"][0]
        first["cam_t_m2c"] = [x + 20.0 for x in first["cam_t_m2c"]]  # 35 mm, in BOP's mm
        moved.append(first["obj_id"])

    report = check_dataset(BOPDataset(_edited(clean_split, tmp_path, "scene_gt.json", move_the_first_instance), "test", check_units=False))
    flagged = [i for i in report.instances if i.flags]
    assert len(flagged) == 1 and flagged[0].image == "000000_000000", report.to_text()
    assert flagged[0].name == f"obj_{moved[0]:06d}"
    assert flagged[0].surface_m > 0.01 and any(f.startswith("pose") for f in flagged[0].flags)
    assert not report.frame_flags


def test_uni6d_check_command_status_and_overlays(clean_split, tmp_path, capsys):
    assert main(["check", str(clean_split), "--overlays", str(tmp_path / "overlays")]) == 0
    printed = capsys.readouterr().out
    assert "PASS" in printed and "per object" in printed
    assert len(list((tmp_path / "overlays").glob("*.png"))) == 2

    def depth_scale_times_10(cameras):
        for camera in cameras.values():
            camera["depth_scale"] *= 10

    bad = _edited(clean_split, tmp_path, "scene_camera.json", depth_scale_times_10)
    assert main(["check", str(bad), "--max-images", "1"]) == 1
    assert "depth units" in capsys.readouterr().out
    with pytest.raises(SystemExit) as refused:
        main(["check", str(tmp_path / "nowhere")])
    assert refused.value.code == 2


@pytest.mark.skipif(not (DATA / "ycbv").is_dir(), reason=f"reference data {DATA / 'ycbv'} is absent")
def test_the_real_ycbv_frames_pass():
    models = load_ycbv_models(DATA / "ycbv" / "models", meshes=True, num_points=64)
    report = check_dataset(YCBVideoDataset(DATA / "ycbv" / "real_frames", image_set=None, models=models, check_units=False))
    assert report.passed and len(report.instances) == 7, report.to_text()
    surfaces = sorted(i.surface_m for i in report.instances)
    assert surfaces[len(surfaces) // 2] < 2e-3  # the median instance: a real sensor's millimetres
    assert all(i.iou > 0.9 for i in report.instances)
