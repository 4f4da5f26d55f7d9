"""Uni6D's two pose losses and the RoI-grid targets of the abc head.

:func:`loss_rt` is the RT head's ADD / ADD-S loss, :func:`loss_abc` the abc head's L1 loss on
object coordinates that :func:`project_obj_coords_on_boxes` crops onto each RoI's grid, as
torchvision's ``project_masks_on_boxes`` does for the mask head.

Convention: poses map object to camera, ``x_cam = R x_obj + t``, with ``t`` in metres in the
OpenCV camera frame; object coordinates and model points are ``x_obj`` in metres in the
object's model frame.
"""

from typing import Optional, Sequence, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torchvision.ops import roi_align

from ..geometry import transform_points

__all__ = ["loss_rt", "loss_abc", "project_obj_coords_on_boxes"]


def _zero_loss(*predictions: Tensor) -> Tensor:
    """A zero that is still connected to the graph, so backward reaches every head."""
    return sum(p.sum() for p in predictions) * 0.0


def loss_rt(
    rotations: Tensor,
    translations: Tensor,
    gt_rotations: Tensor,
    gt_translations: Tensor,
    model_points: Tensor,
    symmetric: Optional[Tensor] = None,
) -> Tensor:
    """The RT head's loss: ADD, or ADD-S for symmetric objects, averaged over RoIs.

    ADD is the mean distance between the model points under the predicted and the true pose,
    ``mean_p ||(R p + t) - (R_gt p + t_gt)||``. ADD-S, for objects whose symmetries make
    several poses equally right, is the mean distance from each truly placed point to the
    nearest predicted one, ``mean_p min_q ||(R_gt p + t_gt) - (R q + t)||``.

    Args:
        rotations (Tensor): ``[K, 3, 3]`` predicted rotations.
        translations (Tensor): ``[K, 3]`` predicted translations (metres).
        gt_rotations (Tensor): ``[K, 3, 3]`` true rotations.
        gt_translations (Tensor): ``[K, 3]`` true translations (metres).
        model_points (Tensor): ``[K, P, 3]`` each RoI's object model points (metres, model frame).
        symmetric (Tensor, optional): ``[K]`` bool, True where ADD-S is used; default all False.

    Returns:
        Tensor: scalar loss in metres; 0 (connected to the graph) when ``K == 0``.
    """
    num_rois = rotations.shape[0]
    if rotations.shape != (num_rois, 3, 3) or translations.shape != (num_rois, 3):
        raise ValueError(
            f"expected rotations [K, 3, 3] and translations [K, 3], got {tuple(rotations.shape)} and "
            f"{tuple(translations.shape)}"
        )
    if model_points.ndim != 3 or model_points.shape[0] != num_rois or model_points.shape[-1] != 3:
        raise ValueError(f"model_points must be [K={num_rois}, P, 3], got {tuple(model_points.shape)}")
    if num_rois == 0:
        return _zero_loss(rotations, translations)
    if symmetric is None:
        symmetric = torch.zeros(num_rois, dtype=torch.bool, device=rotations.device)
    predicted = transform_points(rotations, translations, model_points)
    true = transform_points(gt_rotations.to(rotations), gt_translations.to(translations), model_points)
    distances = (predicted - true).norm(dim=-1).mean(dim=-1)
    if symmetric.any():
        index = torch.where(symmetric)[0]
        true_sym, predicted_sym = true[index], predicted[index]
        # only the nearest point's distance carries a gradient, so the [S, P, P] distances are
        # found without autograd (exact, non-matmul cdist: zero distances stay exact) and the
        # nearest points' distances recomputed with it; cdist's backward would cost more
        with torch.no_grad():
            nearest = torch.cdist(true_sym, predicted_sym, compute_mode="donot_use_mm_for_euclid_dist").argmin(dim=-1)
        matched = predicted_sym.gather(1, nearest[..., None].expand(-1, -1, 3))
        distances = distances.index_put((index,), (true_sym - matched).norm(dim=-1).mean(dim=-1))
    return distances.mean()


def project_obj_coords_on_boxes(
    obj_coords: Tensor, gt_masks: Tensor, boxes: Tensor, matched_idxs: Tensor, M: int
) -> Tuple[Tensor, Tensor]:
    """Crop and resize one image's object-coordinate map to RoI grids, one instance per RoI.

    Like torchvision's ``project_masks_on_boxes``, this samples the image inside each box with
    ``roi_align``. Coordinates are pooled only over the matched instance's own mask (pooling
    ``coords * mask`` and ``mask`` and dividing), so a cell on the object's boundary never
    blends in the coordinates of the background or of a neighbouring object.

    Args:
        obj_coords (Tensor): ``[3, H, W]`` object coordinates of the object seen at each pixel.
        gt_masks (Tensor): ``[N, H, W]`` instance masks.
        boxes (Tensor): ``[K, 4]`` RoIs ``(x1, y1, x2, y2)`` in image pixels.
        matched_idxs (Tensor): ``[K]`` index of each RoI's instance in ``gt_masks``.
        M (int): side of the RoI grid.

    Returns:
        tuple[Tensor, Tensor]: coordinates ``[K, 3, M, M]`` and a ``[K, M, M]`` bool mask of the
        grid cells that lie on the instance (at least half covered by its mask).
    """
    masks = gt_masks[:, None].to(boxes)
    weighted = torch.cat((obj_coords.to(boxes)[None] * masks, masks), dim=1)
    rois = torch.cat((matched_idxs.to(boxes)[:, None], boxes), dim=1)
    pooled = roi_align(weighted, rois, (M, M), 1.0)
    coverage = pooled[:, 3]
    coords = pooled[:, :3] / coverage[:, None].clamp_min(1e-6)
    return coords, coverage >= 0.5


def loss_abc(
    coord_preds: Tensor,
    proposals: Sequence[Tensor],
    gt_obj_coords: Sequence[Tensor],
    gt_masks: Sequence[Tensor],
    matched_idxs: Sequence[Tensor],
) -> Tensor:
    """The abc head's loss: L1 between predicted and true object coordinates.

    Only the grid cells on each RoI's own instance count (see
    :func:`project_obj_coords_on_boxes`); background and other objects' pixels do not.

    Args:
        coord_preds (Tensor): ``[K, 3, M, M]`` predicted coordinates of each positive RoI's class.
        proposals (list[Tensor]): per image, ``[K_i, 4]`` positive RoIs (``sum K_i = K``).
        gt_obj_coords (list[Tensor]): per image, ``[3, H, W]`` object-coordinate map.
        gt_masks (list[Tensor]): per image, ``[N_i, H, W]`` instance masks.
        matched_idxs (list[Tensor]): per image, ``[K_i]`` instance index of each RoI.

    Returns:
        Tensor: scalar mean absolute error in metres over the foreground cells; 0 (connected
        to the graph) when there are none.
    """
    M = coord_preds.shape[-1]
    projected = [
        project_obj_coords_on_boxes(c, m, p, i, M)
        for c, m, p, i in zip(gt_obj_coords, gt_masks, proposals, matched_idxs)
    ]
    if not projected:
        return _zero_loss(coord_preds)
    targets = torch.cat([coords for coords, _ in projected])
    foreground = torch.cat([fg for _, fg in projected])
    if not foreground.any():
        return _zero_loss(coord_preds)
    predicted = coord_preds.permute(0, 2, 3, 1)[foreground]
    return F.l1_loss(predicted, targets.permute(0, 2, 3, 1)[foreground].to(predicted))
