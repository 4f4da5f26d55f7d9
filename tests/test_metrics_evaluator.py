"""PoseEvaluator: matching, the per-object table against a numpy reference, misses, bad input."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist
from scipy.spatial.transform import Rotation
from test_metrics_auc import toolbox_vocap_auc

from uni6d_tv.datasets import ObjectModel, ObjectModelSet, load_ycbv_models
from uni6d_tv.metrics import PoseEvaluator, PoseReport, match_instances

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def rotations(rng, n):
    return torch.as_tensor(Rotation.random(n, random_state=rng).as_matrix())


def perturbed(rng, R, t, angle=0.05, shift=0.01):
    noise = torch.as_tensor(Rotation.from_rotvec(rng.normal(scale=angle, size=(len(R), 3))).as_matrix())
    return noise @ R, t + torch.as_tensor(rng.normal(scale=shift, size=t.shape))


def prediction(labels, scores, R, t):
    return {
        "boxes": torch.zeros(len(labels), 4),
        "labels": torch.as_tensor(labels, dtype=torch.int64),
        "scores": torch.as_tensor(scores, dtype=torch.float32),
        "rotations": R,
        "translations": t,
    }


def target(labels, R, t, **extra):
    return {"labels": torch.as_tensor(labels, dtype=torch.int64), "rotations": R, "translations": t, **extra}


# ---------------------------------------------------------------- matching
def test_highest_scoring_prediction_of_the_class_is_matched():
    gt_t = torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.0, 1.0]])
    pred_labels = torch.tensor([1, 1, 2, 3])
    pred_scores = torch.tensor([0.4, 0.9, 0.5, 0.99])
    # the 0.4 prediction sits on the ground truth; the 0.9 one is far but wins by score
    pred_t = torch.tensor([[0.0, 0.0, 1.0], [0.5, 0.5, 2.0], [0.3, 0.0, 1.0], [0.0, 0.0, 1.0]])
    matched = match_instances(pred_labels, pred_scores, pred_t, torch.tensor([1, 2]), gt_t)
    assert matched.tolist() == [1, 2]
    matched = match_instances(pred_labels, pred_scores, pred_t, torch.tensor([1, 2]), gt_t, score_threshold=0.95)
    assert matched.tolist() == [-1, -1]


def test_several_instances_of_a_class_are_matched_greedily_by_score():
    gt_labels = torch.tensor([5, 5, 5, 7])
    gt_t = torch.tensor([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    pred_labels = torch.tensor([5, 5, 7])
    pred_scores = torch.tensor([0.5, 0.8, 0.6])
    # the best prediction (0.8) is nearest GT 1; the next (0.5) is nearest GT 1 too, which is
    # taken, so it gets its nearest free one, GT 0; GT 2 is left over: a miss
    pred_t = torch.tensor([[0.45, 0.0, 1.0], [0.52, 0.0, 1.0], [0.0, 0.0, 1.0]])
    matched = match_instances(pred_labels, pred_scores, pred_t, gt_labels, gt_t)
    assert matched.tolist() == [0, 1, -1, 2]
    assert len(set(m for m in matched.tolist() if m >= 0)) == 3  # each prediction used once


# ---------------------------------------------------------------- against the numpy reference
def numpy_reference(points, symmetric, images):
    """Per-class and pooled numbers by brute force: highest-scoring prediction per (image, class)."""
    diameters = {k: pdist(p).max() for k, p in points.items()}
    rows = []
    for pred, tgt in images:
        for j, label in enumerate(tgt["labels"].tolist()):
            candidates = [i for i, lab in enumerate(pred["labels"].tolist()) if lab == label]
            if not candidates:
                rows.append((label, math.inf, math.inf, math.inf))
                continue
            i = max(candidates, key=lambda c: float(pred["scores"][c]))
            pts = points[label]
            est = pts @ pred["rotations"][i].numpy().T + pred["translations"][i].numpy()
            gt = pts @ tgt["rotations"][j].numpy().T + tgt["translations"][j].numpy()
            add = np.linalg.norm(est - gt, axis=1).mean()
            add_s = cKDTree(est).query(gt)[0].mean()
            t_err = np.linalg.norm(pred["translations"][i].numpy() - tgt["translations"][j].numpy())
            rows.append((label, add_s, add_s if label in symmetric else add, t_err))
    labels = np.array([r[0] for r in rows])
    add_s, add_or, t_err = (np.array([r[k] for r in rows]) for k in (1, 2, 3))

    def scores(mask):
        d = np.array([diameters[k] for k in labels[mask]])
        finite = np.isfinite(t_err[mask])
        return {
            "count": int(mask.sum()),
            "misses": int((~finite).sum()),
            "add_s_auc": toolbox_vocap_auc(add_s[mask]),
            "add_or_add_s_auc": toolbox_vocap_auc(add_or[mask]),
            "add_s_accuracy": np.mean(add_s[mask] < 0.02),
            "add_or_add_s_accuracy": np.mean(add_or[mask] < 0.1 * d),
            "translation_error": t_err[mask][finite].mean() if finite.any() else math.nan,
        }

    per_class = {k: scores(labels == k) for k in sorted(set(labels.tolist()))}
    return per_class, scores(np.ones(len(labels), bool))


def random_scene(rng, points, num_images=8):
    images = []
    for _ in range(num_images):
        classes = [k for k in points if rng.random() < 0.8] or [next(iter(points))]
        n = len(classes)
        R_gt = rotations(rng, n)
        t_gt = torch.as_tensor(rng.uniform([-0.2, -0.2, 0.6], [0.2, 0.2, 1.2], size=(n, 3)))
        detections = []  # (label, score, R [1, 3, 3], t [1, 3])
        for k, label in enumerate(classes):
            if rng.random() < 0.15:
                continue  # a miss
            angle, shift, score = rng.uniform(0.0, 0.4), rng.uniform(0.0, 0.04), rng.uniform(0.5, 1.0)
            detections.append((label, score, *perturbed(rng, R_gt[k : k + 1], t_gt[k : k + 1], angle, shift)))
            if rng.random() < 0.5:  # a worse, lower-scoring duplicate that must be ignored
                detections.append((label, score / 2, *perturbed(rng, R_gt[k : k + 1], t_gt[k : k + 1], 1.0, 0.1)))
        # a false positive of a class absent from the image, unscored by the protocol
        detections.append((99, 0.99, rotations(rng, 1), torch.zeros(1, 3, dtype=torch.float64)))
        labels, scores, Rs, ts = zip(*detections)
        pred = prediction(labels, scores, torch.cat(Rs), torch.cat(ts))
        images.append((pred, target(classes, R_gt, t_gt)))
    return images


def test_evaluator_matches_numpy_reference():
    rng = np.random.default_rng(0)
    points = {1: rng.normal(scale=0.04, size=(150, 3)), 2: rng.normal(scale=0.03, size=(90, 3)), 4: rng.normal(scale=0.05, size=(60, 3))}
    symmetric = {2}
    images = random_scene(rng, points)
    evaluator = PoseEvaluator(
        model_points={k: torch.as_tensor(v) for k, v in points.items()},
        symmetric_class_ids=symmetric,
        class_names={1: "one", 2: "two", 4: "four"},
        chunk_size=5000,
        dtype=torch.float64,
    )
    for pair in (images[:3], images[3:]):
        evaluator.update([p for p, _ in pair], [t for _, t in pair])
    report = evaluator.compute()
    per_class, pooled = numpy_reference(points, symmetric, images)

    assert [m.class_id for m in report.per_class] == sorted(per_class)
    assert [m.name for m in report.per_class] == ["one", "two", "four"][: len(per_class)]
    for metrics in report.per_class:
        for key, value in per_class[metrics.class_id].items():
            assert getattr(metrics, key) == pytest.approx(value, rel=1e-9, abs=1e-12), (metrics.class_id, key)
        assert metrics.symmetric == (metrics.class_id in symmetric)
    for key, value in pooled.items():
        assert getattr(report.pooled, key) == pytest.approx(value, rel=1e-9, abs=1e-12), key
    for key in ("add_s_auc", "add_or_add_s_auc", "add_s_accuracy", "add_or_add_s_accuracy", "translation_error"):
        expected = np.mean([per_class[k][key] for k in per_class])
        assert getattr(report.class_mean, key) == pytest.approx(expected, rel=1e-9)
    assert report.pooled.misses > 0  # the scene has misses, so the test covers them

    records = evaluator.instance_errors()
    assert records["labels"].shape == (pooled["count"],)
    assert torch.isinf(records["add_s"][records["matched"] < 0]).all()
    assert torch.isnan(records["scores"][records["matched"] < 0]).all()


def test_float32_evaluation_matches_float64():
    rng = np.random.default_rng(3)
    points = {1: torch.randn(200, 3, dtype=torch.float64) * 0.05, 2: torch.randn(80, 3, dtype=torch.float64) * 0.04}
    images = random_scene(rng, points, num_images=6)
    errors = []
    for dtype in (torch.float64, torch.float32):
        evaluator = PoseEvaluator(model_points=points, symmetric_class_ids=[1], dtype=dtype)
        evaluator.update([p for p, _ in images], [t for _, t in images])
        errors.append(evaluator.instance_errors())
    for key in ("add_s", "add_or_add_s", "translation_error"):
        finite = torch.isfinite(errors[0][key])
        assert torch.equal(finite, torch.isfinite(errors[1][key]))
        torch.testing.assert_close(errors[1][key][finite], errors[0][key][finite], rtol=0, atol=1e-6)


def _perfect_images(counts):
    """One image per instance, each predicted exactly, except the class's misses."""
    images = []
    for label, (num, misses) in counts.items():
        for i in range(num):
            R, t = torch.eye(3, dtype=torch.float64)[None], torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
            hit = i >= misses
            images.append((prediction([label] if hit else [], [1.0] if hit else [], R[:hit], t[:hit]), target([label], R, t)))
    return images


