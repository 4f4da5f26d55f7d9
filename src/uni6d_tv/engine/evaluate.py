"""Run a pose model over a dataset and score it: the pose table, COCO mAP and BOP results.

The metrics themselves live in :mod:`uni6d_tv.metrics`; this module feeds them: it batches the
dataset, runs the model in eval mode, passes each batch to a
:class:`~uni6d_tv.metrics.PoseEvaluator` and a :class:`~uni6d_tv.metrics.CocoEvaluator`, and
turns every image's detections into BOP results.
"""

from __future__ import annotations

import math
import statistics
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader, Dataset
from tqdm.auto import tqdm

from ..datasets.classes import DatasetClasses
from .data import collate_fn
from .device import synchronize

__all__ = [
    "EvaluationResult",
    "PoseSourceComparison",
    "PoseSourceRow",
    "PredictedBatch",
    "evaluate",
    "fit_evaluator",
    "pose_evaluator",
    "pose_source_table",
    "predictions",
    "time_pose_sources",
]


@dataclass
class EvaluationResult:
    """What :func:`evaluate` computed.

    Attributes:
        report (PoseReport): the per-object pose table (ADD-S AUC, ADD(S) AUC, ADD-S < 2 cm,
            ADD(S) < 0.1 d), pooled and averaged over classes.
        coco (dict[str, dict[str, float]]): COCO ``bbox`` and ``segm`` statistics.
        bop_results (list[BopResult]): every detection, for a BOP results CSV.
        seconds_per_image (float): mean model time per image.
        bop_coco_results (list[dict]): every detection as a BOP COCO-style result (box and
            mask), for the BOP 2D detection and segmentation tasks.
        pose_sources (list[PoseSourceRow]): with ``compare_pose_sources``, one row per pose
            source; otherwise empty.
    """

    report: Any
    coco: Dict[str, Dict[str, float]]
    bop_results: List[Any]
    seconds_per_image: float
    bop_coco_results: List[Dict[str, Any]] = field(default_factory=list)
    pose_sources: List["PoseSourceRow"] = field(default_factory=list)

    def summary(self) -> Dict[str, float]:
        """Headline numbers, flat (pose summary plus ``bbox_AP``, ``segm_AP``, ...)."""
        out = dict(self.report.summary())
        for iou_type, stats in self.coco.items():
            out[f"{iou_type}_AP"] = stats["AP"]
            out[f"{iou_type}_AP50"] = stats["AP50"]
        return out


def pose_evaluator(classes: DatasetClasses, *, device: Optional[torch.device] = None, **kwargs: Any):
    """A :class:`~uni6d_tv.metrics.PoseEvaluator` for a dataset's classes."""
    from ..metrics import PoseEvaluator

    return PoseEvaluator(
        model_points=classes.eval_points,
        symmetric_class_ids=classes.symmetric,
        diameters=classes.diameters,
        class_names=classes.names,
        device=device,
        **kwargs,
    )




@dataclass
class PoseSourceRow:
    """One pose source's scores and cost.

    Attributes:
        source (str): the pose source (``uni6d_tv.models.POSE_SOURCES``).
        report (PoseReport): its pose table, on the same detections as every other source.
        ms_added (float): milliseconds per image it adds to the RT head's path (``"rt"``),
            measured by :func:`time_pose_sources`; NaN when not measured.
        fallbacks (int): detections where it had too few cells and kept the RT head's pose.
    """

    source: str
    report: Any
    ms_added: float = math.nan
    fallbacks: int = 0


class PoseSourceComparison:
    """Scores every pose source of a Uni6D model from the same detections.

    Feed it the outputs of a model run with ``return_pose_candidates=True``: each source's
    candidate (``uni6d_tv.models.pose_output_keys``) is scored as if it were the pose.

    Args:
        classes (DatasetClasses): the dataset's classes.
        sources (sequence of str, optional): default every source.
        score_threshold (float): detections below this score are ignored.
    """

    def __init__(self, classes: DatasetClasses, sources: Optional[Sequence[str]] = None, score_threshold: float = 0.0):
        from ..models import POSE_SOURCES

        self.sources = tuple(sources) if sources is not None else POSE_SOURCES
        self.evaluators = {s: pose_evaluator(classes, score_threshold=score_threshold) for s in self.sources}
        self.fallbacks = dict.fromkeys(self.sources, 0)

    def update(self, outputs: Sequence[Mapping[str, Tensor]], targets: Sequence[Mapping[str, Tensor]]) -> None:
        """Score one batch: ``outputs`` must hold every source's candidate."""
        from ..models import pose_output_keys

        for source in self.sources:
            rotations, translations, fallback = pose_output_keys(source)
            if outputs and rotations not in outputs[0]:
                raise ValueError(
                    f"the outputs have no {rotations!r}: run the model with return_pose_candidates=True to compare "
                    "pose sources"
                )
            chosen = [{**out, "rotations": out[rotations], "translations": out[translations]} for out in outputs]
            self.evaluators[source].update(chosen, targets)
            self.fallbacks[source] += sum(int(out[fallback].sum()) for out in outputs)

    def compute(self, ms_added: Optional[Mapping[str, float]] = None) -> List[PoseSourceRow]:
        """One row per source, with the measured ``ms_added`` where given."""
        ms_added = ms_added or {}
        return [
            PoseSourceRow(s, self.evaluators[s].compute(), ms_added.get(s, math.nan), self.fallbacks[s])
            for s in self.sources
        ]


