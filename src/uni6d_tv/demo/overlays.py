"""The demo's pictures: ground truth, model and baseline side by side (:func:`write_overlays`).

Convention: ``x_cam = R x_obj + t``, metres; pixel ``(u, v) = (column, row)`` with integer
pixel centres (see :mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from ..overlay import draw_poses, frame_rgb, intrinsics_from_frame, save_png, side_by_side, titled_panel
from .baseline import MeanPoseBaseline
from .dataset import InMemoryDataset

__all__ = ["write_overlays"]


def _ground_truth_prediction(target: Mapping[str, Tensor]) -> Dict[str, Tensor]:
    """A target in the shape of a prediction (score 1), so it is drawn like one."""
    return {
        "boxes": target["boxes"].as_subclass(Tensor),
        "labels": target["labels"],
        "scores": torch.ones(target["labels"].shape),
        "masks": target["masks"].as_subclass(Tensor).to(torch.float32),
        "rotations": target["rotations"],
        "translations": target["translations"],
    }


def _upscaled(image: Tensor, prediction: Mapping[str, Tensor], K: Tensor, scale: int):
    """An image, its detections and its intrinsics, ``scale`` times larger, so captions stay readable.

    Convention: pixel centres are integers, so ``u' = scale (u + 0.5) - 0.5``: the focal lengths
    and the skew scale, and ``c' = scale (c + 0.5) - 0.5``; boxes span pixel edges and just scale.
    """
    if scale == 1:
        return image, prediction, K
    K = K.clone()
    K[:2, :2] *= scale
    K[:2, 2] = scale * (K[:2, 2] + 0.5) - 0.5
    big = F.interpolate(image[None].float(), scale_factor=scale, mode="nearest")[0].to(torch.uint8)
    out = {**prediction, "boxes": prediction["boxes"] * scale}
    if "masks" in prediction:
        masks = prediction["masks"].float()
        flat = masks.reshape(-1, 1, *masks.shape[-2:])
        out["masks"] = F.interpolate(flat, scale_factor=scale, mode="nearest").reshape(*masks.shape[:-2], *big.shape[-2:])
    return big, out, K


def write_overlays(
    folder: Path,
    test_data: InMemoryDataset,
    outputs: Sequence[Mapping[str, Tensor]],
    baseline: MeanPoseBaseline,
    eval_points: Mapping[int, Tensor],
    class_names: Mapping[int, str],
    count: int,
    *,
    pose_source: Optional[str] = None,
    name: str = "test",
) -> List[Path]:
    """PNGs of test images: ground truth | model | baseline, each titled, with masks and 3D boxes
    in one colour per class in every panel.

    Images under 320 pixels high are drawn twice their size. ``pose_source`` names where the
    model's poses came from in its panel's title (``"Uni6D (<pose source>)"``); the files are
    ``<name>_<index>.png``.
    """
    folder.mkdir(parents=True, exist_ok=True)
    model_title = "Uni6D" if pose_source is None else f"Uni6D ({pose_source})"
    written = []
    for index, output in enumerate(outputs[:count]):
        frame, target = test_data[index]
        K = intrinsics_from_frame(frame)
        scale = 2 if frame.shape[-2] < 320 else 1
        panels = []
        for title, prediction, is_truth in (
            ("ground truth", _ground_truth_prediction(target), True),
            (model_title, output, False),
            ("baseline (mean pose)", baseline(output, K), False),
        ):
            image, prediction, K_drawn = _upscaled(frame_rgb(frame), prediction, K, scale)
            drawn = draw_poses(image, prediction, K_drawn, object_points=eval_points, class_names=class_names,
                               style="box", score_threshold=0.0 if is_truth else 0.5, show_scores=not is_truth)  # fmt: skip
            panels.append(titled_panel(drawn, title))
        written.append(save_png(side_by_side(panels), folder / f"{name}_{index:04d}.png"))
    return written
