"""The BOP score's recalls and Average Recall, and the tables that hold them.

As the BOP toolkit's ``pose_matching.py`` and ``score.py``: given the errors of each image's
evaluated estimates to its instances (:class:`~uni6d_tv.metrics.BopScorer` computes them),
:func:`_average_recalls` matches estimates to targets at every threshold of correctness and
counts the recall; ``AR_e`` is the recall averaged over the thresholds of error ``e``, and
``AR`` the mean of the three. :class:`BopScores` holds the result, per object and pooled.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from .._temporary_files import write_text_atomically
from .bop_errors import _TENTHS, BOP_ERROR_TYPES
from .report import _percent

__all__ = [
    "BOP_VSD_THRESHOLDS",
    "BOP_MSSD_THRESHOLDS",
    "BOP_MSPD_THRESHOLDS",
    "BOP_MSPD_REFERENCE_WIDTH",
    "BopObjectScores",
    "BopScores",
]

#: Thresholds of correctness of the VSD error (a fraction, unitless).
BOP_VSD_THRESHOLDS = _TENTHS
#: Thresholds of correctness of MSSD, **fractions of the object diameter**.
BOP_MSSD_THRESHOLDS = _TENTHS
#: Thresholds of correctness of MSPD, **pixels of a 640 px wide image**.
BOP_MSPD_THRESHOLDS = tuple(float(5 * k) for k in range(1, 11))
#: The image width the MSPD thresholds are given for.
BOP_MSPD_REFERENCE_WIDTH = 640


@dataclass(frozen=True)
class BopObjectScores:
    """The BOP scores of one object, or of all pooled (``obj_id`` is ``None``).

    Attributes:
        name (str): the object name, or ``"all (pooled)"``.
        obj_id (int, optional): the BOP object id.
        targets (int): target instances.
        ar_vsd, ar_mssd, ar_mspd (float): the average recalls in ``[0, 1]``; ``NaN`` for an
            error that was not computed (or without targets).
        ar (float): their mean, ``NaN`` unless all three were computed.
    """

    name: str
    obj_id: Optional[int]
    targets: int
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float
    ar: float


@dataclass(frozen=True)
class BopScores:
    """What :meth:`~uni6d_tv.metrics.BopScorer.score` computes.

    Attributes:
        per_object (tuple[BopObjectScores, ...]): one row per object with targets, by id.
        overall (BopObjectScores): all targets pooled; the numbers the BOP leaderboard shows.
        recalls (dict[str, tuple[float, ...]]): the pooled recall at each threshold (VSD: each
            ``tau`` for each threshold, ``tau``-major).
        models (str): which model folder the errors were computed on (``"models_eval"``, ...).
    """

    per_object: Tuple[BopObjectScores, ...]
    overall: BopObjectScores
    recalls: Mapping[str, Tuple[float, ...]]
    models: str = ""

    def rows(self) -> List[BopObjectScores]:
        """The per-object rows, then the pooled row."""
        return [*self.per_object, self.overall]

    def as_dicts(self) -> List[Dict[str, Any]]:
        """:meth:`rows` as plain dicts."""
        return [asdict(row) for row in self.rows()]

    def summary(self) -> Dict[str, float]:
        """``bop_ar``, ``bop_ar_vsd``, ``bop_ar_mssd``, ``bop_ar_mspd`` (pooled), flat."""
        return {f"bop_{key}": getattr(self.overall, key) for key in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")}

    def as_json(self) -> Dict[str, Any]:
        """The models, the pooled summary, the per-object rows and the recalls; ``NaN`` as ``None``."""

        def finite(value: Any) -> Any:
            return None if isinstance(value, float) and not math.isfinite(value) else value

        return {
            "models": self.models,
            **{key: finite(value) for key, value in self.summary().items()},
            "per_object": [{k: finite(v) for k, v in row.items()} for row in self.as_dicts()],
            "recalls": {error: list(values) for error, values in self.recalls.items()},
        }

    def to_csv(self, path: Union[str, Path]) -> Path:
        """Write :meth:`as_dicts` as CSV, atomically."""
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=[f.name for f in fields(BopObjectScores)], lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.as_dicts())
        return write_text_atomically(path, buffer.getvalue(), what="BOP scores CSV")

    def _table(self) -> Tuple[List[str], List[List[str]]]:
        header = ["object", "targets", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR"]
        body = [
            [row.name, str(row.targets), *(_percent(getattr(row, k)) for k in ("ar_vsd", "ar_mssd", "ar_mspd", "ar"))]
            for row in self.rows()
        ]
        return header, body

    def to_markdown(self) -> str:
        """A Markdown table, recalls in percent."""
        header, body = self._table()
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] + [" ---: "] * (len(header) - 1)) + "|"]
        return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body]) + "\n"

    def to_text(self) -> str:
        """A fixed-width text table, recalls in percent, and the models used."""
        header, body = self._table()
        widths = [max(len(cells[i]) for cells in [header, *body]) for i in range(len(header))]

        def line(cells: List[str]) -> str:
            return "  ".join([cells[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(cells[1:], widths[1:])])

        rule = "-" * len(line(header))
        title = "BOP 2019 average recall (%)" + (f", errors on {self.models}/" if self.models else "")
        return "\n".join([title, line(header), rule, *map(line, body[:-1]), rule, line(body[-1])]) + "\n"

    def __str__(self) -> str:
        return self.to_text()


@dataclass
class _ImageObjectErrors:
    """The evaluated estimates of one object in one image and their errors to its instances."""

    obj_id: int
    valid: np.ndarray  # [G] bool: which instances of the object are targets
    errors: Dict[str, np.ndarray]  # type -> [E, G, K] normalised errors, estimates by decreasing score


def _matched_count(errors: np.ndarray, valid: np.ndarray, threshold: float) -> int:
    """Targets matched by the greedy BOP matching of ``[E, G]`` errors (estimates by score)."""
    free = valid.copy()
    matched = 0
    for row in errors:
        candidates = np.where(free & (row < threshold), row, np.inf)
        if candidates.size and np.isfinite(candidates.min()):
            free[int(np.argmin(candidates))] = False
            matched += 1
    return matched


def _average_recalls(
    groups: Sequence[_ImageObjectErrors],
    thresholds: Mapping[str, np.ndarray],
    *,
    vsd_taus: int,
    names: Mapping[int, str],
    models_name: str = "",
) -> BopScores:
    """Match and count: the recalls and average recalls of the errors in ``groups``.

    Args:
        groups (Sequence[_ImageObjectErrors]): every image's errors, by object; at least one
            of them holds a target instance.
        thresholds (Mapping[str, ndarray]): the thresholds of correctness of each error
            computed, in the order of :data:`BOP_ERROR_TYPES`.
        vsd_taus (int): the number of VSD misalignment tolerances (the ``K`` of VSD's errors).
        names (Mapping[int, str]): object names by id; ``obj_NNNNNN`` for an id without one.
        models_name (str): the model folder the errors were computed on.
    """
    obj_ids = sorted({g.obj_id for g in groups if g.valid.any()})
    targets = {obj_id: int(sum(g.valid.sum() for g in groups if g.obj_id == obj_id)) for obj_id in obj_ids}
    recalls: Dict[str, Tuple[float, ...]] = {}
    object_ar: Dict[str, Dict[int, float]] = {}
    for error, error_thresholds in thresholds.items():
        settings = [(k, th) for k in range(vsd_taus if error == "vsd" else 1) for th in error_thresholds]
        matched = np.zeros((len(settings), len(obj_ids)))
        for group in groups:
            if group.obj_id not in targets or error not in group.errors:
                continue
            column = obj_ids.index(group.obj_id)
            values = group.errors[error]
            if values.shape[:2] == (1, 1):  # the common case, one estimate of one instance: no matching
                passed = values[0, 0][[k for k, _ in settings]] < np.array([th for _, th in settings])
                matched[:, column] += passed & group.valid[0]
                continue
            for s, (k, threshold) in enumerate(settings):
                matched[s, column] += _matched_count(values[:, :, k], group.valid, threshold)
        counts = np.array([targets[i] for i in obj_ids], dtype=np.float64)
        recalls[error] = tuple(float(v) for v in matched.sum(axis=1) / counts.sum())
        object_ar[error] = dict(zip(obj_ids, (matched / counts).mean(axis=0).tolist()))

    def row(name: str, obj_id: Optional[int], count: int, ar: Dict[str, float]) -> BopObjectScores:
        values = {e: ar.get(e, math.nan) for e in BOP_ERROR_TYPES}
        mean = sum(values.values()) / 3 if all(e in ar for e in BOP_ERROR_TYPES) else math.nan
        return BopObjectScores(name, obj_id, count, values["vsd"], values["mssd"], values["mspd"], mean)

    per_object = tuple(
        row(
            names.get(obj_id, f"obj_{obj_id:06d}"),
            obj_id,
            targets[obj_id],
            {e: object_ar[e][obj_id] for e in thresholds},
        )
        for obj_id in obj_ids
    )
    overall = row("all (pooled)", None, sum(targets.values()), {e: float(np.mean(recalls[e])) for e in thresholds})
    return BopScores(per_object=per_object, overall=overall, recalls=recalls, models=models_name)