def time_pose_sources(
    model: nn.Module, batches: Sequence[Sequence[Tensor]], sources: Optional[Sequence[str]] = None, *, rounds: int = 3
) -> Dict[str, float]:
    """Milliseconds per image each pose source adds to the RT head's path, measured.

    Runs the model on the same batches with each source in turn (the abc head included where
    the source needs it), ``rounds`` times alternating the sources, and reports each
    source's median time per image minus that of ``"rt"``. The model's ``pose_source`` and
    ``return_pose_candidates`` are restored afterwards.

    Args:
        model (nn.Module): a Uni6D model in eval mode.
        batches (sequence of list[Tensor]): frames on the model's device.
        sources (sequence of str, optional): default every source.
        rounds (int): timed rounds per source, after one untimed.

    Returns:
        dict[str, float]: ms per image by source (``"rt"`` is 0).
    """
    from ..models import POSE_SOURCES

    sources = tuple(sources) if sources is not None else POSE_SOURCES
    images = sum(len(b) for b in batches)
    if images == 0:
        raise ValueError("time_pose_sources needs at least one image")
    saved = model.pose_source, model.return_pose_candidates
    times: Dict[str, List[float]] = {s: [] for s in ("rt", *sources)}
    try:
        model.return_pose_candidates = False
        with torch.no_grad():
            for round_index in range(rounds + 1):
                for source in times:
                    model.pose_source = source
                    started = time.perf_counter()
                    for frames in batches:
                        model(list(frames))
                    synchronize(batches[0][0].device)
                    if round_index:
                        times[source].append(1000 * (time.perf_counter() - started) / images)
    finally:
        model.pose_source, model.return_pose_candidates = saved
    base = statistics.median(times["rt"])
    return {s: statistics.median(times[s]) - base for s in sources}


def pose_source_table(rows: Sequence[PoseSourceRow], *, markdown: bool = False) -> str:
    """One line per pose source: the pooled scores (%), errors and added time.

    Args:
        rows (sequence of PoseSourceRow): from :meth:`PoseSourceComparison.compute`.
        markdown (bool): a Markdown table instead of fixed-width text.

    Returns:
        str: the table, ending with a newline.
    """
    header = ["pose source", "ADD-S AUC", "ADD(S) AUC", "ADD-S<2cm", "ADD(S)<0.1d", "t err (cm)", "R err (deg)",
              "+ms/image", "fallbacks"]  # fmt: skip

    def number(value: float, scale: float = 1.0, digits: int = 2) -> str:
        return "-" if math.isnan(value) else f"{scale * value:.{digits}f}"

    body = []
    for row in rows:
        pooled = row.report.pooled
        body.append([
            row.source,
            number(pooled.add_s_auc, 100), number(pooled.add_or_add_s_auc, 100),
            number(pooled.add_s_accuracy, 100), number(pooled.add_or_add_s_accuracy, 100),
            number(pooled.translation_error, 100), number(pooled.rotation_error, digits=1),
            number(row.ms_added, digits=1), str(row.fallbacks),
        ])  # fmt: skip
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "| --- |" + " ---: |" * (len(header) - 1)]
        return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body]) + "\n"
    widths = [max(len(cells[i]) for cells in [header, *body]) for i in range(len(header))]
    lines = ["  ".join([c[0].ljust(widths[0])] + [x.rjust(w) for x, w in zip(c[1:], widths[1:])]) for c in [header, *body]]
    return "\n".join(lines) + "\n"


