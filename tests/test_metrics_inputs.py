"""One check of the per-image prediction and target dicts, used by every evaluator and writer."""

import re

import pytest
import torch

from uni6d_tv.metrics import (
    CocoEvaluator,
    PoseEvaluator,
    bop_coco_results_from_prediction,
    bop_results_from_prediction,
)


def pose_prediction(n=1):
    return {
        "boxes": torch.tensor([[2.0, 2.0, 10.0, 12.0]] * n),
        "labels": torch.ones(n, dtype=torch.int64),
        "scores": torch.full((n,), 0.9),
        "rotations": torch.eye(3).expand(n, 3, 3).clone(),
        "translations": torch.tensor([[0.0, 0.0, 0.5]] * n),
    }


def score_pose(prediction):
    evaluator = PoseEvaluator(model_points={1: torch.randn(8, 3)})
    evaluator.update([prediction], [{k: v for k, v in pose_prediction().items() if k != "scores"}])


def score_coco(prediction):
    target = {key: pose_prediction()[key] for key in ("boxes", "labels")}
    CocoEvaluator(iou_types=("bbox",)).update([prediction], [target])


ENTRY_POINTS = {
    "PoseEvaluator": (score_pose, "predictions[0]"),
    "CocoEvaluator": (score_coco, "predictions[0]"),
    "bop_results_from_prediction": (lambda p: bop_results_from_prediction(p, scene_id=1, im_id=1), "prediction"),
    "bop_coco_results_from_prediction": (lambda p: bop_coco_results_from_prediction(p, scene_id=1, im_id=1), "prediction"),
}


@pytest.mark.parametrize("entry", sorted(ENTRY_POINTS))
def test_every_entry_point_gives_the_same_messages(entry):
    call, name = ENTRY_POINTS[entry]
    what = re.escape(name)
    call(pose_prediction())  # a good dict passes
    wrong_scores = {**pose_prediction(), "scores": torch.full((2,), 0.9)}
    with pytest.raises(ValueError, match=rf"{what}\['scores'\] must be \[N\] with N = 1, one entry per instance: "):
        call(wrong_scores)
    with pytest.raises(ValueError, match=rf"{what}\['labels'\] must be integer class ids, got dtype torch.float32"):
        call({**pose_prediction(), "labels": torch.ones(1)})
    with pytest.raises(TypeError, match=rf"{what}\['scores'\] must be a torch.Tensor, got list"):
        call({**pose_prediction(), "scores": [0.9]})
    with pytest.raises(TypeError, match=f"{what} must be a dict of tensors, got list"):
        call([pose_prediction()])


def test_the_message_names_the_layout_and_what_was_given():
    bad = {**pose_prediction(2), "rotations": torch.eye(3)[None]}
    with pytest.raises(ValueError) as excinfo:
        bop_results_from_prediction(bad, scene_id=1, im_id=1)
    assert str(excinfo.value) == (
        "prediction['rotations'] must be [N, 3, 3] with N = 2, one entry per instance: prediction must hold "
        "labels [N], scores [N], rotations [N, 3, 3], translations [N, 3] (metres); "
        "got labels (2,), scores (2,), rotations (1, 3, 3), translations (2, 3)"
    )