def test_pooled_and_class_mean_differ_on_an_unbalanced_set():
    # class 1: 9 instances, all exact; class 2: 1 instance, missed
    points = {1: torch.randn(20, 3) * 0.05, 2: torch.randn(20, 3) * 0.05}
    evaluator = PoseEvaluator(model_points=points)
    images = _perfect_images({1: (9, 0), 2: (1, 1)})
    evaluator.update([p for p, _ in images], [t for _, t in images])
    report = evaluator.compute()
    assert report.pooled.add_s_auc == pytest.approx(0.9)
    assert report.class_mean.add_s_auc == pytest.approx(0.5)
    assert [m.add_s_auc for m in report.per_class] == pytest.approx([1.0, 0.0])
    assert report.per_class[1].misses == 1 and math.isnan(report.per_class[1].translation_error)
    assert report.summary()["add_s_auc"] == pytest.approx(0.9)
    assert report.summary()["add_s_auc_class_mean"] == pytest.approx(0.5)


def test_missed_detections_lower_the_auc_and_accuracies():
    points = {3: torch.randn(30, 3) * 0.05}
    full, partial = PoseEvaluator(model_points=points), PoseEvaluator(model_points=points)
    for evaluator, misses in ((full, 0), (partial, 2)):
        images = _perfect_images({3: (8, misses)})
        evaluator.update([p for p, _ in images], [t for _, t in images])
    a, b = full.compute().pooled, partial.compute().pooled
    assert a.add_s_auc == pytest.approx(1.0) and a.add_or_add_s_accuracy == 1.0
    assert b.add_s_auc == pytest.approx(6 / 8) and b.add_s_accuracy == pytest.approx(6 / 8) and b.misses == 2


