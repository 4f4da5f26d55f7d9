"""ICP of object model points against observed camera points, the residuals that score a
pose, and which model points the camera sees under a pose.

Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple

import torch
from torch import Tensor

from ..geometry import transform_points
from .rigid_fit import (
    _FIT_DTYPE,
    RigidFit,
    _check_correspondences,
    _check_min_points,
    _check_start_pose,
    _check_weights,
    _finite_rows,
    _residuals,
    fit_rigid,
)

__all__ = ["nearest_model_points", "icp", "depth_residual", "correspondence_residual", "visible_model_points"]


def nearest_model_points(
    model_points: Tensor, rotations: Tensor, translations: Tensor, observed: Tensor, *, visible: Optional[Tensor] = None
):
    """For each observed point, the nearest model point under a pose, and its distance.

    Args:
        model_points (Tensor): ``[K, P, 3]`` object-frame model points.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        observed (Tensor): ``[K, N, 3]`` camera-frame points.
        visible (Tensor, optional): ``[K, P]`` bool, the model points that may be matched
            (e.g. :func:`visible_model_points`); default all.

    Returns:
        tuple[Tensor, Tensor]: ``[K, N, 3]`` the nearest model points (object frame) and
        ``[K, N]`` their distances (metres).
    """
    # about the pose's origin, so the squares below stay object-sized, not a metre's; the search
    # runs in float32 (object-sized squares keep sub-micrometre resolution there), the distances
    # of the chosen pairs are then taken in the inputs' dtype
    placed = transform_points(rotations, torch.zeros_like(translations), model_points)
    centred = observed - translations[:, None]
    search = placed.float()
    # ||o - p||^2 = ||o||^2 - 2 o.p + ||p||^2: the nearest p needs only the last two, in one
    # batched matmul
    squares = search.square().sum(dim=-1)
    if visible is not None:
        squares = torch.where(visible, squares, torch.full_like(squares, float("inf")))
    partial = torch.bmm(centred.float(), search.transpose(1, 2)).mul_(-2).add_(squares[:, None, :])
    index = partial.argmin(dim=-1)
    gather = index[..., None].expand(-1, -1, 3)
    distance = (placed.gather(1, gather) - centred).norm(dim=-1)
    return model_points.gather(1, gather), distance


def _check_icp_inputs(
    model_points: Tensor, observed: Tensor, weights: Tensor, R: Tensor, t: Tensor
) -> Tuple[Tensor, Tensor]:
    """Shapes, weights and the pose checked; returns the observed points and weights with
    non-finite points weighted 0."""
    num = observed.shape[0]
    _check_model_points(model_points, num)
    if observed.ndim != 3 or observed.shape[-1] != 3 or weights.shape != observed.shape[:2]:
        raise ValueError(
            f"observed must be [K, N, 3] with weights [K, N], got {tuple(observed.shape)} and {tuple(weights.shape)}"
        )
    _check_weights(weights)
    _check_start_pose(R, t, num, "the pose")
    weights, observed = _finite_rows(weights.to(observed.dtype), observed)
    return observed, weights


def _check_model_points(model_points: Tensor, num: int) -> None:
    if model_points.ndim != 3 or model_points.shape[0] != num or model_points.shape[-1] != 3 or model_points.shape[1] == 0:
        raise ValueError(f"model_points must be [K={num}, P, 3] with P >= 1, got {tuple(model_points.shape)}")
    if not torch.isfinite(model_points).all():
        raise ValueError("model_points holds NaN or inf")


def _skew(vector: Tensor) -> Tensor:
    """``[K, 3, 3]`` the cross-product matrices ``[v]x`` of ``[K, 3]`` vectors."""
    x, y, z = vector.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).view(-1, 3, 3)


def _check_keep(keep: float) -> None:
    if not (isinstance(keep, (int, float)) and 0 < keep <= 1):
        raise ValueError(f"keep must be a fraction in (0, 1], got {keep!r}")


def _trimmed(distance: Tensor, weights: Tensor, keep: float) -> Tensor:
    """``weights`` zeroed beyond each row's ``keep`` quantile of the weighted points' distances."""
    if weights.numel() == 0:  # quantiles of nothing are an error, not empty
        return weights
    counted = weights > 0
    masked = torch.where(counted, distance, torch.full_like(distance, float("nan")))
    limit = torch.nan_to_num(masked.nanquantile(keep, dim=-1, keepdim=True), nan=0.0)
    return weights * (distance <= limit)


def _point_to_plane_step(
    matched: Tensor, observed: Tensor, normals: Tensor, weights: Tensor, R: Tensor, t: Tensor, point_weight: float = 0.0
) -> Tuple[Tensor, Tensor]:
    """One Gauss-Newton step of ``sum w [((R m + t - o) . n)^2 + point_weight ||R m + t - o||^2]``,
    linearised about the observed centroid."""
    dtype = R.dtype
    placed, o, n, w = (x.to(_FIT_DTYPE) for x in (transform_points(R, t, matched), observed, normals, weights))
    # normalised per row, so the damping below is relative whatever the weights' scale
    total = w.sum(dim=1, keepdim=True)
    w = w / torch.where(total > 0, total, torch.ones_like(total))
    centre = (w[..., None] * o).sum(dim=1)
    residual = ((placed - o) * n).sum(dim=-1)  # [K, N]
    arm = placed - centre[:, None]
    jacobian = torch.cat((torch.linalg.cross(arm, n, dim=-1), n), dim=-1)  # [K, N, 6]
    A = (jacobian * w[..., None]).transpose(1, 2) @ jacobian
    b = -((jacobian * (w * residual)[..., None]).sum(dim=1))
    if point_weight > 0:
        # the point-to-point term, sum_n w ||omega x arm + shift + r||^2: the normal equations of
        # [-[arm]x, I], summed over the points in closed form
        lam = point_weight * w
        total, first = lam.sum(dim=1), (lam[..., None] * arm).sum(dim=1)
        second = (lam[..., None, None] * (arm[..., :, None] * arm[..., None, :])).sum(dim=1)
        eye = torch.eye(3, dtype=A.dtype, device=A.device)
        rotation_block = second.diagonal(dim1=1, dim2=2).sum(-1)[:, None, None] * eye - second
        cross_block = _skew(first)  # sum lam [arm]x
        A = A + torch.cat(
            (torch.cat((rotation_block, cross_block), dim=2), torch.cat((cross_block.transpose(1, 2), total[:, None, None] * eye), dim=2)),
            dim=1,
        )
        difference = placed - o
        b = b - torch.cat(((lam[..., None] * torch.linalg.cross(arm, difference, dim=-1)).sum(1), (lam[..., None] * difference).sum(1)), dim=1)
    # a little damping keeps the directions a surface does not constrain (a plane's slide) still
    damping = 1e-6 * A.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-12)
    x = torch.linalg.solve(A + damping[:, None, None] * torch.eye(6, dtype=A.dtype, device=A.device), b)
    omega, shift = x[:, :3], x[:, 3:]
    step = torch.linalg.matrix_exp(_skew(omega))
    R_new = step @ R.to(_FIT_DTYPE)
    t_new = (step @ (t.to(_FIT_DTYPE) - centre)[..., None])[..., 0] + centre + shift
    return R_new.to(dtype), t_new.to(dtype)


def icp(
    model_points: Tensor,
    observed: Tensor,
    weights: Tensor,
    rotations: Tensor,
    translations: Tensor,
    *,
    normals: Optional[Tensor] = None,
    iterations: int = 10,
    keep: float = 0.8,
    min_points: int = 3,
) -> RigidFit:
    """Trimmed ICP of model points against observed points, per detection.

    Each iteration pairs every observed point with its nearest model point under the current
    pose, drops the ``1 - keep`` fraction of pairs farthest apart (occlusion, background in
    the mask, depth noise) and re-fits the pose to the rest: point-to-point
    (:func:`fit_rigid`), or with the observed points' ``normals`` point-to-plane (one
    Gauss-Newton step of the distances along the normals, which lets the model slide along
    the surface and converges in far fewer iterations; points with a zero normal are
    dropped). The number of iterations is fixed, so a batch stays in step.

    Convention: see the module docstring.

    Args:
        model_points (Tensor): ``[K, P, 3]`` each detection's object model points.
        observed (Tensor): ``[K, N, 3]`` camera-frame points seen on each detection.
        weights (Tensor): ``[K, N]`` non-negative weights of the observed points (e.g. mask
            probability times valid depth).
        rotations (Tensor): ``[K, 3, 3]`` starting rotations.
        translations (Tensor): ``[K, 3]`` starting translations (metres).
        normals (Tensor, optional): ``[K, N, 3]`` unit normals of the observed points (e.g.
            :func:`~uni6d_tv.geometry.depth_normals`), zero where unknown.
        iterations (int): ICP steps.
        keep (float): fraction of the weighted pairs kept each step, in ``(0, 1]``.
        min_points (int): fewer weighted observed points keep the starting pose, not valid.

    Returns:
        RigidFit: refined ``rotations [K, 3, 3]``, ``translations [K, 3]``, and ``valid [K]``
        (False rows hold the starting pose).
    """
    observed, weights = _check_icp_inputs(model_points, observed, weights, rotations, translations)
    _check_min_points(min_points)
    if iterations < 0 or not 0 < keep <= 1:
        raise ValueError(f"iterations must be >= 0 and keep in (0, 1], got {iterations} and {keep}")
    if normals is not None:
        if normals.shape != observed.shape:
            raise ValueError(f"normals must be [K, N, 3] like observed {tuple(observed.shape)}, got {tuple(normals.shape)}")
        weights, normals = _finite_rows(weights, normals)
        weights = weights * (normals.abs().sum(dim=-1) > 0)
    R, t = rotations, translations
    valid = (weights > 0).sum(dim=-1) >= min_points
    for _ in range(iterations):
        matched, distance = nearest_model_points(model_points, R, t, observed)
        kept = _trimmed(distance, weights, keep)
        if normals is not None:
            R_step, t_step = _point_to_plane_step(matched, observed, normals, kept, R, t)
            # a singular step (points that constrain nothing) fails its row, not the batch
            valid = valid & torch.isfinite(R_step).all(dim=(1, 2)) & torch.isfinite(t_step).all(dim=1)
            R, t = torch.where(valid[:, None, None], R_step, R), torch.where(valid[:, None], t_step, t)
            continue
        step = fit_rigid(matched, observed, kept, min_points=min_points)
        R = torch.where(step.valid[:, None, None], step.rotations, R)
        t = torch.where(step.valid[:, None], step.translations, t)
    R = torch.where(valid[:, None, None], R, rotations)
    t = torch.where(valid[:, None], t, translations)
    return RigidFit(R, t, valid)


def _trimmed_mean(distance: Tensor, weights: Tensor, keep: float) -> Tensor:
    """``[...]`` weighted mean of the ``keep`` fraction of nearest pairs; ``inf`` where none has weight."""
    kept = _trimmed(distance, weights, keep)
    total = kept.sum(dim=-1)
    mean = (kept * distance).sum(dim=-1) / total.clamp_min(1e-12)
    return torch.where(total > 0, mean, torch.full_like(mean, float("inf")))


def depth_residual(
    model_points: Tensor,
    observed: Tensor,
    weights: Tensor,
    rotations: Tensor,
    translations: Tensor,
    *,
    keep: float = 0.8,
    visible: bool = False,
) -> Tensor:
    """How far a pose leaves the observed points from the model: lower agrees better.

    The weighted mean distance from each observed point to the nearest model point under
    the pose, over the ``keep`` fraction of nearest pairs (the error :func:`icp` minimises);
    with ``visible``, the nearest of the model points the camera sees under the pose
    (:func:`visible_model_points`, the error :func:`refine_on_depth` minimises). Only this way
    round: a visible model point with no observed point near it may be hidden by an occluder.

    Args:
        model_points (Tensor): ``[K, P, 3]`` object model points.
        observed (Tensor): ``[K, N, 3]`` camera-frame points.
        weights (Tensor): ``[K, N]`` non-negative weights.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        keep (float): fraction of the weighted pairs that count, in ``(0, 1]``.
        visible (bool): match only the model points the camera sees under the pose.

    Returns:
        Tensor: ``[K]`` metres; ``inf`` where no observed point has weight.
    """
    observed, weights = _check_icp_inputs(model_points, observed, weights, rotations, translations)
    _check_keep(keep)
    seen = visible_model_points(model_points, rotations, translations) if visible else None
    _, distance = nearest_model_points(model_points, rotations, translations, observed, visible=seen)
    return _trimmed_mean(distance, weights, keep)


def correspondence_residual(
    obj_points: Tensor, cam_points: Tensor, weights: Tensor, rotations: Tensor, translations: Tensor, *, keep: float = 0.8
) -> Tensor:
    """How far a pose leaves the correspondences apart: lower agrees better.

    The weighted mean of ``||R o_n + t - c_n||`` over the ``keep`` fraction of nearest
    pairs. Unlike :func:`depth_residual` it tells apart the rotations under which a shape
    looks the same (a box turned half a turn), as far as the object coordinates ``o`` do.

    Args:
        obj_points (Tensor): ``[K, N, 3]`` object-frame points (e.g. the abc head's).
        cam_points (Tensor): ``[K, N, 3]`` their camera-frame correspondences.
        weights (Tensor): ``[K, N]`` non-negative weights.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        keep (float): fraction of the weighted pairs that count, in ``(0, 1]``.

    Returns:
        Tensor: ``[K]`` metres; ``inf`` where no pair has weight.
    """
    obj_points, cam_points, weights = _check_correspondences(obj_points, cam_points, weights)
    _check_start_pose(rotations, translations, obj_points.shape[0], "the pose")
    _check_keep(keep)
    pose = torch.cat((rotations, translations[..., None]), dim=-1)
    return _trimmed_mean(_residuals(pose, obj_points, cam_points), weights, keep)


def visible_model_points(
    model_points: Tensor,
    rotations: Tensor,
    translations: Tensor,
    *,
    cells: int = 16,
    depth_margin: float = 0.05,
    max_slope: float = 45.0,
) -> Tensor:
    """Which model points the camera sees under a pose: the front of a coarse z-buffer.

    The posed points are binned by their viewing ray on a ``cells x cells`` grid over the
    object's extent. A point is visible where it lies no deeper behind the nearest point of
    its bin than ``depth_margin`` times the object's size plus the depth that a surface at
    ``max_slope`` degrees to the image plane spans across one bin. Back faces, and parts
    hidden behind the object itself, are not visible, so ICP never pairs them with the
    observed surface. A small ``max_slope`` also leaves out the deep end of steep front
    faces, which matters less than a back face far from its true place (the coarse steps of
    :func:`refine_on_depth`); a large one keeps every front point (its fine steps).

    Args:
        model_points (Tensor): ``[K, P, 3]`` object-frame points.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        cells (int): bins along each side of the grid.
        depth_margin (float): the visible layer's depth beyond the slope's, a fraction of the
            object's size.
        max_slope (float): degrees in ``[0, 90)``.

    Returns:
        Tensor: ``[K, P]`` bool.
    """
    if cells < 1 or depth_margin < 0 or not 0 <= max_slope < 90:
        raise ValueError(f"cells must be >= 1, depth_margin >= 0 and max_slope in [0, 90), got {cells}, {depth_margin}, {max_slope}")
    num, count = model_points.shape[:2]
    if num == 0 or count == 0:
        return torch.ones(num, count, dtype=torch.bool, device=model_points.device)
    placed = transform_points(rotations, translations, model_points)
    depth = placed[..., 2]
    ray = placed[..., :2] / depth[..., None].clamp_min(1e-6)
    low, high = ray.amin(dim=1, keepdim=True), ray.amax(dim=1, keepdim=True)
    cell = ((ray - low) / (high - low).clamp_min(1e-12) * cells).long().clamp(0, cells - 1)
    bin_index = cell[..., 1] * cells + cell[..., 0] + cells * cells * torch.arange(num, device=depth.device)[:, None]
    nearest = torch.full((num * cells * cells,), float("inf"), dtype=depth.dtype, device=depth.device)
    nearest = nearest.scatter_reduce(0, bin_index.flatten(), depth.flatten(), reduce="amin")
    size = (model_points.amax(dim=1) - model_points.amin(dim=1)).norm(dim=-1)  # [K]
    bin_width = (high - low).amax(dim=-1)[:, 0] / cells * depth.median(dim=1).values  # [K] metres
    margin = depth_margin * size + math.tan(math.radians(max_slope)) * bin_width
    return depth <= nearest[bin_index] + margin[:, None]
