"""Pose results in the BOP challenge CSV format, which the BOP toolkit scores.

The file is ``scene_id,im_id,obj_id,score,R,t,time``, one estimate per line after that header:
``R`` is the rotation's 9 values row-major and ``t`` the translation in **millimetres**, each
space-separated, and ``time`` the image's run time in seconds (``-1`` when unknown), the same
for every estimate of one image (the BOP toolkit rejects a file where it is not).

Convention: in the API, translations are metres (converted to and from millimetres only in
the file), and ``x_cam = R x_obj + t`` as everywhere in uni6d_tv (and in BOP).
"""

from __future__ import annotations

import math
import numbers
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Tuple, Union

import torch
from torch import Tensor

from .._temporary_files import write_text_atomically
from ..geometry import ROTATION_TOLERANCE, rotation_error
from ._inputs import check_instances

__all__ = [
    "BOP_RESULTS_HEADER",
    "BopResult",
    "bop_results_filename",
    "bop_results_from_prediction",
    "write_bop_results",
    "read_bop_results",
]

BOP_RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"

# the BOP toolkit splits a results name at the first "_" (method | dataset-split) and then at
# "-" (dataset | split | split type), and the file name at the first "."
_METHOD = re.compile(r"[A-Za-z0-9][A-Za-z0-9-]*")
_DATASET = re.compile(r"[A-Za-z0-9]+")
_SPLIT = re.compile(r"[A-Za-z0-9]+(_[A-Za-z0-9]+)?")


def bop_results_filename(method: str, dataset: str, split: str) -> str:
    """The results file name BOP's toolkit parses: ``METHOD_DATASET-SPLIT[-TYPE].csv``.

    The toolkit reads the method up to the first ``_``, then the dataset, split and split
    type separated by ``-``. A split folder with a type suffix (``test_primesense``,
    ``train_pbr``, ``train_synt``) is therefore written ``test-primesense``, ``train-pbr``,
    ``train-synt``.

    Args:
        method (str): letters, digits and ``-`` (e.g. ``"uni6d"``, ``"uni6d-r18"``).
        dataset (str): letters and digits (e.g. ``"ycbv"``, ``"lmo"``).
        split (str): letters and digits, with at most one ``_`` before a split type.

    Returns:
        str: e.g. ``"uni6d_ycbv-test.csv"``, ``"uni6d_lmo-train-pbr.csv"``.

    Raises:
        ValueError: a part the toolkit would misread (an ``_`` in the method or dataset, a
            ``-`` in the dataset, a ``.``, a path separator, ...), naming it and the rule.
    """
    for what, value, rule, allowed in (
        ("method", method, _METHOD, "letters, digits and '-' (no '_')"),
        ("dataset", dataset, _DATASET, "letters and digits only"),
        ("split", split, _SPLIT, "letters and digits, with at most one '_' before a split type, e.g. test, train_pbr"),
    ):
        if not isinstance(value, str) or rule.fullmatch(value) is None:
            raise ValueError(
                f"BOP results {what} {value!r} breaks BOP's file name rule METHOD_DATASET-SPLIT.csv: the {what} "
                f"must be {allowed}"
            )
    return f"{method}_{dataset}-{split.replace('_', '-')}.csv"


