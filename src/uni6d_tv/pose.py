"""Pose from 3D-3D correspondences and depth: rigid fits, a robust fit and ICP, all batched.

Every function is pure torch, batched over detections (the leading ``K``), and runs on the
device of its input (CPU or CUDA, no compiled extension). Fixed iteration and hypothesis
counts keep the work per detection the same, so a batch never waits on its slowest member.

Uni6D's abc head predicts object coordinates on each detection's ``M x M`` RoI grid; the
frame's camera points sampled on the same grid (:func:`sample_roi_grid`) are their
correspondences. :func:`fit_rigid` (weighted Kabsch), :func:`fit_rigid_irls` and
:func:`fit_rigid_ransac` turn them into poses; :func:`icp` refines any pose against the
observed points, :func:`icp_search` from many starting rotations; :func:`pose_score`
(:func:`depth_residual`, and :func:`correspondence_residual`) scores how well a pose explains them.

Convention: metres; OpenCV camera frame; a pose maps object to camera,
``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with pixel centres at integers
(see :mod:`uni6d_tv.geometry`). A *weight* of 0 marks a point that does not count (missing
depth, background): weights are never negative.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from .geometry import quaternion_to_rotation_matrix, transform_points

__all__ = [
    "POSE_SOURCES",
    "RigidFit",
    "fit_rigid",
    "fit_rigid_irls",
    "fit_rigid_ransac",
    "sample_roi_grid",
    "nearest_model_points",
    "icp",
    "icp_search",
    "cube_rotations",
    "depth_residual",
    "correspondence_residual",
    "pose_score",
    "fit_rigid_horn_irls",
]

#: Where Uni6D's inference pose comes from: the RT head ("rt", the paper's, no
#: post-processing), a rigid fit to the abc head's object coordinates ("abc"), either refined
#: by ICP against the depth ("rt+icp", "abc+icp"), or per detection the best-scoring
#: (:func:`pose_score`) of those and of an :func:`icp_search` from the abc pose ("auto").
#: See :class:`~uni6d_tv.models.Uni6D`.
POSE_SOURCES = ("rt", "abc", "rt+icp", "abc+icp", "auto")

# fits in float64: a 3x3 SVD is cheap, and float32 covariances of points a few centimetres
# apart lose the rotation's last digits
_FIT_DTYPE = torch.float64


class RigidFit(NamedTuple):
    """Poses of a batch of fits.

    Attributes:
        rotations (Tensor): ``[K, 3, 3]`` proper rotations (``det = +1``).
        translations (Tensor): ``[K, 3]`` metres.
        valid (Tensor): ``[K]`` bool, False where fewer than ``min_points`` points had weight;
            such a row holds the identity and the zero translation (or the starting pose, for
            :func:`icp`), and the caller should use another pose.
    """

    rotations: Tensor
    translations: Tensor
    valid: Tensor


def _check_correspondences(obj_points: Tensor, cam_points: Tensor, weights: Tensor) -> None:
    if obj_points.ndim != 3 or obj_points.shape[-1] != 3:
        raise ValueError(f"obj_points must be [K, N, 3] object-frame points, got shape {tuple(obj_points.shape)}")
    if cam_points.shape != obj_points.shape:
        raise ValueError(
            f"cam_points must be [K, N, 3] like obj_points {tuple(obj_points.shape)}, got {tuple(cam_points.shape)}"
        )
    if weights.shape != obj_points.shape[:2]:
        raise ValueError(f"weights must be [K, N] = {tuple(obj_points.shape[:2])}, got {tuple(weights.shape)}")


def _check_min_points(min_points: int) -> None:
    if min_points < 3:
        raise ValueError(f"min_points must be >= 3 (a rigid fit needs three points), got {min_points}")


def _kabsch(obj_points: Tensor, cam_points: Tensor, weights: Tensor) -> Tensor:
    """``R``, ``t`` as one ``[..., 3, 4]`` tensor minimising ``sum w ||R o + t - c||^2``; any batch dims."""
    total = weights.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    w = (weights / total)[..., None]
    obj_mean = (w * obj_points).sum(dim=-2)
    cam_mean = (w * cam_points).sum(dim=-2)
    # cov = sum_n w_n (c_n - c_mean) (o_n - o_mean)^T
    cov = ((cam_points - cam_mean[..., None, :]) * w).transpose(-1, -2) @ (obj_points - obj_mean[..., None, :])
    U, _, Vh = torch.linalg.svd(cov)
    # the reflection fix: flip the least significant axis where U V^T has det -1
    sign = torch.sign(torch.linalg.det(U @ Vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    D = torch.ones_like(cov[..., 0])
    D = torch.cat((D[..., :2], sign[..., None]), dim=-1)
    R = (U * D[..., None, :]) @ Vh
    t = cam_mean - (R @ obj_mean[..., None])[..., 0]
    return torch.cat((R, t[..., None]), dim=-1)


def _result(pose: Tensor, valid: Tensor, dtype: torch.dtype) -> RigidFit:
    identity = torch.eye(3, 4, dtype=pose.dtype, device=pose.device)
    pose = torch.where(valid[:, None, None], pose, identity)
    return RigidFit(pose[:, :, :3].to(dtype), pose[:, :, 3].to(dtype), valid)


def fit_rigid(obj_points: Tensor, cam_points: Tensor, weights: Tensor, *, min_points: int = 3) -> RigidFit:
    """Weighted least-squares rigid fit (Kabsch / Umeyama without scale), per detection.

    Minimises ``sum_n w_n ||R o_n + t - c_n||^2`` with ``R`` a proper rotation (the SVD's
    reflection is corrected, so ``det R = +1``). Exact for noiseless correspondences.

    Convention: see the module docstring (``x_cam = R x_obj + t``, metres).

    Args:
        obj_points (Tensor): ``[K, N, 3]`` object-frame points ``o``.
        cam_points (Tensor): ``[K, N, 3]`` camera-frame points ``c``, row by row the
            correspondences of ``obj_points``.
        weights (Tensor): ``[K, N]`` non-negative weights; 0 excludes a point.
        min_points (int): a fit with fewer points of positive weight is not valid.

    Returns:
        RigidFit: ``rotations [K, 3, 3]``, ``translations [K, 3]`` (the dtype of
        ``obj_points``) and ``valid [K]``.
    """
    _check_correspondences(obj_points, cam_points, weights)
    _check_min_points(min_points)
    valid = (weights > 0).sum(dim=-1) >= min_points
    pose = _kabsch(obj_points.to(_FIT_DTYPE), cam_points.to(_FIT_DTYPE), weights.to(_FIT_DTYPE))
    return _result(pose, valid, obj_points.dtype)


def _residuals(pose: Tensor, obj_points: Tensor, cam_points: Tensor) -> Tensor:
    """``||R o + t - c||`` per point, ``pose`` ``[..., 3, 4]``, points ``[..., N, 3]``."""
    return (transform_points(pose[..., :3], pose[..., 3], obj_points) - cam_points).norm(dim=-1)


def fit_rigid_irls(
    obj_points: Tensor,
    cam_points: Tensor,
    weights: Tensor,
    *,
    iterations: int = 10,
    scale: float = 0.01,
    min_points: int = 3,
) -> RigidFit:
    """Robust rigid fit: iteratively reweighted least squares with Cauchy weights.

    Starts from :func:`fit_rigid` and re-fits ``iterations`` times with each point's weight
    multiplied by ``1 / (1 + (r / s)^2)``, ``r`` its residual under the previous pose and ``s``
    the larger of ``scale`` and 1.4826 times the median residual (a robust estimate of the
    inliers' spread). Outliers far beyond ``s`` end with almost no weight.

    Convention: see the module docstring.

    Args:
        obj_points (Tensor): ``[K, N, 3]`` object-frame points.
        cam_points (Tensor): ``[K, N, 3]`` their camera-frame correspondences.
        weights (Tensor): ``[K, N]`` non-negative prior weights.
        iterations (int): re-weighting steps (fixed, so the batch stays in step).
        scale (float): the smallest residual scale, metres (the inliers' noise level).
        min_points (int): a fit with fewer points of positive weight is not valid.

    Returns:
        RigidFit: ``rotations [K, 3, 3]``, ``translations [K, 3]`` and ``valid [K]``.
    """
    _check_correspondences(obj_points, cam_points, weights)
    _check_min_points(min_points)
    if iterations < 0 or not scale > 0:
        raise ValueError(f"iterations must be >= 0 and scale > 0 metres, got {iterations} and {scale}")
    obj, cam, prior = obj_points.to(_FIT_DTYPE), cam_points.to(_FIT_DTYPE), weights.to(_FIT_DTYPE)
    counted = prior > 0
    pose = _kabsch(obj, cam, prior)
    for _ in range(iterations if prior.numel() else 0):
        residual = _residuals(pose, obj, cam)
        spread = torch.where(counted, residual, torch.full_like(residual, float("nan"))).nanmedian(dim=-1).values
        spread = (1.4826 * torch.nan_to_num(spread, nan=scale)).clamp_min(scale)
        pose = _kabsch(obj, cam, prior / (1 + (residual / spread[:, None]).square()))
    return _result(pose, counted.sum(dim=-1) >= min_points, obj_points.dtype)


def fit_rigid_ransac(
    obj_points: Tensor,
    cam_points: Tensor,
    weights: Tensor,
    *,
    hypotheses: int = 64,
    inlier_threshold: float = 0.01,
    min_points: int = 3,
    generator: Optional[torch.Generator] = None,
) -> RigidFit:
    """Robust rigid fit: RANSAC over minimal 3-point sets, batched, then a least-squares refit.

    Each detection draws ``hypotheses`` triples of its points (with probability proportional
    to their weights), fits each triple exactly, keeps the hypothesis whose inliers
    (residual below ``inlier_threshold``) carry the most weight, and refits on those inliers
    with :func:`fit_rigid`.

    Convention: see the module docstring.

    Args:
        obj_points (Tensor): ``[K, N, 3]`` object-frame points.
        cam_points (Tensor): ``[K, N, 3]`` their camera-frame correspondences.
        weights (Tensor): ``[K, N]`` non-negative weights.
        hypotheses (int): minimal sets per detection (fixed, so the batch stays in step).
        inlier_threshold (float): residual below which a point supports a hypothesis, metres.
        min_points (int): a fit with fewer points of positive weight is not valid.
        generator (torch.Generator, optional): draws the minimal sets, on the points' device;
            seed it for repeatable results.

    Returns:
        RigidFit: ``rotations [K, 3, 3]``, ``translations [K, 3]`` and ``valid [K]``.
    """
    _check_correspondences(obj_points, cam_points, weights)
    _check_min_points(min_points)
    if hypotheses < 1 or not inlier_threshold > 0:
        raise ValueError(f"hypotheses must be >= 1 and inlier_threshold > 0 metres, got {hypotheses} and {inlier_threshold}")
    num, count = obj_points.shape[:2]
    obj, cam, w = obj_points.to(_FIT_DTYPE), cam_points.to(_FIT_DTYPE), weights.to(_FIT_DTYPE)
    valid = (w > 0).sum(dim=-1) >= min_points
    if num == 0 or count == 0:
        return _result(_kabsch(obj, cam, w), valid, obj_points.dtype)
    # rows without weight draw uniformly; they are invalid anyway
    draw = torch.where(valid[:, None], w, torch.ones_like(w))
    index = torch.multinomial(draw, 3 * hypotheses, replacement=True, generator=generator).view(num, hypotheses, 3)

    def gather(points: Tensor) -> Tensor:
        return points[torch.arange(num, device=points.device)[:, None, None], index]

    minimal = _kabsch(gather(obj), gather(cam), torch.ones(num, hypotheses, 3, dtype=w.dtype, device=w.device))
    residual = _residuals(minimal, obj[:, None], cam[:, None])  # [K, H, N]
    support = ((residual < inlier_threshold) * w[:, None]).sum(dim=-1)
    best = support.argmax(dim=-1)
    inliers = residual[torch.arange(num, device=w.device), best] < inlier_threshold
    pose = _kabsch(obj, cam, w * inliers)
    return _result(pose, valid & ((w * inliers > 0).sum(dim=-1) >= min_points), obj_points.dtype)


def sample_roi_grid(images: Tensor, image_index: Tensor, boxes: Tensor, M: int) -> Tensor:
    """Values of images at the cell centres of each box's ``M x M`` RoI grid, nearest pixel.

    The grid is RoI-Align's (``aligned=False``, torchvision's Mask R-CNN pooling and the grid
    of its ``28 x 28`` masks): cell ``(i, j)`` of box ``(x1, y1, x2, y2)`` is centred at
    ``u = x1 + (j + 1/2) (x2 - x1) / M``, ``v = y1 + (i + 1/2) (y2 - y1) / M``. Geometry is
    sampled at the nearest pixel, never interpolated, so a cell on an object's silhouette
    keeps a measured point rather than a blend of foreground and background depth.

    Convention: pixel ``(u, v) = (column, row)``, centres at integers.

    Args:
        images (Tensor): ``[B, C, H, W]`` per-pixel values (e.g. camera points ``x, y, z``).
        image_index (Tensor): ``[K]`` int64, the image of each box.
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)`` in the images' pixels.
        M (int): grid side.

    Returns:
        Tensor: ``[K, C, M, M]``.
    """
    if images.ndim != 4:
        raise ValueError(f"images must be [B, C, H, W], got shape {tuple(images.shape)}")
    if boxes.ndim != 2 or boxes.shape[-1] != 4 or image_index.shape != boxes.shape[:1]:
        raise ValueError(
            f"boxes must be [K, 4] with image_index [K], got {tuple(boxes.shape)} and {tuple(image_index.shape)}"
        )
    height, width = images.shape[-2:]
    steps = (torch.arange(M, dtype=boxes.dtype, device=boxes.device) + 0.5) / M
    x1, y1, x2, y2 = boxes.unbind(-1)
    u = (x1[:, None] + steps * (x2 - x1)[:, None]).round().long().clamp(0, width - 1)  # [K, M]
    v = (y1[:, None] + steps * (y2 - y1)[:, None]).round().long().clamp(0, height - 1)
    flat = images.flatten(2)  # [B, C, H*W]
    pixel = (v[:, :, None] * width + u[:, None, :]).flatten(1)  # [K, M*M]
    sampled = flat[image_index[:, None], :, pixel]  # [K, M*M, C]
    return sampled.permute(0, 2, 1).reshape(boxes.shape[0], images.shape[1], M, M)


def nearest_model_points(model_points: Tensor, rotations: Tensor, translations: Tensor, observed: Tensor):
    """For each observed point, the nearest model point under a pose, and its distance.

    Args:
        model_points (Tensor): ``[K, P, 3]`` object-frame model points.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        observed (Tensor): ``[K, N, 3]`` camera-frame points.

    Returns:
        tuple[Tensor, Tensor]: ``[K, N, 3]`` the nearest model points (object frame) and
        ``[K, N]`` their distances (metres).
    """
    # about the pose's origin, so the squares below stay object-sized, not a metre's
    placed = transform_points(rotations, torch.zeros_like(translations), model_points)
    observed = observed - translations[:, None]
    # ||o - p||^2 = ||o||^2 - 2 o.p + ||p||^2: the nearest p needs only the last two terms, in
    # one batched matmul, and the square root is taken of the minimum alone
    partial = torch.baddbmm(placed.square().sum(dim=-1)[:, None, :], observed, placed.transpose(1, 2), alpha=-2)
    nearest, index = partial.min(dim=-1)
    distance = (nearest + observed.square().sum(dim=-1)).clamp_min(0).sqrt()
    return model_points.gather(1, index[..., None].expand(-1, -1, 3)), distance


def _check_icp_inputs(model_points: Tensor, observed: Tensor, weights: Tensor, R: Tensor, t: Tensor) -> None:
    num = observed.shape[0]
    if model_points.ndim != 3 or model_points.shape[0] != num or model_points.shape[-1] != 3:
        raise ValueError(f"model_points must be [K={num}, P, 3], got {tuple(model_points.shape)}")
    if observed.ndim != 3 or observed.shape[-1] != 3 or weights.shape != observed.shape[:2]:
        raise ValueError(
            f"observed must be [K, N, 3] with weights [K, N], got {tuple(observed.shape)} and {tuple(weights.shape)}"
        )
    _check_pose(R, t, num)


def _check_pose(R: Tensor, t: Tensor, num: int) -> None:
    if R.shape != (num, 3, 3) or t.shape != (num, 3):
        raise ValueError(f"the pose must be R [K={num}, 3, 3] and t [K, 3], got {tuple(R.shape)} and {tuple(t.shape)}")


def _trimmed(distance: Tensor, weights: Tensor, keep: float) -> Tensor:
    """``weights`` zeroed beyond each row's ``keep`` quantile of the weighted points' distances."""
    if weights.numel() == 0:  # quantiles of nothing are an error, not empty
        return weights
    counted = weights > 0
    masked = torch.where(counted, distance, torch.full_like(distance, float("nan")))
    limit = torch.nan_to_num(masked.nanquantile(keep, dim=-1, keepdim=True), nan=0.0)
    return weights * (distance <= limit)


def _point_to_plane_step(
    matched: Tensor, observed: Tensor, normals: Tensor, weights: Tensor, R: Tensor, t: Tensor
) -> Tuple[Tensor, Tensor]:
    """One Gauss-Newton step of ``sum w ((R m + t - o) . n)^2``, linearised about the observed centroid."""
    dtype = R.dtype
    placed, o, n, w = (x.to(_FIT_DTYPE) for x in (transform_points(R, t, matched), observed, normals, weights))
    centre = (w[..., None] * o).sum(dim=1) / w.sum(dim=1, keepdim=True).clamp_min(1e-12)
    residual = ((placed - o) * n).sum(dim=-1)  # [K, N]
    jacobian = torch.cat((torch.linalg.cross(placed - centre[:, None], n, dim=-1), n), dim=-1)  # [K, N, 6]
    A = (jacobian * w[..., None]).transpose(1, 2) @ jacobian
    b = -((jacobian * (w * residual)[..., None]).sum(dim=1))
    # a little damping keeps the directions a surface does not constrain (a plane's slide) still
    damping = 1e-6 * A.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-12)
    x = torch.linalg.solve(A + damping[:, None, None] * torch.eye(6, dtype=A.dtype, device=A.device), b)
    omega, shift = x[:, :3], x[:, 3:]
    zero = torch.zeros_like(omega[:, 0])
    skew = torch.stack(
        (zero, -omega[:, 2], omega[:, 1], omega[:, 2], zero, -omega[:, 0], -omega[:, 1], omega[:, 0], zero), dim=-1
    ).view(-1, 3, 3)
    step = torch.linalg.matrix_exp(skew)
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
    _check_icp_inputs(model_points, observed, weights, rotations, translations)
    _check_min_points(min_points)
    if iterations < 0 or not 0 < keep <= 1:
        raise ValueError(f"iterations must be >= 0 and keep in (0, 1], got {iterations} and {keep}")
    if normals is not None:
        if normals.shape != observed.shape:
            raise ValueError(f"normals must be [K, N, 3] like observed {tuple(observed.shape)}, got {tuple(normals.shape)}")
        weights = weights * (normals.abs().sum(dim=-1) > 0)
    R, t = rotations, translations
    valid = (weights > 0).sum(dim=-1) >= min_points
    for _ in range(iterations):
        matched, distance = nearest_model_points(model_points, R, t, observed)
        kept = _trimmed(distance, weights, keep)
        if normals is not None:
            R_step, t_step = _point_to_plane_step(matched, observed, normals, kept, R, t)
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
    model_points: Tensor, observed: Tensor, weights: Tensor, rotations: Tensor, translations: Tensor, *, keep: float = 0.8
) -> Tensor:
    """How far a pose leaves the observed points from the model: lower agrees better.

    The weighted mean distance from each observed point to the nearest model point under
    the pose, over the ``keep`` fraction of nearest pairs (the error :func:`icp` minimises).

    Args:
        model_points (Tensor): ``[K, P, 3]`` object model points.
        observed (Tensor): ``[K, N, 3]`` camera-frame points.
        weights (Tensor): ``[K, N]`` non-negative weights.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        keep (float): fraction of the weighted pairs that count, in ``(0, 1]``.

    Returns:
        Tensor: ``[K]`` metres; ``inf`` where no observed point has weight.
    """
    _check_icp_inputs(model_points, observed, weights, rotations, translations)
    _, distance = nearest_model_points(model_points, rotations, translations, observed)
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
    _check_correspondences(obj_points, cam_points, weights)
    _check_pose(rotations, translations, obj_points.shape[0])
    pose = torch.cat((rotations, translations[..., None]), dim=-1)
    return _trimmed_mean(_residuals(pose, obj_points, cam_points), weights, keep)


def pose_score(
    model_points: Tensor,
    observed: Tensor,
    weights: Tensor,
    rotations: Tensor,
    translations: Tensor,
    *,
    obj_points: Optional[Tensor] = None,
    correspondence_weight: float = 0.0,
    keep: float = 0.8,
) -> Tensor:
    """How well a pose explains a detection, lower better: :func:`depth_residual` plus
    ``correspondence_weight`` times :func:`correspondence_residual` with ``obj_points``.

    The depth alone cannot tell a shape's look-alike rotations apart; a small weight on the
    correspondences breaks those ties and little else.

    Args:
        model_points (Tensor): ``[K, P, 3]`` object model points.
        observed (Tensor): ``[K, N, 3]`` camera-frame points.
        weights (Tensor): ``[K, N]`` non-negative weights of the observed points.
        rotations (Tensor): ``[K, 3, 3]``.
        translations (Tensor): ``[K, 3]`` metres.
        obj_points (Tensor, optional): ``[K, N, 3]`` predicted object coordinates of the
            observed points; needed when ``correspondence_weight > 0``.
        correspondence_weight (float): weight of the correspondence residual, ``>= 0``.
        keep (float): fraction of the weighted pairs that count, in ``(0, 1]``.

    Returns:
        Tensor: ``[K]`` metres; ``inf`` where no observed point has weight.
    """
    if correspondence_weight < 0 or (correspondence_weight > 0 and obj_points is None):
        raise ValueError(
            f"correspondence_weight must be >= 0, and > 0 only with obj_points, got {correspondence_weight} "
            f"with obj_points {'given' if obj_points is not None else 'None'}"
        )
    score = depth_residual(model_points, observed, weights, rotations, translations, keep=keep)
    if correspondence_weight > 0:
        score = score + correspondence_weight * correspondence_residual(
            obj_points, observed, weights, rotations, translations, keep=keep
        )
    return score


def cube_rotations(*, dtype: torch.dtype = torch.float32, device: Optional[torch.device] = None) -> Tensor:
    """The 24 rotations that map the coordinate axes onto the axes (the cube's rotation group).

    Returns:
        Tensor: ``[24, 3, 3]`` signed permutation matrices with ``det = +1``; the first is
        the identity.
    """
    rotations = []
    for order in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            matrix = torch.zeros(3, 3, dtype=torch.float64)
            matrix[torch.arange(3), torch.tensor(order)] = torch.tensor(signs, dtype=torch.float64)
            if torch.linalg.det(matrix) > 0:
                rotations.append(matrix)
    return torch.stack(rotations).to(dtype=dtype, device=device)


def icp_search(
    model_points: Tensor,
    observed: Tensor,
    weights: Tensor,
    rotations: Tensor,
    translations: Tensor,
    *,
    normals: Optional[Tensor] = None,
    turns: Optional[Tensor] = None,
    obj_points: Optional[Tensor] = None,
    correspondence_weight: float = 0.0,
    coarse_iterations: int = 5,
    coarse_points: int = 128,
    iterations: int = 10,
    keep: float = 0.8,
    min_points: int = 3,
) -> Tuple[RigidFit, Tensor]:
    """ICP from many starting rotations, per detection: the best explains the depth.

    ICP only refines: from a rotation a quarter turn off it settles on a wrong pose. This
    starts it from the given pose turned by each of ``turns`` in the object frame,
    ``R_h = R T_h``, with ``t_h`` keeping the model's centroid where the given pose put it,
    runs ``coarse_iterations`` steps of :func:`icp` from each with ``coarse_points`` of the
    model points (evenly strided), keeps the start whose result scores best
    (:func:`pose_score`) and refines it with ``iterations`` steps on every model point. The
    work is fixed, ``K x H`` coarse problems, so a batch stays in step.

    Convention: see the module docstring.

    Args:
        model_points (Tensor): ``[K, P, 3]`` each detection's object model points.
        observed (Tensor): ``[K, N, 3]`` camera-frame points seen on each detection.
        weights (Tensor): ``[K, N]`` non-negative weights of the observed points.
        rotations (Tensor): ``[K, 3, 3]`` the pose the turns start from.
        translations (Tensor): ``[K, 3]`` metres.
        normals (Tensor, optional): ``[K, N, 3]`` observed normals (point-to-plane, as :func:`icp`).
        turns (Tensor, optional): ``[H, 3, 3]`` object-frame rotations; default
            :func:`cube_rotations` (24, the identity among them).
        obj_points (Tensor, optional): ``[K, N, 3]`` predicted object coordinates of the
            observed points, for :func:`pose_score`'s correspondence term.
        correspondence_weight (float): that term's weight (0: the depth alone).
        coarse_iterations (int): ICP steps from each start.
        coarse_points (int): model points in those steps.
        iterations (int): ICP steps of the chosen start, on every model point.
        keep (float): fraction of the weighted pairs kept, as :func:`icp`.
        min_points (int): fewer weighted observed points keep the given pose, not valid.

    Returns:
        tuple[RigidFit, Tensor]: the chosen, refined poses (``valid`` as :func:`icp`'s) and
        their ``[K]`` scores (metres).
    """
    _check_icp_inputs(model_points, observed, weights, rotations, translations)
    if turns is None:
        turns = cube_rotations(dtype=rotations.dtype, device=rotations.device)
    if turns.ndim != 3 or turns.shape[1:] != (3, 3) or turns.shape[0] == 0:
        raise ValueError(f"turns must be [H, 3, 3] rotations, got shape {tuple(turns.shape)}")
    if coarse_iterations < 0 or coarse_points < 1:
        raise ValueError(
            f"coarse_iterations must be >= 0 and coarse_points >= 1, got {coarse_iterations} and {coarse_points}"
        )
    num, hypotheses = rotations.shape[0], turns.shape[0]
    centroid = model_points.mean(dim=1)  # [K, 3]
    placed_centroid = (rotations @ centroid[..., None])[..., 0] + translations
    starts = (rotations[:, None] @ turns.to(rotations)[None]).flatten(0, 1)  # [K*H, 3, 3]

    def each(x: Optional[Tensor]) -> Optional[Tensor]:
        return None if x is None else x.repeat_interleave(hypotheses, dim=0)

    start_t = each(placed_centroid) - (starts @ each(centroid)[..., None])[..., 0]
    stride = torch.linspace(0, model_points.shape[1] - 1, min(coarse_points, model_points.shape[1]))
    coarse_model = model_points[:, stride.round().long().to(model_points.device)]
    coarse_model, coarse_observed, coarse_weights = each(coarse_model), each(observed), each(weights)
    coarse = icp(
        coarse_model, coarse_observed, coarse_weights, starts, start_t, normals=each(normals),
        iterations=coarse_iterations, keep=keep, min_points=min_points,
    )  # fmt: skip
    coarse_scores = pose_score(
        coarse_model, coarse_observed, coarse_weights, coarse.rotations, coarse.translations,
        obj_points=each(obj_points), correspondence_weight=correspondence_weight, keep=keep,
    ).view(num, hypotheses)  # fmt: skip
    rows = torch.arange(num, device=rotations.device)
    best = coarse_scores.argmin(dim=1)
    refined = icp(
        model_points, observed, weights, coarse.rotations.view(num, hypotheses, 3, 3)[rows, best],
        coarse.translations.view(num, hypotheses, 3)[rows, best], normals=normals, iterations=iterations, keep=keep,
        min_points=min_points,
    )  # fmt: skip
    R = torch.where(refined.valid[:, None, None], refined.rotations, rotations)
    t = torch.where(refined.valid[:, None], refined.translations, translations)
    scores = pose_score(
        model_points, observed, weights, R, t, obj_points=obj_points, correspondence_weight=correspondence_weight, keep=keep
    )
    return RigidFit(R, t, refined.valid), scores


def fit_rigid_horn_irls(
    obj_points: Tensor,
    cam_points: Tensor,
    weights: Tensor,
    *,
    iterations: int = 10,
    scale: float = 0.01,
    squarings: int = 24,
    min_points: int = 3,
) -> RigidFit:
    """:func:`fit_rigid_irls` with operators that ONNX has: Horn's quaternion method, no SVD.

    The same Cauchy re-weighting as :func:`fit_rigid_irls` (the same weights, scale and lower
    median of the counted residuals), but each weighted fit takes the rotation from the
    eigenvector of the largest eigenvalue of Horn's symmetric 4x4 matrix (Horn, JOSA A 1987),
    found by ``squarings`` repeated squarings of that matrix shifted to be positive
    semi-definite: power iteration with ``2**squarings`` steps in fixed work. The median is a
    sort and a gather. Tracing (``torch.jit.trace``, ``torch.onnx.export``) records a graph
    without data-dependent control flow; eager, it agrees with :func:`fit_rigid_irls` up to
    rounding unless the two largest eigenvalues (nearly) tie, where the rotation is ambiguous.

    Convention: see the module docstring (``x_cam = R x_obj + t``, metres); the quaternion
    is ``(w, x, y, z)``.

    Args:
        obj_points (Tensor): ``[K, N, 3]`` object-frame points.
        cam_points (Tensor): ``[K, N, 3]`` their camera-frame correspondences.
        weights (Tensor): ``[K, N]`` non-negative prior weights.
        iterations (int): re-weighting steps.
        scale (float): the smallest residual scale, metres.
        squarings (int): squarings of Horn's matrix per fit.
        min_points (int): a fit with fewer points of positive weight is not valid.

    Returns:
        RigidFit: ``rotations [K, 3, 3]``, ``translations [K, 3]`` (the dtype of
        ``obj_points``) and ``valid [K]``.
    """
    _check_correspondences(obj_points, cam_points, weights)
    _check_min_points(min_points)
    if iterations < 0 or not scale > 0 or squarings < 1:
        raise ValueError(
            f"iterations must be >= 0, scale > 0 metres and squarings >= 1, got {iterations}, {scale} and {squarings}"
        )
    obj, cam, prior = obj_points.to(_FIT_DTYPE), cam_points.to(_FIT_DTYPE), weights.to(_FIT_DTYPE)
    counted = prior > 0
    count = counted.sum(dim=-1)
    pose = _horn(obj, cam, prior, squarings)
    for _ in range(iterations):
        residual = _residuals(pose, obj, cam)
        # the lower median of the counted residuals (torch.nanmedian's), by a sort: uncounted
        # residuals sort last as +inf
        ordered = torch.where(counted, residual, torch.full_like(residual, float("inf"))).sort(dim=-1).values
        middle = ((count - 1).clamp_min(0) // 2)[:, None]
        spread = torch.where(count > 0, ordered.gather(-1, middle)[:, 0], torch.full_like(ordered[:, 0], scale))
        spread = (1.4826 * spread).clamp_min(scale)
        pose = _horn(obj, cam, prior / (1 + (residual / spread[:, None]).square()), squarings)
    return _result(pose, count >= min_points, obj_points.dtype)


def _horn(obj_points: Tensor, cam_points: Tensor, weights: Tensor, squarings: int) -> Tensor:
    """``R``, ``t`` as one ``[K, 3, 4]`` tensor minimising ``sum w ||R o + t - c||^2``, by Horn's
    quaternion method with the top eigenvector found by repeated squaring."""
    total = weights.sum(dim=-1, keepdim=True).clamp_min(1e-12)
    w = (weights / total)[..., None]
    obj_mean = (w * obj_points).sum(dim=-2)
    cam_mean = (w * cam_points).sum(dim=-2)
    # S[a, b] = sum_n w_n (o_n - o_mean)[a] (c_n - c_mean)[b]
    S = ((obj_points - obj_mean[:, None]) * w).transpose(-1, -2) @ (cam_points - cam_mean[:, None])
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = (row.unbind(-1) for row in S.unbind(-2))
    horn = torch.stack(
        (
            sxx + syy + szz, syz - szy, szx - sxz, sxy - syx,
            syz - szy, sxx - syy - szz, sxy + syx, szx + sxz,
            szx - sxz, sxy + syx, syy - sxx - szz, syz + szy,
            sxy - syx, szx + sxz, syz + szy, szz - sxx - syy,
        ),
        dim=-1,
    ).reshape(-1, 4, 4)  # fmt: skip
    # shifted by its Frobenius norm (at least its spectral radius), the matrix is positive
    # semi-definite with the same top eigenvector; each squaring, rescaled, doubles the power
    eye = torch.eye(4, dtype=horn.dtype, device=horn.device)
    power = horn + horn.flatten(1).norm(dim=-1)[:, None, None] * eye
    for _ in range(squarings):
        power = power @ power
        power = power / power.flatten(1).norm(dim=-1).clamp_min(1e-300)[:, None, None]
    # power ~ v v^T: its column of largest norm is the eigenvector v, up to sign
    column = power.norm(dim=-2).argmax(dim=-1)
    quaternion = power.gather(-1, column[:, None, None].expand(-1, 4, 1))[..., 0]
    R = quaternion_to_rotation_matrix(quaternion)
    t = cam_mean - (R @ obj_mean[..., None])[..., 0]
    return torch.cat((R, t[..., None]), dim=-1)

