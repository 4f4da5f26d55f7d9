"""The BOP 2019 score on hand-computed cases, and ``uni6d score`` on a synthetic BOP folder."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from uni6d_tv.cli import main
from uni6d_tv.datasets import ObjectModel, load_bop_models
from uni6d_tv.metrics import (
    BopImage,
    BopResult,
    BopScorer,
    add_error,
    mspd_error,
    mssd_error,
    read_bop_target_counts,
    rotation_error,
    symmetry_transforms,
    vsd_error,
    write_bop_results,
)
from uni6d_tv.renderer import RaycastRenderer
from uni6d_tv.synth import SceneConfig, generate_dataset, procedural_objects

LMO_MODELS_EVAL = Path(__file__).resolve().parents[2] / "shared" / "data" / "lmo" / "models_eval"
K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
F64 = torch.float64
IDENTITY = (torch.eye(3, dtype=F64)[None], torch.zeros(1, 3, dtype=F64))
Z_AXIS = (((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),)


def rotation_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def pose(t=(0.0, 0.0, 0.5)):
    return torch.eye(3, dtype=F64)[None], torch.tensor([t], dtype=F64)


CYLINDER = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64)
BOX = trimesh.creation.box(extents=(0.08, 0.06, 0.04))


def test_symmetry_transforms_discretise_continuous_symmetries_as_bop_prescribes():
    half_turn_x = np.diag([1.0, -1.0, -1.0, 1.0])[None]
    R, t = symmetry_transforms(half_turn_x, Z_AXIS)
    # ceil(pi / 0.01) = 315 steps, for the identity and for the half-turn
    assert R.shape == (630, 3, 3) and t.shape == (630, 3)
    assert torch.equal(R[0], torch.eye(3, dtype=F64)) and torch.equal(t[0], torch.zeros(3, dtype=F64))
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=F64).expand(630, 3, 3), atol=1e-12)
    assert torch.allclose(R[1], rotation_z(2 * math.pi / 315), atol=1e-12)
    assert torch.allclose(R[315], torch.from_numpy(half_turn_x[0, :3, :3]), atol=1e-12)
    # an axis through an offset: x -> R (x - o) + o keeps the offset point fixed
    offset = (0.01, 0.02, 0.0)
    R, t = symmetry_transforms([], (((0.0, 0.0, 2.0), offset),))
    fixed = R @ torch.tensor(offset, dtype=F64) + t
    assert torch.allclose(fixed, torch.tensor(offset, dtype=F64).expand(315, 3), atol=1e-12)
    R, t = symmetry_transforms()
    assert R.shape == (1, 3, 3)


def test_rotation_about_the_symmetry_axis_has_zero_mssd_and_mspd_but_a_large_add():
    points = torch.from_numpy(CYLINDER.vertices)
    symmetries = symmetry_transforms([], Z_AXIS)
    R_gt, t_gt = pose()
    R_pred = R_gt @ rotation_z(2 * math.pi * 79 / 315)  # 90.3 degrees, one of the discretised steps
    assert mssd_error(R_pred, t_gt, R_gt, t_gt, points, *symmetries).item() == pytest.approx(0.0, abs=1e-12)
    assert mspd_error(R_pred, t_gt, R_gt, t_gt, torch.from_numpy(K), points, *symmetries).item() == pytest.approx(0.0, abs=1e-9)
    assert add_error(R_pred, t_gt, R_gt, t_gt, points).item() > 0.035  # most points move by ~1.4 r
    # without the symmetry MSSD is the largest point displacement, the rim's chord 2 r sin(45.1 deg)
    unaware = mssd_error(R_pred, t_gt, R_gt, t_gt, points, *IDENTITY).item()
    assert unaware == pytest.approx(2 * 0.03 * math.sin(math.pi * 79 / 315), rel=1e-9)


@pytest.mark.skipif(not LMO_MODELS_EVAL.is_dir(), reason=f"reference data {LMO_MODELS_EVAL} is not present")
def test_the_eggbox_half_turn_from_models_info_has_zero_mssd():
    eggbox = load_bop_models(LMO_MODELS_EVAL, obj_ids=[10], num_points=16)[10]
    assert eggbox.symmetries_discrete.shape == (1, 4, 4)
    sym_R, sym_t = symmetry_transforms(eggbox.symmetries_discrete, eggbox.symmetries_continuous)
    R_gt, t_gt = pose((0.0, 0.0, 0.8))
    R_pred, t_pred = R_gt @ sym_R[1:], R_gt @ sym_t[1] + t_gt
    points = eggbox.eval_points.to(F64)
    assert mssd_error(R_pred, t_pred, R_gt, t_gt, points, sym_R, sym_t).item() < 1e-6
    assert add_error(R_pred, t_pred, R_gt, t_gt, points).item() > 0.3 * eggbox.diameter


def test_a_pure_translation_has_mssd_equal_to_its_length():
    points = torch.from_numpy(BOX.vertices)
    R, t = pose()
    shift = torch.tensor([[0.003, -0.004, 0.012]], dtype=F64)  # 13 mm
    assert mssd_error(R, t + shift, R, t, points, *IDENTITY).item() == pytest.approx(0.013, rel=1e-12)
    # along a symmetry axis no symmetry can do better: ||(I - S) x||^2 + d^2 >= d^2
    along_axis = torch.tensor([[0.0, 0.0, 0.007]], dtype=F64)
    cylinder = torch.from_numpy(CYLINDER.vertices)
    error = mssd_error(R, t + along_axis, R, t, cylinder, *symmetry_transforms([], Z_AXIS)).item()
    assert error == pytest.approx(0.007, rel=1e-12)


def test_mspd_of_a_shift_parallel_to_the_image_is_the_pixel_shift():
    plane = torch.tensor([[x, y, 0.0] for x in (-0.05, 0.0, 0.05) for y in (-0.04, 0.04)], dtype=F64)
    R, t = pose()
    shifted = t + torch.tensor([[0.01, 0.0, 0.0]], dtype=F64)
    # every point at depth 0.5 m moves by fx * 0.01 / 0.5 = 12 px
    assert mspd_error(R, shifted, R, t, torch.from_numpy(K), plane, *IDENTITY).item() == pytest.approx(12.0, rel=1e-12)


def _depth_of(mesh, R, t, width=640, height=480):
    return RaycastRenderer({1: mesh}).render([1], R[None], t[None], K, width, height).depth.astype(np.float64)


def test_vsd_of_the_true_pose_is_zero_and_of_a_pose_behind_the_object_is_one():
    R, t = np.eye(3), np.array([0.02, 0.01, 0.6])
    depth = _depth_of(BOX, R, t)
    diameter = float(np.linalg.norm(BOX.extents))
    assert np.array_equal(vsd_error(R, t, R, t, depth, K, BOX, diameter), np.zeros(10))
    # 30 cm further along the same ray: hidden by the object, and far from its surface
    assert np.array_equal(vsd_error(R, 1.5 * t, R, t, depth, K, BOX, diameter), np.ones(10))
    # nothing in view at all (behind the camera): 1 by definition
    assert np.array_equal(vsd_error(R, -t, R, t, depth, K, BOX, diameter), np.ones(10))
    # 1 cm closer: the visible surfaces differ by ~1 cm, below tau = 0.2 d (2.2 cm), above 0.05 d (5 mm)
    closer = vsd_error(R, t - np.array([0.0, 0.0, 0.01]), R, t, depth, K, BOX, diameter)
    assert closer[0] > 0.9 and closer[3] < 0.2 and np.all(np.diff(closer) <= 0)


def _model(obj_id, mesh, **symmetries):
    model = ObjectModel.from_mesh(obj_id, mesh, num_points=16)
    return replace(model, **symmetries)


def _image(models, poses, visib, targets=None, size=(320, 240)):
    obj_ids = [obj_id for obj_id, _, _ in poses]
    R = np.stack([r for _, r, _ in poses])
    t = np.stack([tt for _, _, tt in poses])
    renderer = RaycastRenderer({i: models[i].mesh for i in set(obj_ids)})
    Ks = K.copy()
    Ks[:2] /= 2  # 320x240
    depth = renderer.render(obj_ids, R, t, Ks, *size).depth
    return BopImage(0, 1, Ks, size[0], size[1], np.array(obj_ids), R, t, np.array(visib, dtype=np.float64), depth, 0.001, targets)


def _estimates(image, score=1.0, shift=(0.0, 0.0, 0.0)):
    return [
        BopResult(image.scene_id, image.im_id, int(o), score, R, t + np.array(shift))
        for o, R, t in zip(image.obj_ids, image.rotations, image.translations)
    ]


@pytest.fixture(scope="module")
def two_objects():
    models = {1: _model(1, BOX), 2: _model(2, CYLINDER, symmetries_continuous=Z_AXIS)}
    poses = [(1, np.eye(3), np.array([-0.06, 0.0, 0.6])), (2, np.eye(3), np.array([0.07, 0.01, 0.7]))]
    return models, _image(models, poses, visib=[1.0, 1.0])


def test_ar_of_perfect_estimates_is_one_and_of_none_is_zero(two_objects):
    models, image = two_objects
    scorer = BopScorer(models)
    perfect = scorer.score([image], _estimates(image))
    assert perfect.overall.ar == 1.0 and perfect.overall.targets == 2
    assert [row.ar for row in perfect.per_object] == [1.0, 1.0]
    assert all(value == 1.0 for values in perfect.recalls.values() for value in values)
    assert len(perfect.recalls["vsd"]) == 100 and len(perfect.recalls["mssd"]) == 10
    none = scorer.score([image], [])
    assert none.overall.ar == 0.0 and none.overall.ar_vsd == 0.0 and none.summary()["bop_ar"] == 0.0
    assert "AR_MSSD" in perfect.to_text() and "| all (pooled) | 2 | 100.00 |" in perfect.to_markdown()


def test_recall_counts_each_threshold_the_estimate_passes(two_objects):
    models, image = two_objects
    scores = BopScorer(models, errors=["mssd"]).score([image], _estimates(image, shift=(0.0, 0.0, 0.012)))
    # 12 mm over the diameters (10.8 cm box, 11.7 cm cylinder): above 0.05 and 0.10 d, below 0.15 d
    assert scores.recalls["mssd"] == (0.0, 0.0) + (1.0,) * 8
    assert scores.overall.ar_mssd == pytest.approx(0.8) and math.isnan(scores.overall.ar)


def test_only_the_best_scoring_estimates_are_matched_and_faint_instances_do_not_count(two_objects):
    models, image = two_objects
    good = _estimates(image, score=0.4)
    bad = _estimates(image, score=0.9, shift=(0.0, 0.08, 0.0))
    scorer = BopScorer(models, errors=["mssd", "mspd"])
    # one instance each: only the best-scoring estimate is evaluated, and it is 8 cm (> 0.5 d) off
    assert scorer.score([image], bad + good).overall.ar_mssd == pytest.approx(0.0)
    assert scorer.score([image], good + bad[:1]).per_object[1].ar_mssd == 1.0
    # the box 5 % visible is no target, and its estimates are ignored
    faint = replace(image, visib_fract=np.array([0.05, 1.0]))
    scores = scorer.score([faint], bad[:1] + good[1:])
    assert scores.overall.targets == 1 and [row.obj_id for row in scores.per_object] == [2]
    assert scores.overall.ar_mssd == 1.0
    # a test-target list naming the cylinder only
    listed = scorer.score([replace(image, targets={2: 1})], good)
    assert listed.overall.targets == 1 and listed.overall.ar_mspd == 1.0


def test_read_bop_target_counts(tmp_path):
    path = tmp_path / "test_targets_bop19.json"
    path.write_text(json.dumps([{"scene_id": 1, "im_id": 3, "obj_id": 5, "inst_count": 2}, {"scene_id": 1, "im_id": 3, "obj_id": 6, "inst_count": 1}]))
    assert read_bop_target_counts(path) == {(1, 3): {5: 2, 6: 1}}
    path.write_text(json.dumps([{"scene_id": 1, "im_id": 3}]))
    with pytest.raises(ValueError, match="inst_count"):
        read_bop_target_counts(path)


def test_rotation_error_in_degrees():
    R = torch.eye(3, dtype=F64)[None]
    assert rotation_error(R, R).item() == pytest.approx(0.0, abs=1e-6)
    assert rotation_error(rotation_z(math.radians(30))[None], R).item() == pytest.approx(30.0, rel=1e-9)
    assert rotation_error(rotation_z(math.pi)[None], R).item() == pytest.approx(180.0, rel=1e-9)
    with pytest.raises(ValueError, match=r"\[N, 3, 3\]"):
        rotation_error(R[0], R[0])


def test_bad_scorer_input_is_refused(two_objects):
    models, image = two_objects
    with pytest.raises(ValueError, match="subset of"):
        BopScorer(models, errors=["add"])
    with pytest.raises(ValueError, match="no mesh"):
        BopScorer({1: replace(models[1], mesh=None)})
    with pytest.raises(ValueError, match="workers"):
        BopScorer(models, errors=["mssd"]).score([image], [], workers=0)
    with pytest.raises(ValueError, match="nothing to score"):
        BopScorer(models, errors=["mssd"]).score([replace(image, visib_fract=np.zeros(2))], [])


@pytest.fixture(scope="module")
def synth_test_split(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop") / "synth"
    generate_dataset(root, num_images=2, size=(96, 72), objects=procedural_objects()[:3], split="test", workers=1,
                     progress=False, scene_config=SceneConfig(objects_per_image=(2, 3)))  # fmt: skip
    return root


def test_uni6d_score_scores_a_results_csv_of_a_synthetic_bop_folder(synth_test_split, tmp_path, capsys):
    from uni6d_tv.metrics import open_bop_split

    images, models, models_name = open_bop_split(synth_test_split, "test")
    assert models_name == "models" and len(images) == 2
    truth = [
        BopResult(im.scene_id, im.im_id, int(o), 1.0, R, t) for im in images for o, R, t in zip(im.obj_ids, im.rotations, im.translations)
    ]
    perfect = write_bop_results(tmp_path / "gt_synth-test.csv", truth)
    assert main(["score", "--data", str(synth_test_split), "--results", str(perfect), "--out", str(tmp_path / "out")]) == 0
    printed = capsys.readouterr().out
    assert "errors on models/" in printed and "AR_VSD" in printed
    assert printed.split("all (pooled)")[1].split()[1:5] == ["100.00"] * 4
    summary = json.loads((tmp_path / "out" / "bop_scores.json").read_text())
    assert summary["bop_ar"] == 1.0 and summary["models"] == "models"
    assert (tmp_path / "out" / "bop_scores.csv").read_text().startswith("name,obj_id,targets,ar_vsd")

    # a second method: every estimate 2 cm off along x scores lower
    shifted = [replace(r, t=r.t + torch.tensor([0.02, 0.0, 0.0], dtype=F64)) for r in truth]
    other = write_bop_results(tmp_path / "other_synth-test.csv", shifted)
    assert main(["score", "--data", str(synth_test_split), "--results", str(other), "--errors", "mssd,mspd"]) == 0
    pooled = capsys.readouterr().out.split("all (pooled)")[1].split()
    assert pooled[1] == "-" and 0.0 < float(pooled[2]) < 100.0 and pooled[4] == "-"


def test_written_targets_give_the_scores_of_no_target_list(two_objects, tmp_path):
    from uni6d_tv.metrics import read_bop_target_counts, write_bop_target_counts

    models, _ = two_objects
    poses = [(1, np.eye(3), np.array([-0.06, 0.0, 0.6])), (1, np.eye(3), np.array([0.0, 0.05, 0.8])),
             (2, np.eye(3), np.array([0.07, 0.01, 0.7]))]  # fmt: skip
    image = _image(models, poses, visib=[0.9, 0.05, 0.5])
    path = write_bop_target_counts(tmp_path / "test_targets_bop19.json", [image])
    counts = read_bop_target_counts(path)
    assert counts == {(image.scene_id, image.im_id): {1: 1, 2: 1}}  # the 5 % visible instance is no target
    estimates = _estimates(image, shift=(0.004, 0.0, 0.0))
    scorer = BopScorer(models, errors=["mssd", "mspd"])
    with_list = scorer.score([replace(image, targets=counts[(image.scene_id, image.im_id)])], estimates)
    assert with_list.overall == scorer.score([image], estimates).overall


def test_uni6d_score_takes_the_targets_beside_the_results_and_warns_of_images_without_estimates(
    synth_test_split, tmp_path, capsys
):
    """Without the targets beside the results every image of the split is scored, so the demo's
    training images would count as misses unwarned (issue 24)."""
    from uni6d_tv.metrics import open_bop_split, write_bop_target_counts

    images, _, _ = open_bop_split(synth_test_split, "test")
    first = images[0]
    truth = [BopResult(first.scene_id, first.im_id, int(o), 1.0, R, t)
             for o, R, t in zip(first.obj_ids, first.rotations, first.translations)]  # fmt: skip
    results = write_bop_results(tmp_path / "gt_synth-test.csv", truth)
    arguments = ["score", "--data", str(synth_test_split), "--results", str(results), "--errors", "mssd,mspd"]
    assert main(arguments) == 0
    printed = capsys.readouterr().out
    assert "warning: 1 of the 2 images scored have no estimate" in printed
    assert float(printed.split("all (pooled)")[1].split()[3]) < 100.0

    write_bop_target_counts(tmp_path / "test_targets_bop19.json", [first])
    assert main(arguments) == 0
    printed = capsys.readouterr().out
    assert "warning" not in printed and "(beside --results)" in printed
    assert printed.split("all (pooled)")[1].split()[2:4] == ["100.00", "100.00"]


def test_uni6d_score_refuses_a_missing_results_file(synth_test_split, tmp_path, capsys):
    with pytest.raises(SystemExit) as excinfo:
        main(["score", "--data", str(synth_test_split), "--results", str(tmp_path / "none.csv")])
    assert excinfo.value.code == 2 and "none.csv does not exist" in capsys.readouterr().err


def test_bop_coco_results_hold_boxes_and_run_length_masks(tmp_path):
    from pycocotools import mask as mask_utils

    from uni6d_tv.metrics import bop_coco_results_from_prediction, write_bop_coco_results

    masks = torch.zeros(2, 1, 6, 8)
    masks[0, 0, 1:3, 2:5] = 0.9
    masks[1, 0, 4:, :] = 0.4  # below the 0.5 threshold: an empty mask
    prediction = {
        "boxes": torch.tensor([[2.0, 1.0, 5.0, 3.0], [0.0, 4.0, 8.0, 6.0]]),
        "labels": torch.tensor([1, 2]),
        "scores": torch.tensor([0.75, 0.5]),
        "masks": masks,
    }
    results = bop_coco_results_from_prediction(prediction, scene_id=3, im_id=7, time=0.25, obj_ids={1: 11, 2: 12})
    assert [(r["scene_id"], r["image_id"], r["category_id"], r["time"]) for r in results] == [(3, 7, 11, 0.25), (3, 7, 12, 0.25)]
    assert results[0]["bbox"] == [2.0, 1.0, 3.0, 2.0] and results[0]["score"] == 0.75
    path = write_bop_coco_results(tmp_path / "uni6d_synth-test.json", results)
    loaded = json.loads(path.read_text())
    decoded = mask_utils.decode({**loaded[0]["segmentation"], "counts": loaded[0]["segmentation"]["counts"].encode()})
    assert np.array_equal(decoded.astype(bool), masks[0, 0].numpy() >= 0.5)
    assert mask_utils.area(loaded[1]["segmentation"]) == 0
    with pytest.raises(ValueError, match="no BOP object id"):
        bop_coco_results_from_prediction(prediction, scene_id=3, im_id=7, obj_ids={1: 11})


def test_worker_processes_give_the_same_scores(two_objects):
    models, image = two_objects
    images = [image, replace(image, im_id=2)]
    estimates = _estimates(images[0], shift=(0.004, 0.0, 0.01)) + _estimates(images[1], shift=(0.0, 0.02, 0.0))
    scorer = BopScorer(models)
    assert scorer.score(images, estimates, workers=2) == scorer.score(images, estimates)


@pytest.mark.parametrize(
    "extra, message",
    [(["--metrics", "ycbv,coco"], "--metrics takes a comma-separated list"),
     (["--metrics", "bop", "--dataset-format", "ycbv"], "--metrics bop needs a BOP dataset")],
)  # fmt: skip
def test_uni6d_eval_refuses_unknown_metric_sets_before_loading_anything(synth_test_split, tmp_path, capsys, extra, message):
    argv = ["eval", "--data", str(synth_test_split), "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o")]
    with pytest.raises(SystemExit) as excinfo:
        main(argv + extra)
    assert excinfo.value.code == 2 and message in capsys.readouterr().err


def test_models_eval_and_the_test_targets_are_used_when_the_dataset_has_them(synth_test_split, tmp_path):
    import argparse
    import shutil

    from uni6d_tv.datasets import BOPDataset
    from uni6d_tv.cli.eval import _evaluation_models
    from uni6d_tv.metrics import open_bop_split

    root = tmp_path / "with_eval"
    shutil.copytree(synth_test_split, root)
    shutil.copytree(root / "models", root / "models_eval")
    images, _, _ = open_bop_split(root, "test")
    first = images[0]
    targets = [{"scene_id": first.scene_id, "im_id": first.im_id, "obj_id": int(first.obj_ids[0]), "inst_count": 1}]
    (root / "test_targets_bop19.json").write_text(json.dumps(targets))
    images, models, models_name = open_bop_split(root, "test")
    assert models_name == "models_eval" and len(images) == 1 and images[0].targets == {int(first.obj_ids[0]): 1}
    assert open_bop_split(root, "test", targets_file=None, models_dir="models")[2] == "models"
    args = argparse.Namespace(dataset_format="bop", eval_models="auto", data=str(root), models_dir="models")
    eval_models, name = _evaluation_models(args, BOPDataset(root, "test"))
    assert name == "models_eval" and sorted(eval_models) == sorted(models)
