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
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Dict, List, Optional, Tuple, Union

__all__ = ["PoseMetrics", "PoseReport"]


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
        rotation_error (float): mean rotation error of the matched instances, degrees, not
            symmetry-aware (``NaN`` without any).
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


_SCORES = ("add_s_auc", "add_or_add_s_auc", "add_s_accuracy", "add_or_add_s_accuracy")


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
    """

    per_class: Tuple[PoseMetrics, ...]
    pooled: PoseMetrics
    class_mean: PoseMetrics
    max_threshold: float
    add_s_threshold: float
    diameter_fraction: float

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
        path = Path(path)
        if not path.parent.is_dir():
            raise FileNotFoundError(f"cannot write the metrics CSV {path}: folder {path.parent} does not exist")
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=[f.name for f in fields(PoseMetrics)], lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.as_dicts())
        descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(descriptor, "w", newline="") as handle:
                handle.write(buffer.getvalue())
            os.replace(temporary, path)
        except BaseException:
            os.unlink(temporary)
            raise
        return path

    def _table(self) -> Tuple[List[str], List[List[str]]]:
        header = [
            "object",
            "count",
            "misses",
            "ADD-S AUC",
            "ADD(S) AUC",
            f"ADD-S<{100 * self.add_s_threshold:g}cm",
            f"ADD(S)<{self.diameter_fraction:g}d",
            "t err (cm)",
            "R err (deg)",
        ]
        body = []
        for row in self.rows():
            name = f"{row.name}*" if row.symmetric else row.name
            scores = [_percent(getattr(row, key)) for key in _SCORES]
            angle = "-" if math.isnan(row.rotation_error) else f"{row.rotation_error:.1f}"
            body.append([name, str(row.count), str(row.misses), *scores, _centimetres(row.translation_error), angle])
        return header, body

    def to_markdown(self) -> str:
        """A Markdown table, scores in percent; ``*`` marks the symmetric classes."""
        header, body = self._table()
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] + [" ---: "] * (len(header) - 1)) + "|"]
        lines += ["| " + " | ".join(cells) + " |" for cells in body]
        return "\n".join(lines) + "\n"

    def to_text(self) -> str:
        """A fixed-width text table, scores in percent; ``*`` marks the symmetric classes."""
        header, body = self._table()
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
