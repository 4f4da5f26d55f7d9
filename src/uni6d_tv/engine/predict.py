"""Pose prediction on RGB-D images: inputs from files, detections to JSON or CSV.

Convention: poses map object to camera, ``x_cam = R x_obj + t``, ``t`` in metres; quaternions
are ``(w, x, y, z)`` with ``w >= 0``; boxes are ``[x1, y1, x2, y2]`` pixels (see
:mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

import csv
import io
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch
from torch import Tensor, nn

from .._temporary_files import write_text_atomically
from ..datasets.files import describe_missing, read_image, read_json
from ..frame import encode_rgbd
from ..geometry import check_intrinsics, rotation_matrix_to_quaternion
from ..tv_tensors import RGBDFrame

__all__ = [
    "parse_intrinsics",
    "read_rgbd",
    "predict",
    "detection_records",
    "write_predictions",
    "PREDICTION_CSV_COLUMNS",
]

PREDICTION_CSV_COLUMNS = (
    ["image", "label", "class", "obj_id", "score", "x1", "y1", "x2", "y2"]
    + [f"r{i}{j}" for i in range(1, 4) for j in range(1, 4)]
    + ["tx", "ty", "tz", "qw", "qx", "qy", "qz"]
)


def parse_intrinsics(value: Union[str, os.PathLike, Sequence[float], Tensor]) -> Tensor:
    """Intrinsics from ``"fx,fy,cx,cy"``, a JSON file, or numbers.

    The JSON file may hold a 3x3 matrix, 9 row-major numbers (BOP's ``cam_K``), an object with
    ``"K"`` or ``"cam_K"`` (either form), or an object with ``fx``, ``fy``, ``cx``, ``cy``.

    Returns:
        Tensor: ``[3, 3]`` float64.

    Raises:
        FileNotFoundError: a path that does not exist.
        ValueError: anything else that is not a valid camera.
    """
    if isinstance(value, os.PathLike) or (isinstance(value, str) and "," not in value):
        path = Path(value)
        if not path.is_file():
            raise FileNotFoundError(f"{describe_missing(path, 'intrinsics file')} (or pass K as fx,fy,cx,cy)")
        return _intrinsics_from_json(read_json(path, "intrinsics file"), str(path))
    if isinstance(value, str):
        try:
            numbers = [float(x) for x in value.split(",")]
        except ValueError:
            numbers = []
        if len(numbers) != 4:
            raise ValueError(f"K must be fx,fy,cx,cy (four numbers) or a JSON file, got {value!r}")
        return _from_four(numbers, value)
    return _intrinsics_from_json(torch.as_tensor(value, dtype=torch.float64).tolist(), "K")


def _from_four(numbers: Sequence[float], where: str) -> Tensor:
    fx, fy, cx, cy = (float(x) for x in numbers)
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)
    try:
        return check_intrinsics(K)
    except ValueError as exc:
        raise ValueError(f"invalid intrinsics in {where}: {exc}") from exc


def _intrinsics_from_json(data: Any, where: str) -> Tensor:
    if isinstance(data, dict):
        for key in ("K", "cam_K"):
            if key in data:
                return _intrinsics_from_json(data[key], f"{where}[{key!r}]")
        if all(k in data for k in ("fx", "fy", "cx", "cy")):
            return _from_four([data[k] for k in ("fx", "fy", "cx", "cy")], where)
        raise ValueError(f"{where} must hold K, cam_K, or fx/fy/cx/cy; found keys {sorted(data)}")
    try:
        K = torch.as_tensor(data, dtype=torch.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where} must be a 3x3 matrix or 9 numbers, got {data!r}") from None
    if K.numel() == 4:
        return _from_four(K.tolist(), where)
    if K.numel() != 9:
        raise ValueError(f"{where} must be a 3x3 matrix or 9 numbers, got {K.numel()} numbers")
    try:
        return check_intrinsics(K.reshape(3, 3))
    except ValueError as exc:
        raise ValueError(f"invalid intrinsics in {where}: {exc}") from exc


def read_rgbd(
    rgb_path: Union[str, os.PathLike],
    depth_path: Union[str, os.PathLike],
    K: Tensor,
    *,
    depth_scale: Optional[float] = None,
) -> RGBDFrame:
    """Read an RGB image and a registered depth image into an ``encode_rgbd`` frame.

    Args:
        rgb_path (str or PathLike): colour image (PNG, JPEG, ...).
        depth_path (str or PathLike): depth image; 16-bit PNGs need ``depth_scale``, float
            images (e.g. EXR, TIFF) are metres.
        K (Tensor): ``[3, 3]`` intrinsics.
        depth_scale (float, optional): metres per depth unit (0.001 for millimetre PNGs).

    Raises:
        FileNotFoundError: a missing image.
        ValueError: an unreadable image, one of more than
            :data:`~uni6d_tv.datasets.files.MAX_IMAGE_PIXELS` pixels (checked in its header,
            before decoding), a colour image that is not 8-bit, a depth image with colour
            channels or 8-bit pixels, sizes that differ, or depth in an implausible unit.
    """
    rgb_path, depth_path = Path(rgb_path), Path(depth_path)
    rgb = read_image(rgb_path, "colour image", color=True)
    depth = read_image(depth_path, "depth image", depth=True)
    if depth.dtype not in (np.float32, np.float64) and depth_scale is None:
        raise ValueError(
            f"depth image {depth_path} has integer pixels ({depth.dtype}): pass the depth scale in metres per "
            "unit (0.001 for millimetre PNGs, 0.0001 for YCB-Video)"
        )
    try:
        raw = depth.astype(np.float64) if depth_scale is not None else depth
        return encode_rgbd(rgb, raw, K, depth_scale=depth_scale)
    except ValueError as exc:
        raise ValueError(f"{rgb_path.name} + {depth_path.name}: {exc}") from exc


@torch.no_grad()
def predict(
    model: nn.Module,
    frames: Sequence[Tensor],
    *,
    device: Union[str, torch.device] = "cpu",
    pose_source: Optional[str] = None,
) -> List[Dict[str, Tensor]]:
    """Run a model in eval mode on frames; outputs come back on the CPU.

    ``pose_source`` (one of ``uni6d_tv.models.POSE_SOURCES``), when given, is set on the model
    first and stays set.
    """
    device = torch.device(device)
    if pose_source is not None:
        model.pose_source = pose_source
    model.eval().to(device)
    outputs = model([f.to(device) for f in frames])
    return [{k: v.detach().cpu() for k, v in out.items()} for out in outputs]


def detection_records(
    prediction: Mapping[str, Tensor],
    *,
    image: str,
    class_names: Optional[Mapping[int, str]] = None,
    obj_ids: Optional[Mapping[int, int]] = None,
    score_threshold: float = 0.0,
) -> List[Dict[str, Any]]:
    """One JSON-ready dict per detection of one image.

    Each has ``image``, ``label``, ``class``, ``obj_id`` (or None), ``score``, ``box``
    ``[x1, y1, x2, y2]`` pixels, ``R`` (3x3, object to camera), ``t`` (metres) and
    ``quaternion`` ``(w, x, y, z)``.
    """
    keep = prediction["scores"] >= score_threshold
    labels = prediction["labels"][keep].tolist()
    rotations = prediction["rotations"][keep].to(torch.float64)
    quaternions = prediction.get("quaternions")
    quaternions = (
        quaternions[keep].to(torch.float64) if quaternions is not None else rotation_matrix_to_quaternion(rotations)
    )
    records = []
    for i, label in enumerate(labels):
        records.append(
            {
                "image": image,
                "label": int(label),
                "class": (class_names or {}).get(label, str(label)),
                "obj_id": None if obj_ids is None else obj_ids.get(label),
                "score": float(prediction["scores"][keep][i]),
                "box": [float(x) for x in prediction["boxes"][keep][i].tolist()],
                "R": rotations[i].tolist(),
                "t": prediction["translations"][keep][i].to(torch.float64).tolist(),
                "quaternion": quaternions[i].tolist(),
            }
        )
    return records


def write_predictions(
    records: Sequence[Mapping[str, Any]], path: Union[str, os.PathLike], *, format: str = "json"
) -> Path:
    """Write detection records as JSON (a list) or CSV (:data:`PREDICTION_CSV_COLUMNS`), atomically."""
    path = Path(path)
    if format == "json":
        # one detection a line: readable, and diff-friendly
        write_text_atomically(path, "[\n" + ",\n".join(json.dumps(r) for r in records) + ("\n" if records else "") + "]\n")
    elif format == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(PREDICTION_CSV_COLUMNS)
        for r in records:
            R = [x for row in r["R"] for x in row]
            writer.writerow(
                [r["image"], r["label"], r["class"], "" if r["obj_id"] is None else r["obj_id"], repr(r["score"])]
                + [repr(x) for x in (*r["box"], *R, *r["t"], *r["quaternion"])]
            )
        write_text_atomically(path, buffer.getvalue())
    else:
        raise ValueError(f"format must be 'json' or 'csv', got {format!r}")
    return path