def test_tensor_model_points_names_and_diameters():
    points = torch.randn(4, 25, 3, dtype=torch.float64) * 0.05  # row 0: background, ignored
    evaluator = PoseEvaluator(
        model_points=points,
        class_names=["__background__", "a", "b", "c"],
        diameters=torch.tensor([0.0, 0.1, 0.2, 0.3]),
    )
    assert sorted(evaluator.model_points) == [1, 2, 3]
    assert evaluator.class_names == {1: "a", 2: "b", 3: "c"}
    assert evaluator.diameters == pytest.approx({1: 0.1, 2: 0.2, 3: 0.3})
    computed = PoseEvaluator(model_points={1: points[1]})
    assert computed.diameters[1] == pytest.approx(pdist(points[1].numpy()).max())


def test_from_object_models_uses_eval_points_diameters_symmetry_and_names():
    def model(obj_id, name, symmetric, scale):
        points = torch.randn(50, 3, generator=torch.Generator().manual_seed(obj_id)) * scale
        return ObjectModel(obj_id=obj_id, name=name, points=points[:10], eval_points=points, diameter=4 * scale, symmetric=symmetric)

    models = ObjectModelSet([model(5, "can", False, 0.03), model(9, "bowl", True, 0.05)])
    evaluator = PoseEvaluator.from_object_models(models, label_map={5: 1, 9: 2}, add_s_threshold=0.01)
    assert evaluator.class_names == {1: "can", 2: "bowl"}
    assert evaluator.symmetric_class_ids == {2}
    assert evaluator.diameters == pytest.approx({1: 0.12, 2: 0.2})
    assert torch.equal(evaluator.model_points[2], models[9].eval_points)
    assert evaluator.add_s_threshold == 0.01
    with pytest.raises(ValueError, match=r"label_map names object ids \[7\] without a model"):
        PoseEvaluator.from_object_models(models, label_map={7: 1})