@dataclass
class PredictedBatch:
    """One batch of a dataset with the model's outputs, from :func:`predictions`.

    Attributes:
        frames (list[Tensor]): the frames, on the model's device.
        targets (list[dict]): their targets, with plain tensors (no tv_tensors).
        outputs (list[dict]): the model's outputs, on the CPU.
        seconds_per_image (float): the model's time on the batch per image.
        candidates (list[dict], optional): with ``pose_candidates``, the outputs of a second,
            untimed pass that also hold every pose source's candidate; otherwise None.
    """

    frames: List[Tensor]
    targets: List[Dict[str, Any]]
    outputs: List[Dict[str, Tensor]]
    seconds_per_image: float
    candidates: Optional[List[Dict[str, Tensor]]] = None


@torch.no_grad()
def predictions(
    model: nn.Module,
    dataset: Dataset,
    *,
    device: torch.device | str = "cpu",
    batch_size: int = 1,
    workers: int = 0,
    progress: bool = False,
    pose_candidates: bool = False,
) -> Iterator[PredictedBatch]:
    """Run a pose model in eval mode over a dataset, one batch at a time.

    Args:
        model (nn.Module): a Uni6D model (eval outputs with ``rotations`` and ``translations``).
        dataset (Dataset): yields ``(frame, target)``; batches whose frames were all skipped as
            bad (``None``) are left out.
        device (torch.device or str): where the model runs.
        batch_size (int): images per forward pass.
        workers (int): DataLoader workers.
        progress (bool): show a tqdm bar.
        pose_candidates (bool): also run each batch with ``return_pose_candidates``, untimed, for
            every pose source's candidate (``uni6d_tv.models.pose_output_keys``). It is a second
            pass so that ``seconds_per_image`` (and the BOP results' times) stay the model's
            own: computing every candidate costs more than any one source.

    Yields:
        PredictedBatch: the frames, targets and outputs of each batch, and the model's time.

    Raises:
        ValueError: a model whose outputs have no poses.
    """
    device = torch.device(device)
    model.eval().to(device)
    loader = DataLoader(dataset, batch_size=batch_size, num_workers=workers, collate_fn=collate_fn)
    for frames, targets in tqdm(loader, desc="eval", disable=not progress, dynamic_ncols=True):
        if not frames:  # every frame of the batch was skipped as bad
            continue
        frames = [f.to(device) for f in frames]
        started = time.perf_counter()
        outputs = model(frames)
        synchronize(device)
        elapsed = (time.perf_counter() - started) / len(frames)
        outputs = [{k: v.cpu() for k, v in out.items()} for out in outputs]
        if outputs and "rotations" not in outputs[0]:
            raise ValueError(
                f"{type(model).__name__} returns {sorted(outputs[0])} without rotations/translations: "
                "pose evaluation needs a Uni6D model"
            )
        targets = [{k: (v.as_subclass(Tensor) if isinstance(v, Tensor) else v) for k, v in t.items()} for t in targets]
        candidates = _candidate_outputs(model, frames) if pose_candidates else None
        yield PredictedBatch(frames, targets, outputs, elapsed, candidates)


def _candidate_outputs(model: nn.Module, frames: List[Tensor]) -> List[Dict[str, Tensor]]:
    """The model's outputs with every pose source's candidate, on the CPU."""
    saved = model.return_pose_candidates
    model.return_pose_candidates = True
    try:
        outputs = model(frames)
    finally:
        model.return_pose_candidates = saved
    return [{k: v.cpu() for k, v in out.items()} for out in outputs]


