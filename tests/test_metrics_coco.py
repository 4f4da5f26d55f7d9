"""CocoEvaluator: box and mask mAP on hand-computed cases, and bad input."""

from __future__ import annotations

import pytest
import torch

from uni6d_tv.metrics import COCO_STAT_NAMES, CocoEvaluator

H = W = 64


def box_mask(box):
    mask = torch.zeros(H, W, dtype=torch.uint8)
    x1, y1, x2, y2 = (int(v) for v in box)
    mask[y1:y2, x1:x2] = 1
    return mask


def scene(boxes, labels):
    boxes = torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4)
    masks = torch.stack([box_mask(b) for b in boxes]) if len(boxes) else torch.zeros(0, H, W, dtype=torch.uint8)
    return boxes, torch.tensor(labels, dtype=torch.int64), masks


def target(boxes, labels, image_id):
    boxes, labels, masks = scene(boxes, labels)
    return {"boxes": boxes, "labels": labels, "masks": masks, "image_id": image_id}


def prediction(boxes, labels, scores):
    boxes, labels, masks = scene(boxes, labels)
    # torchvision's Mask R-CNN output: [N, 1, H, W] probabilities
    return {"boxes": boxes, "labels": labels, "scores": torch.tensor(scores), "masks": masks[:, None].float() * 0.9}


def test_perfect_detections_give_ap_one():
    evaluator = CocoEvaluator()
    targets = [target([[4, 4, 30, 40], [30, 10, 60, 50]], [1, 2], 0), target([[10, 10, 50, 50]], [1], 1)]
    predictions = [prediction(t["boxes"].tolist(), t["labels"].tolist(), [0.9] * len(t["labels"])) for t in targets]
    evaluator.update(predictions, targets)
    stats = evaluator.compute()
    assert set(stats) == {"bbox", "segm"} and list(stats["bbox"]) == list(COCO_STAT_NAMES)
    for iou_type in ("bbox", "segm"):
        assert stats[iou_type]["AP"] == pytest.approx(1.0)
        assert stats[iou_type]["AP50"] == pytest.approx(1.0)
        assert stats[iou_type]["AR100"] == pytest.approx(1.0)


def test_one_of_two_found_gives_coco_interpolated_half():
    # recall reaches 0.5 at precision 1: 51 of COCO's 101 recall points score 1
    evaluator = CocoEvaluator()
    evaluator.update([prediction([[4, 4, 30, 40]], [1], [0.8])], [target([[4, 4, 30, 40], [34, 10, 60, 50]], [1, 1], 7)])
    stats = evaluator.compute()
    for iou_type in ("bbox", "segm"):
        assert stats[iou_type]["AP"] == pytest.approx(51 / 101)
        assert stats[iou_type]["AR100"] == pytest.approx(0.5)


def test_a_shifted_box_passes_iou_50_but_not_75():
    # IoU of [0, 0, 40, 40] with [8, 0, 48, 40] is 32 / 48 = 0.667
    evaluator = CocoEvaluator(iou_types=["bbox"])
    evaluator.update([prediction([[8, 0, 48, 40]], [3], [0.7])], [target([[0, 0, 40, 40]], [3], 0)])
    stats = evaluator.compute()["bbox"]
    assert stats["AP50"] == pytest.approx(1.0)
    assert stats["AP75"] == pytest.approx(0.0)


def test_wrong_class_and_no_detections_give_zero():
    evaluator = CocoEvaluator()
    evaluator.update([prediction([[4, 4, 30, 40]], [2], [0.9])], [target([[4, 4, 30, 40]], [1], 0)])
    evaluator.update([prediction([], [], [])], [target([[10, 10, 20, 20]], [1], 1)])
    stats = evaluator.compute()
    assert stats["bbox"]["AP"] == pytest.approx(0.0) and stats["segm"]["AP"] == pytest.approx(0.0)


def test_reset_and_empty_compute():
    evaluator = CocoEvaluator()
    with pytest.raises(ValueError, match="no images"):
        evaluator.compute()
    evaluator.update([prediction([[4, 4, 30, 40]], [1], [0.9])], [target([[4, 4, 30, 40]], [1], 0)])
    evaluator.reset()
    with pytest.raises(ValueError, match="no images"):
        evaluator.compute()


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda p, t: p.pop("scores"), r"predictions\[0\] lacks the key\(s\) \['scores'\]"),
        (lambda p, t: t.update(boxes=torch.zeros(1, 5)), r"targets\[0\]\['boxes'\] must be \[N, 4\] \(x1, y1, x2, y2\)"),
        (lambda p, t: p.update(masks=torch.zeros(1, 1, 32, 32)), "pixels but"),
        (lambda p, t: t.update(labels=torch.tensor([1, 2])), r"targets\[0\]\['labels'\] must be \[N\] with N = 1, one entry per"),
        (lambda p, t: p.update(labels=torch.tensor([1.0])), r"predictions\[0\]\['labels'\] must be integer class ids"),
    ],
)
def test_bad_input_raises_and_records_nothing(mutate, message):
    evaluator = CocoEvaluator()
    pred, tgt = prediction([[4, 4, 30, 40]], [1], [0.9]), target([[4, 4, 30, 40]], [1], 0)
    mutate(pred, tgt)
    with pytest.raises(ValueError, match=message):
        evaluator.update([pred], [tgt])
    with pytest.raises(ValueError, match="no images"):
        evaluator.compute()


def test_repeated_image_id_and_bad_configuration_raise():
    evaluator = CocoEvaluator(iou_types=("bbox",))
    evaluator.update([prediction([[4, 4, 30, 40]], [1], [0.9])], [target([[4, 4, 30, 40]], [1], 3)])
    with pytest.raises(ValueError, match="image_id 3 was already evaluated"):
        evaluator.update([prediction([], [], [])], [target([[4, 4, 30, 40]], [1], 3)])
    with pytest.raises(ValueError, match="iou_types must be distinct entries"):
        CocoEvaluator(iou_types=("keypoints",))
    with pytest.raises(ValueError, match="mask_threshold"):
        CocoEvaluator(mask_threshold=1.5)
