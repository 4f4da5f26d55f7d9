"""The demo's scores: the model through :func:`uni6d_tv.engine.evaluate` (as ``uni6d eval``
scores a checkpoint), and the mean-pose baseline on the same detections (:func:`score_demo`)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Dict, List

import torch
from torch import Tensor, nn

from ..datasets.classes import DatasetClasses
from ..engine.evaluate import EvaluationResult, PredictedBatch, evaluate, pose_evaluator
from ..metrics import BopScorer, load_bop_images
from ..overlay import intrinsics_from_frame
from .baseline import MeanPoseBaseline
from .dataset import InMemoryDataset
from .settings import DemoSettings

__all__ = ["DemoScores", "score_demo"]

# batches of test images the pose sources are timed on: each source runs on them 4 times, and
# with more batches the timing, not the scoring, became most of the quick demo's evaluation
_TIMING_BATCHES = 1


@dataclass
class DemoScores:
    """What :func:`score_demo` measured.

    Attributes:
        model (EvaluationResult): the model's pose report, pose-source rows, COCO statistics
            and BOP results, from :func:`uni6d_tv.engine.evaluate`.
        baseline (PoseReport): the baseline's pose report, on the model's detections.
        bop (BopScore): the model's BOP 2019 average recall on the same images.
        bop_images (list[BopImage]): those images' ground truth, as scored.
        outputs (list[dict]): the model's outputs on the first ``num_overlays`` test images.
        eval_points (dict[int, Tensor]): ``[Q, 3]`` the points each class was scored on.
    """

    model: EvaluationResult
    baseline: Any
    bop: Any
    bop_images: List[Any]
    outputs: List[Dict[str, Tensor]]
    eval_points: Dict[int, Tensor]


def score_demo(
    model: nn.Module,
    test_data: InMemoryDataset,
    classes: DatasetClasses,
    baseline: MeanPoseBaseline,
    settings: DemoSettings,
    *,
    test_set: Any,
    device: str,
    seed: int,
) -> DemoScores:
    """Score the model, each of its pose sources and the baseline on the held-out images.

    One timed pass with the model's pose source and one with every source's candidate on the
    same detections, as in ``uni6d eval``; the time each source adds is measured on the first
    test batches.

    The metrics use ``settings.data.eval_points`` mesh vertices per object, drawn with ``seed``,
    which keeps exact ADD-S cheap on the CPU.

    Args:
        model (nn.Module): the trained Uni6D model.
        test_data (InMemoryDataset): the held-out samples.
        classes (DatasetClasses): the test set's classes.
        baseline (MeanPoseBaseline): fitted on the training targets.
        settings (DemoSettings): the demo's recipe.
        test_set (BOPDataset): the dataset ``test_data`` holds (its image keys and models).
        device (str): where the model runs.
        seed (int): seeds the choice of evaluation points.
    """
    generator = torch.Generator().manual_seed(seed)
    eval_points = {
        label: points[torch.randperm(points.shape[0], generator=generator)[: settings.data.eval_points]]
        for label, points in classes.eval_points.items()
    }
    classes = replace(classes, eval_points=eval_points)
    baseline_poses = pose_evaluator(classes)
    kept_outputs: List[Dict[str, Tensor]] = []

    def score_baseline(batch: PredictedBatch) -> None:
        outputs = [baseline(out, intrinsics_from_frame(frame)) for out, frame in zip(batch.outputs, batch.frames)]
        baseline_poses.update(outputs, batch.targets)
        kept_outputs.extend(batch.outputs[: max(0, settings.data.num_overlays - len(kept_outputs))])

    result = evaluate(
        model, test_data, device=device, classes=classes, batch_size=settings.train.batch_size,
        image_keys=test_set.image_keys, compare_pose_sources=True,
        timing_images=_TIMING_BATCHES * settings.train.batch_size, on_batch=score_baseline,
    )  # fmt: skip
    # the BOP 2019 average recall of the model on the same held-out images
    bop_images = load_bop_images(test_set)
    bop = BopScorer(test_set.models, models_name="models").score(bop_images, result.bop_results)
    return DemoScores(result, baseline_poses.compute(), bop, bop_images, kept_outputs, eval_points)