@torch.no_grad()
def evaluate(
    model: nn.Module,
    dataset: Dataset,
    *,
    device: torch.device | str = "cpu",
    classes: Optional[DatasetClasses] = None,
    batch_size: int = 1,
    workers: int = 0,
    score_threshold: float = 0.0,
    image_keys: Optional[Sequence[Tuple[int, int]]] = None,
    progress: bool = False,
    compare_pose_sources: bool = False,
    timing_images: int = 8,
    on_batch: Optional[Callable[[PredictedBatch], None]] = None,
) -> EvaluationResult:
    """Evaluate a pose model on a dataset.

    Args:
        model (nn.Module): a Uni6D model (eval outputs with ``rotations`` and ``translations``).
        dataset (Dataset): yields ``(frame, target)``; targets need ``image_id``.
        device (torch.device or str): where the model runs.
        classes (DatasetClasses, optional): default the dataset's ``classes``
            (:attr:`BOPDataset.classes <uni6d_tv.datasets.BOPDataset.classes>`).
        batch_size (int): images per forward pass.
        workers (int): DataLoader workers.
        score_threshold (float): detections below this score are ignored by the pose metrics.
        image_keys (list[tuple[int, int]], optional): BOP ``(scene_id, im_id)`` of each
            ``image_id``; default the dataset's ``image_keys`` (``BOPDataset``), else
            ``(0, image_id)``.
        progress (bool): show a tqdm bar.
        compare_pose_sources (bool): also score every pose source of a Uni6D model on the same
            detections (a second, untimed pass per batch with ``return_pose_candidates``), and
            time what each adds on the first ``timing_images``
            images (:func:`time_pose_sources`); the rows go to ``pose_sources``.
        timing_images (int): images the pose-source timing runs on.
        on_batch (callable, optional): called with each :class:`PredictedBatch` after it is
            scored, e.g. to score another estimator on the same detections.

    Returns:
        EvaluationResult: the pose report, COCO statistics and BOP results.

    Raises:
        ValueError: an empty dataset, or a model whose outputs have no poses.
    """
    from ..metrics import CocoEvaluator, bop_coco_results_from_prediction, bop_results_from_prediction

    if len(dataset) == 0:
        raise ValueError("the evaluation dataset is empty: expected at least one (frame, target) sample")
    classes = classes if classes is not None else _classes_of(dataset)
    image_keys = image_keys if image_keys is not None else getattr(dataset, "image_keys", None)
    poses = pose_evaluator(classes, score_threshold=score_threshold)
    coco = CocoEvaluator(iou_types=("bbox", "segm"))
    bop_results: List[Any] = []
    bop_coco_results: List[Dict[str, Any]] = []
    seconds, images_done = 0.0, 0
    comparison = PoseSourceComparison(classes, score_threshold=score_threshold) if compare_pose_sources else None
    timing_batches: List[List[Tensor]] = []
    # a model may know classes this dataset does not label: they have no BOP object id
    known_labels = torch.tensor(sorted(classes.obj_ids))
    batches = predictions(
        model, dataset, device=device, batch_size=batch_size, workers=workers, progress=progress,
        pose_candidates=compare_pose_sources,
    )  # fmt: skip
    for batch in batches:
        frames, targets, outputs, elapsed = batch.frames, batch.targets, batch.outputs, batch.seconds_per_image
        seconds += elapsed * len(frames)
        images_done += len(frames)
        poses.update(outputs, targets)
        coco.update(outputs, targets)
        if comparison is not None:
            comparison.update(batch.candidates, targets)
            if sum(len(b) for b in timing_batches) < timing_images:
                timing_batches.append(frames)
        for output, target in zip(outputs, targets):
            image_id = int(target["image_id"])
            scene_id, im_id = image_keys[image_id] if image_keys is not None else (0, image_id)
            known = torch.isin(output["labels"], known_labels)
            bop_results += bop_results_from_prediction(
                {k: output[k][known] for k in ("labels", "scores", "rotations", "translations")},
                scene_id=int(scene_id),
                im_id=int(im_id),
                time=elapsed,
                obj_ids=classes.obj_ids,
            )
            bop_coco_results += bop_coco_results_from_prediction(
                {k: output[k][known] for k in ("boxes", "labels", "scores", "masks") if k in output},
                scene_id=int(scene_id),
                im_id=int(im_id),
                time=elapsed,
                obj_ids=classes.obj_ids,
            )
        if on_batch is not None:
            on_batch(batch)
    rows = comparison.compute(time_pose_sources(model, timing_batches)) if comparison is not None else []
    return EvaluationResult(
        poses.compute(), coco.compute(), bop_results, seconds / max(images_done, 1), bop_coco_results, rows
    )


def _classes_of(dataset: Dataset) -> DatasetClasses:
    """``dataset.classes`` (``BOPDataset``, ``YCBVideoDataset``), or a ValueError saying what to pass."""
    if not hasattr(dataset, "classes"):
        raise ValueError(
            f"{type(dataset).__name__} has no classes (a DatasetClasses, as BOPDataset.classes): pose metrics need "
            "each object's points; pass classes=<the wrapped dataset>.classes"
        )
    return dataset.classes


def fit_evaluator(classes: Optional[DatasetClasses] = None, **kwargs: Any):
    """An ``evaluator(model, dataset, device)`` for :func:`~uni6d_tv.engine.fit`'s periodic evaluation.

    It returns :meth:`EvaluationResult.summary`.
    """

    def evaluator(model: nn.Module, dataset: Dataset, device: torch.device) -> Mapping[str, float]:
        return evaluate(model, dataset, device=device, classes=classes, **kwargs).summary()

    return evaluator