@pytest.mark.skipif(not (SHARED_DATA / "ycbv" / "models").is_dir(), reason="../shared/data/ycbv is absent")
def test_real_ycbv_models_score_exact_poses_perfectly():
    models = load_ycbv_models(SHARED_DATA / "ycbv" / "models", meshes=False, num_points=64)
    evaluator = PoseEvaluator.from_object_models(models)
    assert evaluator.symmetric_class_ids == {13, 16, 19, 20, 21}
    assert all(p.shape == (2621, 3) for p in evaluator.model_points.values())
    rng = np.random.default_rng(4)
    labels = [1, 13, 15]
    R, t = rotations(rng, 3), torch.tensor([[0.0, 0.0, 0.8], [0.1, 0.0, 0.9], [-0.1, 0.0, 1.0]], dtype=torch.float64)
    R_off, t_off = perturbed(rng, R, t, angle=0.02, shift=0.005)
    evaluator.update([prediction(labels, [0.9] * 3, R, t), prediction(labels, [0.9] * 3, R_off, t_off)], [target(labels, R, t)] * 2)
    report = evaluator.compute()
    exact = evaluator.instance_errors()["add_s"][:3]
    assert exact.abs().max() < 1e-9
    assert report.pooled.count == 6 and 0.5 < report.pooled.add_s_auc < 1.0


def test_report_renders_as_text_markdown_csv_and_dicts(tmp_path):
    rng = np.random.default_rng(1)
    points = {1: torch.randn(40, 3) * 0.05, 2: torch.randn(40, 3) * 0.05}
    evaluator = PoseEvaluator(model_points=points, symmetric_class_ids=[2], class_names={1: "mug", 2: "bowl"})
    images = random_scene(rng, points, num_images=4)
    evaluator.update([p for p, _ in images], [t for _, t in images])
    report = evaluator.compute()
    assert isinstance(report, PoseReport)

    markdown = report.to_markdown()
    lines = markdown.strip().splitlines()
    assert lines[0].startswith("| object | count | misses | ADD-S AUC | ADD(S) AUC | ADD-S<2cm | ADD(S)<0.1d")
    assert len(lines) == 2 + len(report.per_class) + 2
    assert "bowl*" in markdown and "| all (pooled) |" in markdown
    assert f"{100 * report.pooled.add_s_auc:.2f}" in markdown

    text = str(report)
    assert "mean over classes" in text and "mug" in text

    path = report.to_csv(tmp_path / "metrics.csv")
    with open(path) as handle:
        rows = list(csv.DictReader(handle))
    assert [r["name"] for r in rows] == [m.name for m in report.rows()]
    assert float(rows[-2]["add_s_auc"]) == pytest.approx(report.pooled.add_s_auc)
    assert report.as_dicts()[0]["class_id"] == report.per_class[0].class_id
    with pytest.raises(FileNotFoundError, match="does not exist"):
        report.to_csv(tmp_path / "missing" / "metrics.csv")


def test_image_ids_and_reset():
    points = {1: torch.randn(10, 3)}
    evaluator = PoseEvaluator(model_points=points)
    images = _perfect_images({1: (2, 0)})
    evaluator.update([images[0][0]], [dict(images[0][1], image_id=torch.tensor(42))])
    evaluator.update([images[1][0]], [images[1][1]])
    assert evaluator.instance_errors()["image_id"].tolist() == [42, 1]
    evaluator.reset()
    with pytest.raises(ValueError, match="no ground-truth instances"):
        evaluator.compute()


# ---------------------------------------------------------------- bad input
@pytest.fixture
def evaluator():
    return PoseEvaluator(model_points={1: torch.randn(10, 3), 2: torch.randn(12, 3)})


