"""The YCB-Video / LineMOD pose evaluator: accumulate model outputs, then compute the table.

:class:`PoseEvaluator` takes what a torchvision detection model returns in eval mode (a list
of prediction dicts) and the matching targets, image by image, and keeps one record per
ground-truth instance: the errors of the prediction matched to it, or ``inf`` for a miss.
:meth:`PoseEvaluator.compute` turns the records into a :class:`~uni6d_tv.metrics.PoseReport`.

Matching (:func:`match_instances`) follows the YCB-Video (PoseCNN) protocol, where each class
appears at most once per image and is scored with the highest-scoring prediction of that
class. With several instances of one class in an image, predictions of the class are taken
in decreasing score and each takes the still-unmatched ground-truth instance whose
translation is nearest to its own; each prediction is used at most once, and ground truth
left over is a miss. Predictions of classes absent from the image are false positives, which
the pose protocols do not score.

Convention: metres; ``x_cam = R x_obj + t`` (see :mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

import math
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import torch
from torch import Tensor

from ..datasets.object_models import point_set_diameter
from ._distributed import gather_from_all_processes
from ._inputs import check_instances, image_id_of
from .auc import accuracy_below, vocap_auc
from .pose_errors import DEFAULT_CHUNK_SIZE, _check_chunk_size, add_error, add_s_error, rotation_error, translation_error
from .report import _SCORES, PoseMetrics, PoseReport

__all__ = ["match_instances", "PoseEvaluator"]

_PREDICTION_KEYS = ("labels", "scores", "rotations", "translations")
_TARGET_KEYS = ("labels", "rotations", "translations")
_ERROR_KEYS = ("add_s", "add_or_add_s", "translation_error", "rotation_error")
_RECORD_KEYS = ("image_id", "labels", "matched", "scores", *_ERROR_KEYS)
# the thresholds of the table: arguments and attributes of PoseEvaluator, fields of PoseReport
_THRESHOLDS = ("max_threshold", "add_s_threshold", "diameter_fraction", "rotation_threshold", "translation_threshold")


def match_instances(
    pred_labels: Tensor,
    pred_scores: Tensor,
    pred_translations: Tensor,
    gt_labels: Tensor,
    gt_translations: Tensor,
    *,
    score_threshold: float = 0.0,
) -> Tensor:
    """Match the ground-truth instances of one image to predictions (see the module docstring).

    Args:
        pred_labels (Tensor): ``[N]`` predicted class ids.
        pred_scores (Tensor): ``[N]`` detection scores; predictions below ``score_threshold``
            are ignored.
        pred_translations (Tensor): ``[N, 3]`` predicted translations (metres).
        gt_labels (Tensor): ``[M]`` ground-truth class ids.
        gt_translations (Tensor): ``[M, 3]`` ground-truth translations (metres).
        score_threshold (float): the lowest score a prediction may have to be matched.

    Returns:
        Tensor: ``[M]`` int64, the index of the prediction matched to each ground-truth
        instance, ``-1`` for a miss.
    """
    matched = torch.full((gt_labels.shape[0],), -1, dtype=torch.int64)
    pred_labels, pred_scores, pred_translations, gt_labels, gt_translations = (
        x.detach().cpu() for x in (pred_labels, pred_scores, pred_translations, gt_labels, gt_translations)
    )
    eligible = pred_scores >= score_threshold
    for label in gt_labels.unique().tolist():
        gt_rows = (gt_labels == label).nonzero().squeeze(1)
        pred_rows = ((pred_labels == label) & eligible).nonzero().squeeze(1)
        by_score = pred_rows[torch.sort(pred_scores[pred_rows], descending=True, stable=True).indices]
        free = torch.ones(gt_rows.shape[0], dtype=torch.bool)
        for prediction in by_score[: gt_rows.shape[0]].tolist():
            distance = (gt_translations[gt_rows] - pred_translations[prediction]).norm(dim=-1)
            nearest = int(torch.where(free, distance, math.inf).nan_to_num(nan=-1.0).argmin())
            matched[gt_rows[nearest]] = prediction
            free[nearest] = False
    return matched


class PoseEvaluator:
    """Accumulates pose predictions against targets and computes the YCB-Video / LineMOD table.

    Use it as torchvision's reference ``CocoEvaluator`` is used::

        evaluator = PoseEvaluator(model_points=points, symmetric_class_ids=YCBV_SYMMETRIC_IDS)
        for images, targets in loader:
            evaluator.update(model(images), targets)
        report = evaluator.compute()
        print(report)  # or report.to_csv(path), report.summary()

    Args:
        model_points (Mapping[int, Tensor] or Tensor): the evaluation points of each class in
            its object frame (metres): a mapping from class id to ``[P_k, 3]``, or a
            ``[C, P, 3]`` tensor indexed by label, whose row 0 (torchvision's background) is
            ignored. Only these classes can be evaluated.
        symmetric_class_ids (Iterable[int]): the classes scored with ADD-S in ADD(S); the
            protocols differ for the same objects (``uni6d_tv.datasets.YCBV_SYMMETRIC_IDS``
            for YCB-Video's, ``BOP_YCBV_SYMMETRIC_IDS`` for BOP's).
        diameters (Mapping[int, float] or Tensor, optional): object diameters (metres), by
            class id or as a ``[C]`` tensor indexed by label, for the ``diameter_fraction``
            accuracy. Classes without one get the exact diameter of their model points
            (:func:`uni6d_tv.datasets.point_set_diameter`).
        class_names (Mapping[int, str] or Sequence[str], optional): names by class id, or a
            sequence indexed by label (torchvision's ``categories``, entry 0 the background).
        max_threshold (float): end of the AUC threshold sweep (metres).
        add_s_threshold (float): the ADD-S accuracy threshold (metres), YCB-Video's 2 cm.
        diameter_fraction (float): the ADD(S) accuracy threshold, a fraction of the diameter.
        rotation_threshold (float): degrees, and translation_threshold (float): metres, of the
            rotation-translation accuracy (the "5 deg, 5 cm" of pose estimation papers).
        score_threshold (float): predictions scoring below this are ignored.
        chunk_size (int): the most point-pair distances held at once by ADD-S.
        device (torch.device or str, optional): where errors are computed; defaults to the
            device of ``model_points``.
        dtype (torch.dtype): the precision errors are computed in. As ADD-S recomputes each
            nearest distance exactly, ``torch.float32`` stays close to ``torch.float64`` for
            objects within a camera's working range, and is faster.
    """

    # the thresholds as given, set by __init__ from _THRESHOLDS
    max_threshold: float
    add_s_threshold: float
    diameter_fraction: float
    rotation_threshold: float
    translation_threshold: float

    def __init__(
        self,
        *,
        model_points: Union[Mapping[int, Tensor], Tensor],
        symmetric_class_ids: Iterable[int] = (),
        diameters: Optional[Union[Mapping[int, float], Tensor]] = None,
        class_names: Optional[Union[Mapping[int, str], Sequence[str]]] = None,
        max_threshold: float = 0.1,
        add_s_threshold: float = 0.02,
        diameter_fraction: float = 0.1,
        rotation_threshold: float = 5.0,
        translation_threshold: float = 0.05,
        score_threshold: float = 0.0,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        device: Optional[Union[torch.device, str]] = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        arguments = locals()
        thresholds = {name: arguments[name] for name in _THRESHOLDS}
        for name, value in thresholds.items():
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        _check_chunk_size(chunk_size)
        if not (isinstance(score_threshold, (int, float)) and math.isfinite(score_threshold)):
            raise ValueError(f"score_threshold must be a finite number, got {score_threshold!r}")
        points = self._points_by_class(model_points)
        self.device = torch.device(device) if device is not None else next(iter(points.values())).device
        self.dtype = dtype
        self.model_points: Dict[int, Tensor] = {k: v.to(self.device, dtype) for k, v in points.items()}
        self.symmetric_class_ids = frozenset(int(k) for k in symmetric_class_ids)
        unknown = sorted(self.symmetric_class_ids - set(self.model_points))
        if unknown:
            raise ValueError(
                f"symmetric_class_ids {unknown} have no model points; known classes: {sorted(self.model_points)}"
            )
        self.diameters = self._diameters_by_class(diameters)
        self.class_names = self._names_by_class(class_names)
        for name, value in thresholds.items():
            setattr(self, name, float(value))
        self.score_threshold = float(score_threshold)
        self.chunk_size = chunk_size
        self._records: List[Dict[str, Tensor]] = []
        self._images_seen = 0

    @classmethod
    def from_object_models(
        cls, models: Mapping[int, Any], *, label_map: Optional[Mapping[int, int]] = None, **kwargs: Any
    ) -> "PoseEvaluator":
        """An evaluator for a dataset's object models (a :class:`uni6d_tv.datasets.ObjectModelSet`).

        Each model's ``eval_points`` (YCB-Video's ``points.xyz``, BOP's ``models_eval``),
        ``diameter``, ``symmetric`` flag and ``name`` configure its class.

        Args:
            models (Mapping[int, ObjectModel]): the models by object id.
            label_map (Mapping[int, int], optional): object id -> class label, as the dataset
                maps them (``BOPDataset.label_map``); the identity over ``models`` by default.
            **kwargs: the other :class:`PoseEvaluator` arguments (thresholds, device, ...).
        """
        label_map = {obj_id: obj_id for obj_id in models} if label_map is None else dict(label_map)
        unknown = sorted(set(label_map) - set(models))
        if unknown:
            raise ValueError(f"label_map names object ids {unknown} without a model; models: {sorted(models)}")
        by_label = {int(label): models[obj_id] for obj_id, label in label_map.items()}
        return cls(
            model_points={label: model.eval_points for label, model in by_label.items()},
            symmetric_class_ids=[label for label, model in by_label.items() if model.symmetric],
            diameters={label: model.diameter for label, model in by_label.items()},
            class_names={label: model.name for label, model in by_label.items()},
            **kwargs,
        )

    @staticmethod
    def _points_by_class(model_points: Union[Mapping[int, Tensor], Tensor]) -> Dict[int, Tensor]:
        if isinstance(model_points, Tensor):
            if model_points.ndim != 3 or model_points.shape[-1] != 3 or model_points.shape[0] < 2:
                raise ValueError(
                    "model_points as a tensor must be [C, P, 3] indexed by label (row 0 the background), "
                    f"got shape {tuple(model_points.shape)}"
                )
            model_points = {k: model_points[k] for k in range(1, model_points.shape[0])}
        if not isinstance(model_points, Mapping) or not model_points:
            raise TypeError("model_points must be a non-empty mapping {class id: [P, 3] tensor} or a [C, P, 3] tensor")
        points = {}
        for class_id, value in model_points.items():
            if isinstance(class_id, bool) or not isinstance(class_id, int):
                raise TypeError(f"model_points keys must be int class ids, got {class_id!r}")
            value = torch.as_tensor(value)
            if value.ndim != 2 or value.shape[-1] != 3 or value.shape[0] == 0:
                raise ValueError(f"model_points[{class_id}] must be [P, 3] with P >= 1, got shape {tuple(value.shape)}")
            if not torch.isfinite(value).all():
                raise ValueError(f"model_points[{class_id}] must be finite")
            points[class_id] = value if value.is_floating_point() else value.to(torch.float32)
        return points

    def _diameters_by_class(self, diameters: Optional[Union[Mapping[int, float], Tensor]]) -> Dict[int, float]:
        if isinstance(diameters, Tensor):
            if diameters.ndim != 1 or diameters.shape[0] <= max(self.model_points):
                raise ValueError(
                    f"diameters as a tensor must be [C] indexed by label with C > {max(self.model_points)}, "
                    f"got shape {tuple(diameters.shape)}"
                )
            diameters = {k: float(diameters[k]) for k in self.model_points}
        given = dict(diameters or {})
        unknown = sorted(set(given) - set(self.model_points))
        if unknown:
            raise ValueError(f"diameters given for classes {unknown} without model points: {sorted(self.model_points)}")
        out = {}
        for class_id, points in self.model_points.items():
            diameter = given.get(class_id)
            if diameter is None:
                diameter = point_set_diameter(points.cpu().numpy())
            if not (math.isfinite(diameter) and diameter > 0):
                raise ValueError(f"the diameter of class {class_id} must be positive metres, got {diameter!r}")
            out[class_id] = float(diameter)
        return out

    def _names_by_class(self, class_names: Optional[Union[Mapping[int, str], Sequence[str]]]) -> Dict[int, str]:
        if class_names is None:
            return {k: f"class_{k}" for k in self.model_points}
        if isinstance(class_names, Mapping):
            return {k: str(class_names.get(k, f"class_{k}")) for k in self.model_points}
        if isinstance(class_names, str) or len(class_names) <= max(self.model_points):
            raise ValueError(
                "class_names as a sequence is indexed by label (entry 0 the background) and needs more than "
                f"{max(self.model_points)} entries, got {class_names!r}"
            )
        return {k: str(class_names[k]) for k in self.model_points}

    def reset(self) -> None:
        """Forget everything accumulated."""
        self._records = []
        self._images_seen = 0

    def update(self, predictions: Sequence[Mapping[str, Tensor]], targets: Sequence[Mapping[str, Tensor]]) -> None:
        """Match and score one batch of images.

        Args:
            predictions (Sequence[dict]): per image, the model's eval output: ``labels [N]``
                int, ``scores [N]``, ``rotations [N, 3, 3]``, ``translations [N, 3]`` (metres);
                other keys (``boxes``, ``masks``, ...) are ignored.
            targets (Sequence[dict]): per image, ``labels [M]``, ``rotations [M, 3, 3]``,
                ``translations [M, 3]`` (metres), optionally ``image_id``.

        Raises:
            ValueError: on missing keys, wrong shapes, a different number of predictions and
                targets, non-finite targets, or a target class without model points. The
                batch is checked whole before anything is recorded.
        """
        self._check_batch(predictions, targets)
        if not targets:
            return
        image_ids = [image_id_of(target, self._images_seen + i) for i, target in enumerate(targets)]
        record, poses = self._match_batch(image_ids, predictions, targets)
        record.update(self._score_matches(record, *poses))
        self._records.append(record)
        self._images_seen += len(targets)

    def _check_batch(self, predictions: Sequence[Mapping[str, Tensor]], targets: Sequence[Mapping[str, Tensor]]) -> None:
        if len(predictions) != len(targets):
            raise ValueError(f"got {len(predictions)} prediction dicts for {len(targets)} targets; one each per image")
        for index, (prediction, target) in enumerate(zip(predictions, targets)):
            check_instances(prediction, _PREDICTION_KEYS, f"predictions[{index}]")
            check_instances(target, _TARGET_KEYS, f"targets[{index}]")
            unknown = sorted(set(target["labels"].tolist()) - set(self.model_points))
            if unknown:
                raise ValueError(
                    f"targets[{index}] has class ids {unknown} without model points; known: {sorted(self.model_points)}"
                )
            if not (torch.isfinite(target["rotations"]).all() and torch.isfinite(target["translations"]).all()):
                raise ValueError(f"targets[{index}] has non-finite rotations or translations")

    def _match_batch(
        self, image_ids: List[int], predictions: Sequence[Mapping[str, Tensor]], targets: Sequence[Mapping[str, Tensor]]
    ) -> Tuple[Dict[str, Tensor], Tuple[Tensor, Tensor, Tensor, Tensor]]:
        """Per ground-truth instance: image id, label, matched prediction, its score; and the matched poses."""
        columns: Dict[str, List[Tensor]] = {key: [] for key in ("image_id", "labels", "matched", "scores")}
        poses: Dict[str, List[Tensor]] = {key: [] for key in ("R_pred", "t_pred", "R_gt", "t_gt")}
        for image_id, prediction, target in zip(image_ids, predictions, targets):
            matched = match_instances(
                prediction["labels"],
                prediction["scores"],
                prediction["translations"],
                target["labels"],
                target["translations"],
                score_threshold=self.score_threshold,
            )
            hit = matched >= 0
            scores = torch.full(matched.shape, math.nan, dtype=torch.float64)
            scores[hit] = prediction["scores"].detach().cpu().to(torch.float64)[matched[hit]]
            columns["image_id"].append(torch.full_like(matched, image_id))
            columns["labels"].append(target["labels"].cpu().to(torch.int64))
            columns["matched"].append(matched)
            columns["scores"].append(scores)
            for key, source, rows in (
                ("R_pred", prediction["rotations"], matched[hit]),
                ("t_pred", prediction["translations"], matched[hit]),
                ("R_gt", target["rotations"], hit),
                ("t_gt", target["translations"], hit),
            ):
                poses[key].append(source.detach()[rows.to(source.device)].to(self.device, self.dtype))
        record = {key: torch.cat(values) for key, values in columns.items()}
        R_pred, t_pred, R_gt, t_gt = (torch.cat(poses[key]) for key in ("R_pred", "t_pred", "R_gt", "t_gt"))
        return record, (R_pred, t_pred, R_gt, t_gt)

    def _score_matches(
        self, record: Dict[str, Tensor], R_pred: Tensor, t_pred: Tensor, R_gt: Tensor, t_gt: Tensor
    ) -> Dict[str, Tensor]:
        """The errors of each ground-truth instance, ``inf`` for a miss; the poses are the matched ones."""
        hit = record["matched"] >= 0
        hit_labels = record["labels"][hit]
        errors = {key: torch.full(hit.shape, math.inf, dtype=torch.float64) for key in _ERROR_KEYS}
        add_s = torch.empty(hit_labels.shape, dtype=torch.float64)
        add_or_add_s = torch.empty_like(add_s)
        for label in hit_labels.unique().tolist():
            rows = (hit_labels == label).nonzero().squeeze(1)
            rows_on_device = rows.to(self.device)
            args = tuple(x[rows_on_device] for x in (R_pred, t_pred, R_gt, t_gt))
            points = self.model_points[label]
            add_s[rows] = add_s_error(*args, points, chunk_size=self.chunk_size).cpu().to(torch.float64)
            if label in self.symmetric_class_ids:
                add_or_add_s[rows] = add_s[rows]
            else:
                add_or_add_s[rows] = add_error(*args, points, chunk_size=self.chunk_size).cpu().to(torch.float64)
        errors["add_s"][hit] = add_s
        errors["add_or_add_s"][hit] = add_or_add_s
        errors["translation_error"][hit] = translation_error(t_pred, t_gt).cpu().to(torch.float64)
        errors["rotation_error"][hit] = rotation_error(R_pred, R_gt).cpu().to(torch.float64)
        return errors

    def instance_errors(self) -> Dict[str, Tensor]:
        """One row per ground-truth instance accumulated so far, as CPU tensors.

        Returns:
            dict[str, Tensor]: ``image_id`` (the target's ``image_id``, else the image's running
            index), ``labels``, ``matched`` (index of the matched prediction in its image, ``-1``
            for a miss), ``scores`` (``NaN`` for a miss) and the errors in metres ``add_s``,
            ``add_or_add_s`` and ``translation_error``, and ``rotation_error`` in degrees
            (``inf`` for a miss).
        """
        if not self._records:
            empty = {key: torch.zeros(0, dtype=torch.int64) for key in ("image_id", "labels", "matched")}
            return {**empty, **{k: torch.zeros(0, dtype=torch.float64) for k in _RECORD_KEYS if k not in empty}}
        return {key: torch.cat([record[key] for record in self._records]) for key in _RECORD_KEYS}

    def synchronize_between_processes(self) -> None:
        """Gather every ``torch.distributed`` process's records into each; a no-op when not distributed."""
        self._records = gather_from_all_processes(self._records)

    def _metrics(
        self, name: str, class_id: Optional[int], symmetric: Optional[bool], rows: Dict[str, Tensor]
    ) -> PoseMetrics:
        diameters = torch.tensor([self.diameters[int(k)] for k in rows["labels"]], dtype=torch.float64)
        hit = rows["matched"] >= 0
        matched_errors = rows["translation_error"][hit]
        matched_rotations = rows["rotation_error"][hit]
        # a miss has inf errors, so it never passes
        close = (rows["rotation_error"] < self.rotation_threshold) & (rows["translation_error"] < self.translation_threshold)
        return PoseMetrics(
            name=name,
            class_id=class_id,
            symmetric=symmetric,
            count=int(rows["labels"].numel()),
            misses=int((rows["matched"] < 0).sum()),
            add_s_auc=vocap_auc(rows["add_s"], self.max_threshold),
            add_or_add_s_auc=vocap_auc(rows["add_or_add_s"], self.max_threshold),
            add_s_accuracy=accuracy_below(rows["add_s"], self.add_s_threshold),
            add_or_add_s_accuracy=accuracy_below(rows["add_or_add_s"], self.diameter_fraction * diameters),
            translation_error=float(matched_errors.mean()) if matched_errors.numel() else math.nan,
            rotation_error=float(matched_rotations.mean()) if matched_rotations.numel() else math.nan,
            rotation_translation_accuracy=float(close.double().mean()) if close.numel() else math.nan,
        )

    def compute(self) -> PoseReport:
        """The per-class table, the pooled row and the mean over classes.

        Only classes with at least one ground-truth instance get a row and enter the mean.

        Raises:
            ValueError: if no ground-truth instance has been accumulated.
        """
        rows = self.instance_errors()
        if rows["labels"].numel() == 0:
            raise ValueError("no ground-truth instances to evaluate: call update() with targets first")
        per_class = []
        for class_id in rows["labels"].unique().tolist():
            of_class = {key: value[rows["labels"] == class_id] for key, value in rows.items()}
            symmetric = class_id in self.symmetric_class_ids
            per_class.append(self._metrics(self.class_names[class_id], class_id, symmetric, of_class))
        pooled = self._metrics("all (pooled)", None, None, rows)

        def class_mean(key: str) -> float:
            values = [getattr(m, key) for m in per_class if not math.isnan(getattr(m, key))]
            return sum(values) / len(values) if values else math.nan

        mean = PoseMetrics(
            name="mean over classes",
            class_id=None,
            symmetric=None,
            count=pooled.count,
            misses=pooled.misses,
            **{key: class_mean(key) for key in (*_SCORES, "translation_error", "rotation_error")},
        )
        return PoseReport(
            per_class=tuple(per_class),
            pooled=pooled,
            class_mean=mean,
            **{name: getattr(self, name) for name in _THRESHOLDS},
        )
