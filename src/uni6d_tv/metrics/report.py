"""The per-object pose metrics table: rows as dataclasses, dicts, CSV, Markdown and text.

All scores are fractions in ``[0, 1]`` in the dataclasses, dicts and CSV; the Markdown and
text tables print them times 100, as papers do. Lengths are metres in the data and
centimetres in the printed tables.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

from .._temporary_files import write_text_atomically

__all__ = ["METRIC_SETS", "PoseMetrics", "PoseReport"]


@dataclass(frozen=True)
class PoseMetrics:
    """The scores of one class, or of a summary over classes (``class_id`` is ``None``).

    Attributes:
        name (str): the class name, or ``"all (pooled)"`` / ``"mean over classes"``.
        class_id (int, optional): the label; ``None`` for the summary rows.
        symmetric (bool, optional): whether ADD(S) used ADD-S for the class; ``None`` in summaries.
        count (int): ground-truth instances.
        misses (int): ground-truth instances no prediction was matched to.
        add_s_auc (float): YCB-Video AUC of ADD-S.
        add_or_add_s_auc (float): YCB-Video AUC of ADD(S).
        add_s_accuracy (float): fraction with ADD-S below the report's ``add_s_threshold``.
        add_or_add_s_accuracy (float): fraction with ADD(S) below ``diameter_fraction`` times
            the class diameter (LineMOD's ADD(-S) accuracy).
        translation_error (float): mean translation error of the matched instances, metres
            (``NaN`` without any).
        rotation_error (float): mean rotation error of the matched instances, **degrees**
            (``NaN`` without any).
        rotation_translation_accuracy (float): fraction with a rotation error below the
            report's ``rotation_threshold`` (degrees) and a translation error below its
            ``translation_threshold`` (metres): the "5 deg, 5 cm" accuracy.
    """

    name: str
    class_id: Optional[int]
    symmetric: Optional[bool]
    count: int
    misses: int
    add_s_auc: float
    add_or_add_s_auc: float
    add_s_accuracy: float
    add_or_add_s_accuracy: float
    translation_error: float
    rotation_error: float = math.nan
    rotation_translation_accuracy: float = math.nan


_SCORES = ("add_s_auc", "add_or_add_s_auc", "add_s_accuracy", "add_or_add_s_accuracy", "rotation_translation_accuracy")
#: The sets of scores ``--metrics`` chooses: the table columns each one shows.
METRIC_SETS = {
    "ycbv": ("add_s_auc", "add_or_add_s_auc", "add_s_accuracy"),
    "linemod": ("add_or_add_s_accuracy",),
    "bop": (),
}


@dataclass(frozen=True)
class PoseReport:
    """What :class:`~uni6d_tv.metrics.PoseEvaluator` computes: one row per class and two summaries.

    Attributes:
        per_class (tuple[PoseMetrics, ...]): one row per evaluated class, by class id.
        pooled (PoseMetrics): every instance of every class in one pool; the numbers papers report.
        class_mean (PoseMetrics): the mean of the per-class rows over classes with instances.
        max_threshold (float): end of the AUC threshold sweep, metres.
        add_s_threshold (float): the ADD-S accuracy threshold, metres.
        diameter_fraction (float): the ADD(S) accuracy threshold as a fraction of the diameter.
        rotation_threshold (float): degrees, and translation_threshold (float): metres, of the
            rotation-translation accuracy.
    """

    per_class: Tuple[PoseMetrics, ...]
    pooled: PoseMetrics
    class_mean: PoseMetrics
    max_threshold: float
    add_s_threshold: float
    diameter_fraction: float
    rotation_threshold: float = 5.0
    translation_threshold: float = 0.05

    def rows(self) -> List[PoseMetrics]:
        """The per-class rows, then the pooled row, then the class-mean row."""
        return [*self.per_class, self.pooled, self.class_mean]

    def as_dicts(self) -> List[Dict[str, Union[str, int, float, bool, None]]]:
        """:meth:`rows` as plain dicts (JSON-ready except for ``NaN``)."""
        return [asdict(row) for row in self.rows()]

    def summary(self) -> Dict[str, float]:
        """The headline numbers, flat, for a training log."""
        out = {key: getattr(self.pooled, key) for key in _SCORES}
        out.update({f"{key}_class_mean": getattr(self.class_mean, key) for key in _SCORES})
        out["translation_error"] = self.pooled.translation_error
        out["rotation_error"] = self.pooled.rotation_error
        return out

    def to_csv(self, path: Union[str, os.PathLike]) -> Path:
        """Write :meth:`as_dicts` as CSV, atomically (a temporary file renamed into place).

        Raises:
            FileNotFoundError: if the parent folder does not exist.
        """
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=[f.name for f in fields(PoseMetrics)], lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.as_dicts())
        return write_text_atomically(path, buffer.getvalue(), what="metrics CSV")

    def _table(self, metric_sets: Sequence[str]) -> Tuple[List[str], List[List[str]]]:
        unknown = sorted(set(metric_sets) - set(METRIC_SETS))
        if unknown:
            raise ValueError(f"unknown metric sets {unknown}; choose from {sorted(METRIC_SETS)}")
        shown = [key for name in METRIC_SETS for key in METRIC_SETS[name] if name in metric_sets]
        titles = {
            "add_s_auc": "ADD-S AUC",
            "add_or_add_s_auc": "ADD(S) AUC",
            "add_s_accuracy": f"ADD-S<{100 * self.add_s_threshold:g}cm",
            "add_or_add_s_accuracy": f"ADD(S)<{self.diameter_fraction:g}d",
        }
        accuracy = f"{self.rotation_threshold:g}deg{100 * self.translation_threshold:g}cm"
        header = ["object", "count", "misses", *(titles[key] for key in shown), accuracy, "t err (cm)", "R err (deg)"]
        body = []
        for row in self.rows():
            name = f"{row.name}*" if row.symmetric else row.name
            scores = [_percent(getattr(row, key)) for key in (*shown, "rotation_translation_accuracy")]
            errors = [_centimetres(row.translation_error), _degrees(row.rotation_error)]
            body.append([name, str(row.count), str(row.misses), *scores, *errors])
        return header, body

    def to_markdown(self, metric_sets: Sequence[str] = ("ycbv", "linemod")) -> str:
        """A Markdown table, scores in percent; ``*`` marks the symmetric classes.

        Args:
            metric_sets (Sequence[str]): the columns to show, by :data:`METRIC_SETS` name;
                the rotation-translation accuracy and the mean errors are always shown.
        """
        header, body = self._table(metric_sets)
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] + [" ---: "] * (len(header) - 1)) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
        return "\n".join(lines) + "\n"

    def to_text(self, metric_sets: Sequence[str] = ("ycbv", "linemod")) -> str:
        """A fixed-width text table, scores in percent; ``*`` marks the symmetric classes.

        Args:
            metric_sets (Sequence[str]): the columns to show, as for :meth:`to_markdown`.
        """
        header, body = self._table(metric_sets)
        widths = [max(len(cells[i]) for cells in [header, *body]) for i in range(len(header))]

        def line(cells: List[str]) -> str:
            return "  ".join([cells[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(cells[1:], widths[1:])])

        rule = "-" * len(line(header))
        per_class = [line(cells) for cells in body[: len(self.per_class)]]
        summaries = [line(cells) for cells in body[len(self.per_class) :]]
        return "\n".join([line(header), rule, *per_class, rule, *summaries]) + "\n"

    def __str__(self) -> str:
        return self.to_text()


def _percent(value: float) -> str:
    return "-" if math.isnan(value) else f"{100 * value:.2f}"


def _centimetres(metres: float) -> str:
    return "-" if math.isnan(metres) else f"{100 * metres:.2f}"


def _degrees(degrees: float) -> str:
    return "-" if math.isnan(degrees) else f"{degrees:.2f}"