def _good_pair():
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 1.0]])
    return prediction([1], [0.9], R, t), target([1], R, t)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda p, t: p.pop("scores"), r"predictions\[1\] lacks the key\(s\) \['scores'\]"),
        (lambda p, t: t.update(rotations=torch.eye(3)), r"targets\[1\] must hold labels \[N\], rotations \[N, 3, 3\]"),
        (lambda p, t: p.update(translations=torch.zeros(2, 3)), r"predictions\[1\] must hold"),
        (lambda p, t: t.update(labels=torch.tensor([7])), r"targets\[1\] has class ids \[7\] without model points"),
        (lambda p, t: t.update(translations=torch.tensor([[math.nan, 0.0, 1.0]])), "non-finite"),
        (lambda p, t: t.update(labels=torch.tensor([1.0])), "integer class ids"),
    ],
)
def test_bad_input_raises_and_records_nothing(evaluator, mutate, message):
    evaluator.update(*map(list, zip(_good_pair())))
    before = evaluator.instance_errors()
    good, bad = _good_pair(), _good_pair()
    mutate(*bad)
    with pytest.raises(ValueError, match=message):
        evaluator.update([good[0], bad[0]], [good[1], bad[1]])
    after = evaluator.instance_errors()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_mismatched_batch_lengths_raise(evaluator):
    pred, tgt = _good_pair()
    with pytest.raises(ValueError, match="got 2 prediction dicts for 1 targets"):
        evaluator.update([pred, pred], [tgt])


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        ({"max_threshold": -0.1}, ValueError, "max_threshold must be a positive"),
        ({"add_s_threshold": 0.0}, ValueError, "add_s_threshold must be a positive"),
        ({"diameter_fraction": -1}, ValueError, "diameter_fraction must be a positive"),
        ({"symmetric_class_ids": [3]}, ValueError, r"symmetric_class_ids \[3\] have no model points"),
        ({"diameters": {5: 0.1}}, ValueError, r"diameters given for classes \[5\]"),
        ({"diameters": {1: -0.1}}, ValueError, "diameter of class 1 must be positive"),
        ({"model_points": {1: torch.zeros(0, 3)}}, ValueError, r"model_points\[1\] must be \[P, 3\]"),
        ({"model_points": torch.zeros(5, 3)}, ValueError, r"\[C, P, 3\] indexed by label"),
        ({"model_points": {}}, TypeError, "non-empty mapping"),
        ({"class_names": ["bg", "one"]}, ValueError, "class_names as a sequence"),
        ({"dtype": torch.int32}, TypeError, "floating torch.dtype"),
        ({"chunk_size": 0}, ValueError, "chunk_size must be a positive int"),
    ],
)
def test_bad_configuration_raises(kwargs, error, message):
    config = {"model_points": {1: torch.randn(10, 3), 2: torch.randn(10, 3)}, **kwargs}
    with pytest.raises(error, match=message):
        PoseEvaluator(**config)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_evaluator_on_cuda_matches_cpu():
    rng = np.random.default_rng(2)
    points = {1: torch.randn(300, 3) * 0.05, 2: torch.randn(200, 3) * 0.05}
    images = random_scene(rng, points, num_images=5)
    reports = []
    for device in ("cpu", "cuda"):
        evaluator = PoseEvaluator(model_points=points, symmetric_class_ids=[2], device=device)
        evaluator.update([p for p, _ in images], [t for _, t in images])
        reports.append(evaluator.compute())
    for cpu, cuda in zip(reports[0].as_dicts(), reports[1].as_dicts()):
        for key, value in cpu.items():
            assert cuda[key] == (pytest.approx(value, nan_ok=True) if isinstance(value, float) else value), key


def test_rotation_error_and_the_5_degree_5_cm_accuracy():
    points = {1: torch.randn(30, 3, dtype=torch.float64) * 0.05}
    R_gt = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    t_gt = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(4, 3)
    # 3 deg and 2 cm (passes), 7 deg (fails), 6 cm (fails), and a miss
    angles = torch.tensor([3.0, 7.0, 0.0])
    R_pred = torch.as_tensor(Rotation.from_euler("z", angles.numpy()[:, None], degrees=True).as_matrix())
    t_pred = t_gt[:3] + torch.tensor([[0.02, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.06, 0.0]], dtype=torch.float64)
    evaluator = PoseEvaluator(model_points=points)
    for i in range(4):
        shown = [i] if i < 3 else []
        evaluator.update([prediction([1] * len(shown), [0.9] * len(shown), R_pred[shown], t_pred[shown])],
                         [target([1], R_gt[i : i + 1], t_gt[i : i + 1])])  # fmt: skip
    errors = evaluator.instance_errors()["rotation_error"]
    assert errors[:3].tolist() == pytest.approx([3.0, 7.0, 0.0], abs=1e-4) and math.isinf(errors[3])
    report = evaluator.compute()
    assert report.pooled.rotation_translation_accuracy == pytest.approx(0.25)
    assert report.pooled.rotation_error == pytest.approx(10.0 / 3, abs=1e-4)
    assert "5deg5cm" in report.to_text() and "R err (deg)" in report.to_markdown()
    assert "ADD-S AUC" not in report.to_text(["linemod"]) and "ADD(S)<0.1d" in report.to_text(["linemod"])
    with pytest.raises(ValueError, match="unknown metric sets"):
        report.to_text(["coco"])
