"""BOP files that would score or load silently wrong are refused (issue 23 item 7): symmetries
that are no symmetries, results rotations that are no rotations, ids that are not integers,
two folders of one scene."""

import json
import math
import shutil
from pathlib import Path

import pytest
import torch

from uni6d_tv.cli import main
from uni6d_tv.datasets import BOPDataset
from uni6d_tv.datasets.files import int_keyed
from uni6d_tv.datasets.object_models import load_bop_models
from uni6d_tv.metrics import BopResult, read_bop_results
from uni6d_tv.metrics.bop import read_bop_target_counts

LMO = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lmo" / "models"


@pytest.fixture(scope="module")
def bop_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop") / "data"
    argv = ["synth", "--out", str(root), "--num-images", "1", "--size", "48x36", "--workers", "1", "--obj-ids", "2",
            "--objects-per-image", "1", "1", "--split", "test", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    return root


def _copy(bop_root, tmp_path):
    return Path(shutil.copytree(bop_root, tmp_path / "data"))


@pytest.fixture
def eggbox(tmp_path):
    """LM-O's eggbox (object 10, one discrete symmetry) alone in a models folder; its info entry."""
    if not LMO.is_dir():
        pytest.skip(f"the LM-O reference models are absent ({LMO})")
    folder = tmp_path / "models"
    folder.mkdir()
    shutil.copy(LMO / "obj_000010.ply", folder)
    info = json.loads((LMO / "models_info.json").read_text())["10"]
    assert len(load_bop_models(_write_info(folder, info), num_points=16)[10].symmetries_discrete) == 1
    return folder, info


def _write_info(folder, info):
    # "OVERFLOW" stands for 1e400, which Python's JSON parser reads as inf (no NaN or Infinity needed)
    (folder / "models_info.json").write_text(json.dumps({"10": info}).replace('"OVERFLOW"', "1e400"))
    return folder


def _with_symmetry(info, index, value):
    matrix = list(info["symmetries_discrete"][0])
    matrix[index] = value
    return {**info, "symmetries_discrete": [matrix]}


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda info: _with_symmetry(info, 0, "OVERFLOW"), "not finite"),
        # a 50 mm shift along x: poses 50 mm off would match through it
        (lambda info: _with_symmetry(info, 3, info["symmetries_discrete"][0][3] + 50.0), "moves the model's surface"),
        # a reflection and a scaled matrix are no rotations
        (lambda info: {**info, "symmetries_discrete": [[1, 0, 0, 0, 0, 1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1]]}, "a rotation"),
        (lambda info: {**info, "symmetries_discrete": [[2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 2, 0, 0, 0, 0, 1]]}, "a rotation"),
        (lambda info: _with_symmetry(info, 12, 5.0), "last row must be 0 0 0 1"),
        (lambda info: {**info, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [60.0, 0, 0]}]}, "axis passes"),
        (lambda info: {**info, "symmetries_continuous": [{"axis": [0, "OVERFLOW", 1], "offset": [0, 0, 0]}]}, "finite axis"),
    ],
)
def test_models_info_symmetries_that_are_no_symmetries_are_refused(eggbox, change, message):
    """A NaN written as NaN is refused by the JSON reader already (see test_cli_hostile_inputs)."""
    folder, info = eggbox
    with pytest.raises(ValueError, match=message) as excinfo:
        load_bop_models(_write_info(folder, change(info)), num_points=16)
    assert "object 10" in str(excinfo.value) and "models_info.json" in str(excinfo.value)


def test_a_nan_in_models_info_is_refused(eggbox):
    folder, info = eggbox
    (folder / "models_info.json").write_text(json.dumps({"10": _with_symmetry(info, 0, math.nan)}))
    with pytest.raises(ValueError, match=r"models_info\.json .*: NaN is not a JSON number"):
        load_bop_models(folder, num_points=16)


def test_a_results_rotation_that_is_no_rotation_is_refused(tmp_path):
    for R in (2.0 * torch.eye(3), torch.diag(torch.tensor([1.0, 1.0, -1.0])), torch.zeros(3, 3)):
        with pytest.raises(ValueError, match="R must be a rotation"):
            BopResult(0, 0, 1, 1.0, R, torch.zeros(3))
    path = tmp_path / "uni6d_lmo-test.csv"
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n0,0,1,0.9,1 0 0 0 1 0 0 0 -1,0 0 500,-1\n")
    with pytest.raises(ValueError, match="line 2 is malformed .*R must be a rotation"):
        read_bop_results(path)
    BopResult(0, 0, 1, 1.0, torch.eye(3), torch.zeros(3))  # a rotation still passes


@pytest.mark.parametrize("obj_id", [2.5, True, "2"])
def test_a_ground_truth_obj_id_that_is_no_integer_is_refused(bop_root, tmp_path, obj_id):
    root = _copy(bop_root, tmp_path)
    path = root / "test" / "000000" / "scene_gt.json"
    gt = json.loads(path.read_text())
    gt["0"][0]["obj_id"] = obj_id
    path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match=r"scene_gt.json image 0 instance 0: obj_id must be an integer"):
        BOPDataset(root, "test")


def test_target_ids_that_are_no_integers_are_refused(tmp_path):
    path = tmp_path / "test_targets_bop19.json"
    for bad in ({"obj_id": 3.5}, {"obj_id": True}, {"inst_count": 1.5}, {"scene_id": "0"}):
        entry = {"scene_id": 0, "im_id": 0, "obj_id": 3, "inst_count": 1, **bad}
        path.write_text(json.dumps([entry]))
        with pytest.raises(ValueError, match="needs integer scene_id, im_id, obj_id and inst_count"):
            read_bop_target_counts(path)
    path.write_text(json.dumps([{"scene_id": 0, "im_id": 0, "obj_id": 3.0, "inst_count": 1}]))
    assert read_bop_target_counts(path) == {(0, 0): {3: 1}}  # an integral float is that integer


def test_two_folders_or_keys_of_one_scene_or_image_are_refused(bop_root, tmp_path):
    root = _copy(bop_root, tmp_path)
    shutil.copytree(root / "test" / "000000", root / "test" / "0")
    with pytest.raises(ValueError, match="the folders 0 and 000000 are both scene 0"):
        BOPDataset(root, "test")
    with pytest.raises(ValueError, match="the keys '0' and '000' are both image id 0"):
        int_keyed({"0": [], "000": []}, "scene_gt.json", "image id")


def test_the_dataset_loader_checks_each_images_header_size(bop_root, tmp_path):
    from test_cli_hostile_inputs import _png_header

    root = _copy(bop_root, tmp_path)
    _png_header(root / "test" / "000000" / "rgb" / "000000.png", 7000, 7000)
    dataset = BOPDataset(root, "test")
    with pytest.raises(ValueError, match=r"rgb/000000\.png: its header claims 7000x7000 pixels"):
        dataset[0]


def test_symmetry_transforms_refuse_nan():
    from uni6d_tv.metrics.bop import symmetry_transforms

    matrix = torch.eye(4)[None].clone()
    matrix[0, 0, 3] = math.nan
    with pytest.raises(ValueError, match="symmetries_discrete must be finite"):
        symmetry_transforms(matrix)
