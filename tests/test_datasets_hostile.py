"""Hostile dataset files: errors name the file and the image, bad frames can be skipped and
counted, and no path read from a file leads outside the dataset folder."""

import json
import shutil
import warnings

import cv2
import numpy as np
import pytest
import torch
import trimesh

from test_datasets_bop import write_bop_folder
from uni6d_tv.datasets import BOPDataset, YCBVideoDataset, load_bop_models
from uni6d_tv.engine import SeededDataset, collate_fn


@pytest.fixture(scope="module")
def clean_bop(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    write_bop_folder(root)
    return root


@pytest.fixture
def bop(clean_bop, tmp_path):
    root = tmp_path / "bop"
    shutil.copytree(clean_bop, root)
    return root


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


SCENE = ("train", "000003")


def _scene(root):
    return root.joinpath(*SCENE)


def test_a_matrix_that_is_no_rotation_is_refused_naming_file_and_image(bop):
    gt = _scene(bop) / "scene_gt.json"
    _edit_json(gt, lambda d: d["1"][0].update(cam_R_m2c=(2.0 * np.eye(3)).reshape(-1).tolist()))
    with pytest.raises(ValueError, match=r"scene_gt\.json image 1 instance 0.*'cam_R_m2c' must be a rotation"):
        BOPDataset(bop, "train")
    _edit_json(gt, lambda d: d["1"][0].update(cam_R_m2c=np.diag([1.0, 1.0, -1.0]).reshape(-1).tolist()))
    with pytest.raises(ValueError, match="determinant"):  # a reflection is orthonormal, but no rotation
        BOPDataset(bop, "train")


@pytest.mark.parametrize(
    "cam_K, message",
    [([0.0] * 9, "positive focal lengths"), (np.array([[100, 0, 47.5], [0, 100, 35.5], [0, 0, 1]]).T, "last row")],
    ids=["all-zero", "transposed"],
)
def test_a_wrong_cam_k_is_named_with_its_file_and_image(bop, cam_K, message):
    _edit_json(_scene(bop) / "scene_camera.json", lambda d: d["1"].update(cam_K=np.asarray(cam_K).reshape(-1).tolist()))
    with pytest.raises(ValueError, match=rf"scene_camera\.json image 1: 'cam_K' .*{message}"):
        BOPDataset(bop, "train")


def test_a_zero_or_wrongly_scaled_diameter_is_named(bop):
    info = bop / "models" / "models_info.json"
    original = info.read_text()
    _edit_json(info, lambda d: d["2"].update(diameter=0))
    with pytest.raises(ValueError, match=r"object 2 in .*models_info\.json: 'diameter' must be a positive"):
        BOPDataset(bop, "train")
    info.write_text(original)
    mesh_path = bop / "models" / "obj_000005.ply"
    mesh = trimesh.load(mesh_path)
    mesh.apply_scale(0.001)  # a mesh in metres where BOP wants millimetres
    mesh.export(mesh_path)
    with pytest.raises(ValueError, match=r"object 5: .*obj_000005\.ply spans 0\.07 mm .*another unit"):
        load_bop_models(bop / "models")


def _zero_depth(root, im_id=0):
    path = _scene(root) / "depth" / f"{im_id:06d}.png"
    assert cv2.imwrite(str(path), np.zeros(cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape, np.uint16))


def test_an_all_zero_depth_image_is_named_and_can_be_skipped_and_counted(bop):
    _zero_depth(bop)
    strict = BOPDataset(bop, "train")
    with pytest.raises(ValueError, match=r"depth/000000\.png \(scene 3 image 0\) has no depth: every pixel is 0"):
        strict[0]
    lenient = BOPDataset(bop, "train", skip_bad_frames=True)
    with pytest.warns(UserWarning, match=r"skipping bad frame 0 \(scene 3 image 0 .*every pixel is 0"):
        assert lenient[0] is None
    assert lenient[1] is not None and lenient.skipped_frames == [0]

    # counted across DataLoader worker processes; evaluation leaves the frame out ...
    fresh = BOPDataset(bop, "train", skip_bad_frames=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loader = torch.utils.data.DataLoader(fresh, batch_size=2, num_workers=1, collate_fn=collate_fn)
        (frames, targets), = list(loader)
    assert len(frames) == 1 and targets[0]["image_id"] == 1 and fresh.skipped_frames == [0]
    # ... and training takes the next good frame instead, so batches keep their size
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        frame, target = SeededDataset(fresh, seed=0)[0]
    assert target["image_id"] == 1


def test_images_without_ground_truth_are_reported(bop):
    _edit_json(_scene(bop) / "scene_camera.json", lambda d: d.update({"7": d["0"]}))
    with pytest.warns(UserWarning, match=r"1 images of .*scene_camera\.json have no entry in .*scene_gt\.json .*\[7\]"):
        dataset = BOPDataset(bop, "train")
    assert dataset.image_keys == [(3, 0), (3, 1)]
    (bop / "targets.json").write_text(json.dumps([{"scene_id": 3, "im_id": 0}, {"scene_id": 3, "im_id": 9}]))
    with pytest.warns(UserWarning, match=r"1 \(scene_id, im_id\) pairs of .*targets\.json have no scene_gt\.json entry"):
        assert BOPDataset(bop, "train", targets_file=bop / "targets.json").image_keys == [(3, 0)]


def test_skip_bad_frames_in_train_and_eval_reports_the_count(bop, tmp_path, capsys):
    from test_cli_engine import _train_args

    from uni6d_tv.cli import main

    _zero_depth(bop)
    train = _train_args(bop, tmp_path / "run", "--split", "train", "--epochs", "1", "--max-iters", "1")
    with pytest.raises(SystemExit):  # strict by default
        main(train)
    assert "every pixel is 0" in capsys.readouterr().err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert main([*train, "--skip-bad-frames"]) == 0
        assert "skipped 1 bad training frames" in capsys.readouterr().out
        assert main(["eval", "--data", str(bop), "--split", "train", "--checkpoint", str(tmp_path / "run" / "last.pt"),
                     "--out", str(tmp_path / "eval"), "--device", "cpu", "--no-progress", "--skip-bad-frames"]) == 0
    assert "skipped 1 bad frames" in capsys.readouterr().out
    assert json.loads((tmp_path / "eval" / "summary.json").read_text())["split"] == "train"


# --- paths outside the dataset folder --------------------------------------------------------


@pytest.mark.parametrize("line", ["/etc/passwd", "../../outside/000001", "0000/../../x"])
def test_ycbv_image_set_lines_outside_the_root_are_refused(tmp_path, line):
    (tmp_path / "image_sets").mkdir()
    (tmp_path / "image_sets" / "train.txt").write_text(f"0000/000001\n{line}\n")
    with pytest.raises(ValueError, match=rf"train\.txt line 2: frame '{line}' leads outside the dataset folder"):
        YCBVideoDataset(tmp_path, "train")


@pytest.mark.parametrize("name", ["../../etc", "/abs/name", "sub/name"])
def test_ycbv_class_names_that_are_paths_are_refused(tmp_path, name):
    (tmp_path / "image_sets").mkdir()
    (tmp_path / "image_sets" / "classes.txt").write_text(f"002_master_chef_can\n{name}\n")
    (tmp_path / "image_sets" / "train.txt").write_text("0000/000001\n")
    with pytest.raises(ValueError, match=r"classes\.txt line 2: .*class name"):
        YCBVideoDataset(tmp_path, "train")


@pytest.mark.parametrize(
    "obj_line, mtl_line, message",
    [
        ("mtllib ../../secret.mtl", None, r"box\.obj line 1: material library '../../secret.mtl'"),
        ("mtllib /etc/box.mtl", None, r"box\.obj line 1: material library '/etc/box.mtl'"),
        ("mtllib box.mtl", "map_Kd -s 1 1 1 ../../../etc/texture.png", r"box\.mtl line 2: texture map"),
    ],
)
def test_synth_obj_paths_outside_the_models_folder_are_refused(tmp_path, obj_line, mtl_line, message):
    from uni6d_tv.synth.objects import load_models_dir

    models = tmp_path / "models"
    models.mkdir()
    text = trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(file_type="obj")
    (models / "box.obj").write_text(obj_line + "\n" + text)
    if mtl_line is not None:
        (models / "box.mtl").write_text(f"newmtl m\n{mtl_line}\n")
    with pytest.raises(ValueError, match=message + ".*leads outside the dataset folder"):
        load_models_dir(models)