@dataclass(frozen=True)
class BopResult:
    """One pose estimate.

    Attributes:
        scene_id (int): BOP scene id.
        im_id (int): image id within the scene.
        obj_id (int): BOP object id.
        score (float): confidence.
        R (Tensor): ``[3, 3]`` float64 rotation, object to camera (checked: orthonormal with
            det +1 within :data:`uni6d_tv.geometry.ROTATION_TOLERANCE`).
        t (Tensor): ``[3]`` float64 translation, **metres**.
        time (float): the image's run time in seconds, ``-1`` if unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: Tensor
    t: Tensor
    time: float = -1.0

    def __post_init__(self) -> None:
        for name in ("scene_id", "im_id", "obj_id"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
                raise ValueError(f"{name} must be a non-negative int, got {value!r}")
            object.__setattr__(self, name, int(value))
        R = torch.as_tensor(self.R, dtype=torch.float64).detach().cpu()
        t = torch.as_tensor(self.t, dtype=torch.float64).detach().cpu()
        if R.shape != (3, 3) or t.numel() != 3:
            raise ValueError(f"R must be [3, 3] and t [3] (metres), got {tuple(R.shape)} and {tuple(t.shape)}")
        if not (torch.isfinite(R).all() and torch.isfinite(t).all()):
            raise ValueError(f"R and t must be finite, got R={R.tolist()}, t={t.tolist()}")
        error = float(rotation_error(R))
        if not error <= ROTATION_TOLERANCE:
            raise ValueError(
                f"R must be a rotation (R R^T = I and det R = +1 within {ROTATION_TOLERANCE:g}), got {R.tolist()} "
                f"(off by {error:.3g})"
            )
        score, time = float(self.score), float(self.time)
        if not math.isfinite(score):
            raise ValueError(f"score must be finite, got {self.score!r}")
        if not (time == -1 or (math.isfinite(time) and time >= 0)):
            raise ValueError(f"time must be non-negative seconds or -1 (unknown), got {self.time!r}")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t.reshape(3))
        object.__setattr__(self, "score", score)
        object.__setattr__(self, "time", time)


def bop_results_from_prediction(
    prediction: Mapping[str, Tensor],
    *,
    scene_id: int,
    im_id: int,
    time: float = -1.0,
    obj_ids: Optional[Mapping[int, int]] = None,
) -> List[BopResult]:
    """The estimates of one image's model output.

    Args:
        prediction (dict): ``labels [N]``, ``scores [N]``, ``rotations [N, 3, 3]``,
            ``translations [N, 3]`` (metres), as the model returns in eval mode.
        scene_id (int): BOP scene id of the image.
        im_id (int): BOP image id.
        time (float): the image's run time in seconds, ``-1`` if unknown.
        obj_ids (Mapping[int, int], optional): BOP object id of each label; by default the
            label is the object id (BOP ids are 1-based like torchvision labels).

    Returns:
        list[BopResult]: one per predicted instance; labels missing from ``obj_ids`` raise.
    """
    check_instances(prediction, ("labels", "scores", "rotations", "translations"), "prediction")
    labels = prediction["labels"].tolist()
    R, t = prediction["rotations"], prediction["translations"]
    if obj_ids is not None:
        unknown = sorted(set(labels) - set(obj_ids))
        if unknown:
            raise ValueError(f"labels {unknown} have no BOP object id in obj_ids {dict(obj_ids)}")
    scores = prediction["scores"].tolist()
    return [
        BopResult(scene_id, im_id, obj_ids[label] if obj_ids is not None else int(label), scores[i], R[i], t[i], time)
        for i, label in enumerate(labels)
    ]


def _numbers(values: Tensor) -> str:
    # repr of a float64 round-trips exactly
    return " ".join(repr(float(v)) for v in values.flatten().tolist())


def write_bop_results(path: Union[str, os.PathLike], results: Iterable[BopResult]) -> Path:
    """Write estimates as a BOP results CSV, atomically (a temporary file renamed into place).

    The BOP toolkit wants the file named ``METHOD_DATASET-SPLIT.csv`` (e.g.
    ``uni6d_ycbv-test.csv``): :func:`bop_results_filename` makes that name. It also rejects a
    file without estimates, which this writes when ``results`` is empty: check first.

    Raises:
        TypeError: if an entry is not a :class:`BopResult`.
        ValueError: if the estimates of one image have different times.
        FileNotFoundError: if the parent folder does not exist.
    """
    path = Path(path)
    results = list(results)
    times: Dict[Tuple[int, int], float] = {}
    lines = [BOP_RESULTS_HEADER]
    for result in results:
        if not isinstance(result, BopResult):
            raise TypeError(f"results must be BopResult entries, got {type(result).__name__}")
        image = (result.scene_id, result.im_id)
        if times.setdefault(image, result.time) != result.time:
            raise ValueError(
                f"scene {image[0]} image {image[1]} has estimates with times {times[image]} and {result.time}; "
                "BOP needs one run time per image"
            )
        lines.append(
            f"{result.scene_id},{result.im_id},{result.obj_id},{result.score!r},"
            f"{_numbers(result.R)},{_numbers(result.t * 1000.0)},{result.time!r}"
        )
    return write_text_atomically(path, "\n".join(lines) + "\n", what="BOP results")


def read_bop_results(path: Union[str, os.PathLike]) -> List[BopResult]:
    """Read a BOP results CSV (translations back to metres).

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: on a wrong header or a malformed line (its number is named).
    """
    from ..datasets.files import describe_missing

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(describe_missing(path, "BOP results file"))
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise ValueError(
            f"{path} is not a BOP results CSV: not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from None
    if not lines or lines[0].strip() != BOP_RESULTS_HEADER:
        raise ValueError(f"{path} is not a BOP results CSV: the header must be {BOP_RESULTS_HEADER!r}")
    results = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        fields = line.split(",")
        try:
            if len(fields) != 7:
                raise ValueError(f"expected 7 comma-separated fields, got {len(fields)}")
            R = torch.tensor([float(v) for v in fields[4].split()], dtype=torch.float64)
            t = torch.tensor([float(v) for v in fields[5].split()], dtype=torch.float64)
            if R.numel() != 9 or t.numel() != 3:
                raise ValueError(f"R needs 9 values and t 3, got {R.numel()} and {t.numel()}")
            results.append(
                BopResult(
                    scene_id=int(fields[0]),
                    im_id=int(fields[1]),
                    obj_id=int(fields[2]),
                    score=float(fields[3]),
                    R=R.reshape(3, 3),
                    t=t / 1000.0,
                    time=float(fields[6]),
                )
            )
        except ValueError as error:
            raise ValueError(f"{path} line {number} is malformed ({error}): {line!r}") from error
    return results
