"""A trivial pose estimator for the demo to beat: :class:`MeanPoseBaseline` (and :func:`chordal_mean_rotation`).

Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``; pixel ``(u, v) = (column,
row)`` with integer pixel centres (see :mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Iterable, Mapping

import torch
from torch import Tensor

from ..geometry import backproject

__all__ = ["chordal_mean_rotation", "MeanPoseBaseline"]


def chordal_mean_rotation(rotations: Tensor) -> Tensor:
    """The chordal L2 mean of rotations: their arithmetic mean projected back onto SO(3).

    The rotation nearest (in Frobenius norm) to ``mean(R_i)`` is ``U diag(1, 1, det(U V^T)) V^T``
    of its SVD ``U S V^T``; it minimises ``sum_i ||R - R_i||_F^2`` over rotations.

    Args:
        rotations (Tensor): ``[N, 3, 3]`` rotations, ``N >= 1``.

    Returns:
        Tensor: ``[3, 3]`` rotation (float64).
    """
    if rotations.ndim != 3 or rotations.shape[1:] != (3, 3) or rotations.shape[0] == 0:
        raise ValueError(f"rotations must be a non-empty [N, 3, 3] tensor, got shape {tuple(rotations.shape)}")
    U, _, Vh = torch.linalg.svd(rotations.to(torch.float64).mean(dim=0))
    D = torch.diag(torch.tensor([1.0, 1.0, float(torch.linalg.det(U @ Vh).sign())], dtype=torch.float64))
    return U @ D @ Vh


@dataclass
class MeanPoseBaseline:
    """A trivial pose estimator: each class's mean training pose, placed at a detected box.

    For a detection of class ``c`` with box centre ``(u, v)``, the rotation is the chordal mean
    of the training rotations of ``c`` (:func:`chordal_mean_rotation`) and the translation is
    the point on the camera ray through ``(u, v)`` at the mean training depth ``t_z`` of ``c``.
    Classes without training instances get the mean over all instances.

    Convention: ``x_cam = R x_obj + t``, metres; a box ``[x1, y1, x2, y2]`` spans pixel edges, so
    its centre in pixel-centre coordinates is ``((x1 + x2) / 2 - 0.5, (y1 + y2) / 2 - 0.5)``.

    Attributes:
        rotations (dict[int, Tensor]): ``[3, 3]`` mean rotation per label.
        depths (dict[int, float]): mean depth ``t_z`` per label, metres.
        default_rotation (Tensor): ``[3, 3]`` mean over every instance.
        default_depth (float): mean ``t_z`` over every instance.
    """

    rotations: Dict[int, Tensor]
    depths: Dict[int, float]
    default_rotation: Tensor
    default_depth: float

    @classmethod
    def fit(cls, targets: Iterable[Mapping[str, Tensor]]) -> "MeanPoseBaseline":
        """Estimate the per-class mean poses from training targets (``labels``, ``rotations``, ``translations``).

        Raises:
            ValueError: if the targets hold no instance.
        """
        labels, rotations, translations = [], [], []
        for target in targets:
            labels.append(target["labels"].reshape(-1))
            rotations.append(target["rotations"].reshape(-1, 3, 3).to(torch.float64))
            translations.append(target["translations"].reshape(-1, 3).to(torch.float64))
        labels, rotations, translations = torch.cat(labels), torch.cat(rotations), torch.cat(translations)
        if labels.numel() == 0:
            raise ValueError("MeanPoseBaseline.fit needs training targets with at least one instance")
        per_class = {int(c): labels == c for c in labels.unique().tolist()}
        return cls(
            rotations={c: chordal_mean_rotation(rotations[m]) for c, m in per_class.items()},
            depths={c: float(translations[m, 2].mean()) for c, m in per_class.items()},
            default_rotation=chordal_mean_rotation(rotations),
            default_depth=float(translations[:, 2].mean()),
        )

    def __call__(self, prediction: Mapping[str, Tensor], K: Tensor) -> Dict[str, Tensor]:
        """The prediction with its poses replaced by the baseline's.

        Args:
            prediction (dict): one image's detections with ``boxes [N, 4]`` and ``labels [N]``.
            K (Tensor): ``[3, 3]`` intrinsics of the image.

        Returns:
            dict: a copy of ``prediction`` with ``rotations [N, 3, 3]`` and ``translations [N, 3]``
            (float32) from the baseline.
        """
        boxes = prediction["boxes"].detach().to(torch.float64)
        labels = prediction["labels"].tolist()
        centre = (boxes[:, :2] + boxes[:, 2:]) / 2 - 0.5
        depth = torch.tensor([self.depths.get(c, self.default_depth) for c in labels], dtype=torch.float64)
        # one "image" of N x 1 pixels: backproject takes [..., H, W] maps
        points = backproject(depth[:, None], centre[:, :1], centre[:, 1:], K.to(torch.float64))
        translations = points[:, :, 0].T.reshape(-1, 3)
        rotations = [self.rotations.get(c, self.default_rotation) for c in labels]
        rotations = torch.stack(rotations) if rotations else torch.zeros(0, 3, 3, dtype=torch.float64)
        return {**prediction, "rotations": rotations.to(torch.float32), "translations": translations.to(torch.float32)}
