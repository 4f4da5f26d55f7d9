"""Pose from 3D-3D correspondences and depth: rigid fits, a robust fit, ICP and the refinement
on a frame's depth, all batched.

Every function is pure torch, batched over detections (the leading ``K``), and runs on the
device of its input (CPU or CUDA, no compiled extension).

Uni6D's abc head predicts object coordinates on each detection's ``M x M`` RoI grid; the
frame's camera points sampled on the same grid (:func:`sample_roi_grid`) are their
correspondences. :func:`fit_rigid` (weighted Kabsch), :func:`fit_rigid_irls` and
:func:`fit_rigid_ransac` turn them into poses. :func:`refine_on_depth` refines poses against
the frame's depth inside each detection's mask at full resolution (:func:`sample_box_points`,
:func:`visible_model_points`), from one start or many; :func:`icp` refines against observed
points given directly; :func:`depth_residual` and :func:`correspondence_residual` score how
well a pose explains them.

Every function checks its inputs at entry: weights must be finite and non-negative, starting
rotations proper; a point that is NaN or inf counts as weight 0, so that it costs its own
row's fit at most, and a row whose fit fails is marked invalid, never the batch. Every
returned rotation is proper.

Convention: metres; OpenCV camera frame; a pose maps object to camera,
``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with pixel centres at integers
(see :mod:`uni6d_tv.geometry`). A *weight* of 0 marks a point that does not count (missing
depth, background): weights are never negative.
"""

from __future__ import annotations

import itertools
import math
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from .geometry import quaternion_to_rotation_matrix, transform_points

__all__ = [
    "RigidFit",
    "fit_rigid",
    "fit_rigid_irls",
    "fit_rigid_ransac",
    "sample_roi_grid",
    "roi_grid_pixels",
    "nearest_model_points",
    "icp",
    "cube_rotations",
    "depth_residual",
    "correspondence_residual",
    "ObservedPoints",
    "Correspondences",
    "sample_box_points",
    "pasted_mask_values",
    "distinct_pixel_count",
    "visible_model_points",
    "refine_on_depth",
    "fit_rigid_horn_irls",
]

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


def _check_weights(weights: Tensor) -> None:
    if not weights.is_floating_point() and weights.dtype != torch.bool:
        raise TypeError(f"weights must be a float tensor, got {weights.dtype}")
    if weights.numel() and not (torch.isfinite(weights).all() and (weights >= 0).all()):
        raise ValueError("weights must be finite and non-negative (0 excludes a point); got NaN, inf or negative values")


def _finite_rows(weights: Tensor, *points: Tensor) -> Tuple[Tensor, ...]:
    """Points that are NaN or inf get weight 0 (and the value 0), so that they cost their own
    row its fit at worst, never the batch's."""
    finite = torch.ones_like(weights, dtype=torch.bool)
    for p in points:
        finite &= torch.isfinite(p).all(dim=-1)
    if bool(finite.all()):
        return (weights, *points)
    return (weights * finite, *(torch.where(finite[..., None], p, torch.zeros_like(p)) for p in points))


def _check_correspondences(obj_points: Tensor, cam_points: Tensor, weights: Tensor) -> Tuple[Tensor, Tensor, Tensor]:
    """Shapes and weights checked; returns the correspondences with non-finite points weighted 0."""
    if obj_points.ndim != 3 or obj_points.shape[-1] != 3:
        raise ValueError(f"obj_points must be [K, N, 3] object-frame points, got shape {tuple(obj_points.shape)}")
    if cam_points.shape != obj_points.shape:
        raise ValueError(
            f"cam_points must be [K, N, 3] like obj_points {tuple(obj_points.shape)}, got {tuple(cam_points.shape)}"
        )
    if weights.shape != obj_points.shape[:2]:
        raise ValueError(f"weights must be [K, N] = {tuple(obj_points.shape[:2])}, got {tuple(weights.shape)}")
    if torch.jit.is_tracing() or torch.compiler.is_compiling():
        # a traced graph (fit_rigid_horn_irls in ONNX) keeps no data-dependent checks
        return obj_points, cam_points, weights
    _check_weights(weights)
    weights, obj_points, cam_points = _finite_rows(weights.to(obj_points.dtype), obj_points, cam_points)
    return obj_points, cam_points, weights


def _check_min_points(min_points: int) -> None:
    if min_points < 3:
        raise ValueError(f"min_points must be >= 3 (a rigid fit needs three points), got {min_points}")


def _kabsch(obj_points: Tensor, cam_points: Tensor, weights: Tensor) -> Tensor:
    """``R``, ``t`` as one ``[..., 3, 4]`` tensor minimising ``sum w ||R o + t - c||^2``; any batch dims."""
    # normalised by the true total: the fit does not depend on the weights' scale, however small
    total = weights.sum(dim=-1, keepdim=True)
    w = (weights / torch.where(total > 0, total, torch.ones_like(total)))[..., None]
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
    obj_points, cam_points, weights = _check_correspondences(obj_points, cam_points, weights)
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
    obj_points, cam_points, weights = _check_correspondences(obj_points, cam_points, weights)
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
    obj_points, cam_points, weights = _check_correspondences(obj_points, cam_points, weights)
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
    pixel = roi_grid_pixels(boxes, M, images.shape[-2:])
    sampled = images.flatten(2)[image_index[:, None], :, pixel]  # [K, M*M, C]
    return sampled.permute(0, 2, 1).reshape(boxes.shape[0], images.shape[1], M, M)


def roi_grid_pixels(boxes: Tensor, M: int, image_size: Tuple[int, int]) -> Tensor:
    """``[K, M*M]`` int64 flat pixel index ``v * W + u`` of each cell of :func:`sample_roi_grid`.

    Args:
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)``.
        M (int): grid side.
        image_size (tuple[int, int]): the image's ``(H, W)``.

    Returns:
        Tensor: ``[K, M*M]``, rows of cells first.
    """
    height, width = image_size
    steps = (torch.arange(M, dtype=boxes.dtype, device=boxes.device) + 0.5) / M
    x1, y1, x2, y2 = boxes.unbind(-1)
    u = (x1[:, None] + steps * (x2 - x1)[:, None]).round().long().clamp(0, width - 1)  # [K, M]
    v = (y1[:, None] + steps * (y2 - y1)[:, None]).round().long().clamp(0, height - 1)
    return (v[:, :, None] * width + u[:, None, :]).flatten(1)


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
    if model_points.ndim != 3 or model_points.shape[0] != num or model_points.shape[-1] != 3 or model_points.shape[1] == 0:
        raise ValueError(f"model_points must be [K={num}, P, 3] with P >= 1, got {tuple(model_points.shape)}")
    if observed.ndim != 3 or observed.shape[-1] != 3 or weights.shape != observed.shape[:2]:
        raise ValueError(
            f"observed must be [K, N, 3] with weights [K, N], got {tuple(observed.shape)} and {tuple(weights.shape)}"
        )
    if not torch.isfinite(model_points).all():
        raise ValueError("model_points holds NaN or inf")
    _check_weights(weights)
    _check_start_pose(R, t, num, "the pose")
    weights, observed = _finite_rows(weights.to(observed.dtype), observed)
    return observed, weights


def _check_pose(R: Tensor, t: Tensor, num: int) -> None:
    if R.shape != (num, 3, 3) or t.shape != (num, 3):
        raise ValueError(f"the pose must be R [K={num}, 3, 3] and t [K, 3], got {tuple(R.shape)} and {tuple(t.shape)}")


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
        zero = torch.zeros_like(first[:, 0])
        cross_block = torch.stack(
            (zero, -first[:, 2], first[:, 1], first[:, 2], zero, -first[:, 0], -first[:, 1], first[:, 0], zero), dim=-1
        ).view(-1, 3, 3)  # sum lam [arm]x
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


# --- refinement on the full-resolution depth ----------------------------------------------------


class ObservedPoints(NamedTuple):
    """Depth points sampled inside each detection's box (:func:`sample_box_points`).

    Attributes:
        points (Tensor): ``[K, N, 3]`` camera-frame points (metres).
        normals (Tensor): ``[K, N, 3]`` their unit normals, facing the camera; zero where unknown.
        weights (Tensor): ``[K, N]`` mask probability where it reaches the mask threshold, times
            valid depth, times "not on a depth edge"; 0 excludes a point.
        pixels (Tensor): ``[K, N]`` int64 flat index ``v * W + u`` of each point's pixel in its
            image, ``-1`` for lattice slots the box is too small to fill.
    """

    points: Tensor
    normals: Tensor
    weights: Tensor
    pixels: Tensor


def _check_box_inputs(camera_points: Tensor, mask_probs: Tensor, boxes: Tensor, image_index: Tensor) -> None:
    if camera_points.ndim != 4 or camera_points.shape[1] != 3:
        raise ValueError(f"camera_points must be [B, 3, H, W] camera points (x, y, d) in metres, got {tuple(camera_points.shape)}")
    num = boxes.shape[0] if boxes.ndim == 2 else -1
    if boxes.ndim != 2 or boxes.shape[-1] != 4:
        raise ValueError(f"boxes must be [K, 4] (x1, y1, x2, y2) in the camera points' pixels, got {tuple(boxes.shape)}")
    if mask_probs.ndim != 3 or mask_probs.shape[0] != num or mask_probs.shape[1] != mask_probs.shape[2]:
        raise ValueError(f"mask_probs must be [K={num}, M, M] box-local mask probabilities, got {tuple(mask_probs.shape)}")
    if image_index.shape != (num,) or image_index.dtype not in (torch.int32, torch.int64):
        raise ValueError(f"image_index must be [K={num}] integer image indices, got {image_index.dtype} {tuple(image_index.shape)}")
    if num and (int(image_index.min()) < 0 or int(image_index.max()) >= camera_points.shape[0]):
        raise ValueError(f"image_index must lie in 0..{camera_points.shape[0] - 1} (B images), got {image_index.tolist()}")
    for name, value in (("camera_points", camera_points), ("mask_probs", mask_probs), ("boxes", boxes)):
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} holds NaN or inf; missing depth must be 0, not NaN")
    if (camera_points[:, 2] < 0).any():
        raise ValueError("camera_points holds negative depth; missing depth must be 0")
    if ((mask_probs < 0) | (mask_probs > 1)).any():
        raise ValueError("mask_probs must be probabilities in [0, 1]")


def _lattice(boxes: Tensor, num_points: int) -> Tuple[Tensor, Tensor, Tensor]:
    """``[K, N]`` continuous ``(u, v)`` of an even lattice of at most ``num_points`` cells per box
    (never more cells along a side than the box has pixels), and which slots are used."""
    width = (boxes[:, 2] - boxes[:, 0]).clamp_min(1e-6)
    height = (boxes[:, 3] - boxes[:, 1]).clamp_min(1e-6)
    cols = (num_points * width / height).sqrt().round().clamp(1, num_points)
    cols = torch.minimum(cols, width.ceil()).clamp_min(1)
    rows = torch.minimum((num_points / cols).floor(), height.ceil()).clamp_min(1)
    slot = torch.arange(num_points, dtype=boxes.dtype, device=boxes.device)
    row, col = (slot[None] / cols[:, None]).floor(), slot[None] % cols[:, None]
    used = row < rows[:, None]
    u = boxes[:, :1] + (col + 0.5) * (width / cols)[:, None]
    v = boxes[:, 1:2] + (row + 0.5) * (height / rows)[:, None]
    return u, v, used


def pasted_mask_values(mask_probs: Tensor, boxes: Tensor, rows: Tensor, cols: Tensor) -> Tensor:
    """``[K, N]`` the probabilities that torchvision's ``paste_masks_in_image`` would give the
    pixels ``(rows, cols)`` of each detection, without pasting whole images.

    As torchvision does: the ``M x M`` mask is padded by one zero cell, its box widened to
    match and cut to whole pixels, and the padded mask resized bilinearly (``align_corners=False``)
    onto that box; pixels outside it get 0.

    Args:
        mask_probs (Tensor): ``[K, M, M]`` box-local mask probabilities.
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)``, pixels.
        rows (Tensor): ``[K, N]`` int64 pixel rows ``v``.
        cols (Tensor): ``[K, N]`` int64 pixel columns ``u``.

    Returns:
        Tensor: ``[K, N]`` in the dtype of ``mask_probs``.
    """
    size = mask_probs.shape[-1]
    padded = torch.nn.functional.pad(mask_probs, (1, 1, 1, 1))
    scale = float(size + 2) / size
    centre = (boxes[:, :2] + boxes[:, 2:]) * 0.5
    half = (boxes[:, 2:] - boxes[:, :2]) * 0.5 * scale
    corner_low, corner_high = (centre - half).to(torch.int64), (centre + half).to(torch.int64)
    extent = (corner_high - corner_low + 1).clamp_min(1)  # [K, 2] (w, h) in whole pixels

    def axis(pixel: Tensor, k: int) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        offset = pixel - corner_low[:, k : k + 1]
        inside = (offset >= 0) & (offset < extent[:, k : k + 1])
        ratio = (size + 2) / extent[:, k : k + 1].to(mask_probs.dtype)
        source = ((offset.to(mask_probs.dtype) + 0.5) * ratio - 0.5).clamp_min(0)
        low = source.floor().long().clamp(max=size + 1)
        return low, (low + 1).clamp(max=size + 1), source - low, inside

    x0, x1, fx, inside_x = axis(cols, 0)
    y0, y1, fy, inside_y = axis(rows, 1)
    flat = padded.flatten(1)
    side = size + 2

    def at(y: Tensor, x: Tensor) -> Tensor:
        return flat.gather(1, y * side + x)

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return (top * (1 - fy) + bottom * fy) * (inside_x & inside_y)


def sample_box_points(
    camera_points: Tensor,
    mask_probs: Tensor,
    boxes: Tensor,
    image_index: Tensor,
    *,
    num_points: int = 1024,
    mask_threshold: float = 0.5,
    normal_step: int = 2,
    max_slope: float = 75.0,
) -> ObservedPoints:
    """Observed points of each detection: an even lattice of its box at full resolution.

    Each lattice cell takes the pixel it falls in. A point's weight is the detection's mask
    probability there, as torchvision pastes masks (:func:`pasted_mask_values`), where that
    reaches ``mask_threshold``, times valid depth. Its normal is the
    cross product of the points ``normal_step`` pixels to either side along the row and the
    column, turned to face the camera. A point whose surface is steeper than ``max_slope``
    degrees to the viewing ray by those neighbours is dropped: that is a depth edge, where
    sensors mix foreground and background depth into points on neither.

    Convention: pixel ``(u, v) = (column, row)``; boxes are torchvision's ``(x1, y1, x2, y2)``,
    in which pixel ``u`` covers ``[u, u + 1)``.

    Args:
        camera_points (Tensor): ``[B, 3, H, W]`` camera points ``(x, y, d)`` of the frames at
            their full resolution (metres; 0 where depth is missing).
        mask_probs (Tensor): ``[K, M, M]`` box-local mask probabilities (Mask R-CNN's mask
            head's grid).
        boxes (Tensor): ``[K, 4]`` the detections' boxes in the camera points' pixels.
        image_index (Tensor): ``[K]`` int64, the image of each detection.
        num_points (int): lattice cells per box, at most.
        mask_threshold (float): mask probability below which a point does not count.
        normal_step (int): pixels between a point and the neighbours of its normal.
        max_slope (float): degrees; steeper surfaces count as depth edges.

    Returns:
        ObservedPoints: ``points``, ``normals``, ``weights`` ``[K, N]`` and ``pixels``, with
        ``N = num_points``.
    """
    _check_box_inputs(camera_points, mask_probs, boxes, image_index)
    if num_points < 1 or normal_step < 1 or not 0 < max_slope < 90 or not 0 <= mask_threshold <= 1:
        raise ValueError(
            f"num_points and normal_step must be >= 1, max_slope in (0, 90) degrees and mask_threshold in [0, 1], "
            f"got {num_points}, {normal_step}, {max_slope} and {mask_threshold}"
        )
    height, width = camera_points.shape[-2:]
    u, v, used = _lattice(boxes.to(torch.float64), num_points)
    col = u.floor().long().clamp(0, width - 1)
    row = v.floor().long().clamp(0, height - 1)
    flat = camera_points.flatten(2)  # [B, 3, H*W]

    def at(r: Tensor, c: Tensor) -> Tensor:
        pixel = r.clamp(0, height - 1) * width + c.clamp(0, width - 1)
        return flat[image_index[:, None], :, pixel]  # [K, N, 3]

    centre = at(row, col)
    step = normal_step
    left, right, up, down = at(row, col - step), at(row, col + step), at(row - step, col), at(row + step, col)
    normal = torch.linalg.cross(right - left, down - up, dim=-1)
    normal = torch.where((normal * centre).sum(-1, keepdim=True) > 0, -normal, normal)
    length = normal.norm(dim=-1, keepdim=True)
    normal = normal / length.clamp_min(1e-12)
    depths = torch.stack([p[..., 2] for p in (centre, left, right, up, down)])
    measured = (depths > 0).all(dim=0) & (length[..., 0] > 0)
    # the rays' angular step to the neighbours is exact whatever the depth, so the depth step a
    # surface at max_slope would give is known at each point
    ray = lambda p: p[..., :2] / p[..., 2:].clamp_min(1e-9)  # noqa: E731
    spread = torch.maximum((ray(right) - ray(left)).norm(dim=-1), (ray(down) - ray(up)).norm(dim=-1)) / 2
    limit = math.tan(math.radians(max_slope)) * centre[..., 2] * spread
    jump = (depths[1:] - depths[:1]).abs().amax(dim=0)
    smooth = jump <= limit
    prob = pasted_mask_values(mask_probs, boxes, row, col)
    inside = (col >= 0) & used
    weights = prob * (prob >= mask_threshold) * (measured & smooth & inside)
    pixels = torch.where(used, row * width + col, torch.full_like(row, -1))
    dtype = camera_points.dtype
    return ObservedPoints(centre.to(dtype), (normal * measured[..., None]).to(dtype), weights.to(dtype), pixels)


def distinct_pixel_count(pixels: Tensor, weights: Tensor) -> Tensor:
    """``[K]`` how many distinct pixels carry weight in each row (repeated samples count once).

    Args:
        pixels (Tensor): ``[K, N]`` int64 pixel indices.
        weights (Tensor): ``[K, N]`` weights; 0 excludes a sample.

    Returns:
        Tensor: ``[K]`` int64.
    """
    if pixels.shape != weights.shape or pixels.ndim != 2:
        raise ValueError(f"pixels and weights must both be [K, N], got {tuple(pixels.shape)} and {tuple(weights.shape)}")
    marked = torch.where(weights > 0, pixels, torch.full_like(pixels, -1)).sort(dim=1).values
    first = torch.ones_like(marked, dtype=torch.bool)
    first[:, 1:] = marked[:, 1:] != marked[:, :-1]
    return (first & (marked >= 0)).sum(dim=1)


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


# the coarse steps start far from the pose: a back face matched there pulls hardest, so they
# keep only the front layer; the fine steps keep every front point, for the accuracy
_COARSE_VISIBILITY = dict(cells=8, depth_margin=0.15, max_slope=0.0)
_FINE_VISIBILITY = dict(cells=16, depth_margin=0.05, max_slope=45.0)


class Correspondences(NamedTuple):
    """Object coordinates paired with camera points (e.g. the abc head's on its RoI grid).

    Attributes:
        obj_points (Tensor): ``[K, N, 3]`` object-frame points.
        cam_points (Tensor): ``[K, N, 3]`` their camera-frame correspondences.
        weights (Tensor): ``[K, N]`` non-negative weights.
    """

    obj_points: Tensor
    cam_points: Tensor
    weights: Tensor


def _stride(points: Tensor, count: int) -> Tensor:
    """``points[:, idx]`` at ``count`` evenly strided indices of the second dim (all if fewer)."""
    if points.shape[1] <= count:
        return points
    index = torch.linspace(0, points.shape[1] - 1, count, device=points.device).round().long()
    return points[:, index]


def _weighted_median(values: Tensor, weights: Tensor) -> Tensor:
    """``[K]`` median of each row's values that carry weight; NaN where none does."""
    masked = torch.where(weights > 0, values, torch.full_like(values, float("nan")))
    return masked.nanmedian(dim=-1).values


def _compact(observed: ObservedPoints) -> ObservedPoints:
    """The weighted points of each row first, truncated to the largest count of any row."""
    counted = observed.weights > 0
    order = counted.to(torch.int8).argsort(dim=1, descending=True, stable=True)[:, : max(int(counted.sum(1).max()), 1)]
    return ObservedPoints(*(x.gather(1, order[..., None].expand(-1, -1, 3)) if x.ndim == 3 else x.gather(1, order) for x in observed))


def _robust_icp(
    model_points: Tensor,
    observed: ObservedPoints,
    R: Tensor,
    t: Tensor,
    active: Tensor,
    *,
    iterations: int,
    keep: float,
    min_scale: float,
    tolerance: Tuple[float, float],
    point_weight: float,
    visibility: dict,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Point-to-plane ICP of the visible model points, with trimming and Cauchy weights; each
    row stops once a step moves it less than ``tolerance`` (radians, metres). Returns the
    poses and which rows failed (a non-finite step)."""
    failed = torch.zeros_like(active)
    running = active.clone()
    for _ in range(iterations):
        rows = torch.where(running)[0]
        if rows.numel() == 0:
            break
        model, Rr, tr = model_points[rows], R[rows], t[rows]
        points, normals, weights = observed.points[rows], observed.normals[rows], observed.weights[rows]
        visible = visible_model_points(model, Rr, tr, **visibility)
        # the visible points first, so the search covers only as many columns as the row with most
        order = visible.to(torch.int8).argsort(dim=1, descending=True, stable=True)[:, : int(visible.sum(1).max())]
        front = model.gather(1, order[..., None].expand(-1, -1, 3))
        matched, distance = nearest_model_points(front, Rr, tr, points, visible=visible.gather(1, order))
        kept = _trimmed(distance, weights, keep)
        residual = ((transform_points(Rr, tr, matched) - points) * normals).sum(dim=-1)
        spread = torch.nan_to_num(1.4826 * _weighted_median(residual.abs(), kept), nan=min_scale).clamp_min(min_scale)
        robust = kept / (1 + (residual / spread[:, None]).square())
        R_new, t_new = _point_to_plane_step(matched, points, normals, robust, Rr, tr, point_weight)
        finite = torch.isfinite(R_new).all(dim=(1, 2)) & torch.isfinite(t_new).all(dim=1)
        R_new = torch.where(finite[:, None, None], R_new, Rr)
        t_new = torch.where(finite[:, None], t_new, tr)
        cos = (((Rr.transpose(1, 2) @ R_new).diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
        settled = (torch.arccos(cos) < tolerance[0]) & ((t_new - tr).norm(dim=-1) < tolerance[1])
        R, t = R.index_copy(0, rows, R_new), t.index_copy(0, rows, t_new)
        failed = failed.index_copy(0, rows, failed[rows] | ~finite)
        running = running.index_copy(0, rows, running[rows] & finite & ~settled)
    return R, t, failed


def _recentred(model_points: Tensor, observed: ObservedPoints, R: Tensor, t: Tensor) -> Tensor:
    """Translations that put the visible model points' centroid on the observed points'."""
    visible = visible_model_points(model_points, R, t).to(model_points.dtype)
    model_centre = (visible[..., None] * transform_points(R, t, model_points)).sum(1) / visible.sum(1, keepdim=True).clamp_min(1)
    w = observed.weights
    observed_centre = (w[..., None] * observed.points).sum(1) / w.sum(1, keepdim=True).clamp_min(1e-12)
    has_points = (w > 0).any(dim=1, keepdim=True)
    return torch.where(has_points, t + observed_centre - model_centre, t)


def _start_score(model_points: Tensor, observed: ObservedPoints, R: Tensor, t: Tensor, keep: float, correspondences, weight: float) -> Tensor:
    """:func:`depth_residual` against the visible model points, plus ``weight`` times
    :func:`correspondence_residual` when correspondences are given."""
    score = depth_residual(model_points, observed.points, observed.weights, R, t, keep=keep, visible=True)
    if correspondences is not None and weight > 0:
        score = score + weight * correspondence_residual(*correspondences, R, t, keep=keep)
    return score


def _check_start_pose(R: Tensor, t: Tensor, num: int, what: str = "the starting pose") -> None:
    _check_pose(R, t, num)
    if not (torch.isfinite(R).all() and torch.isfinite(t).all()):
        raise ValueError(f"{what} holds NaN or inf")
    if num:
        R64 = R.detach().to(torch.float64)
        orthogonal = (R64 @ R64.transpose(1, 2) - torch.eye(3, dtype=R64.dtype, device=R64.device)).abs().amax(dim=(1, 2))
        det = torch.linalg.det(R64)
        bad = (orthogonal > 1e-3) | ((det - 1).abs() > 1e-3)
        if bad.any():
            rows = torch.where(bad)[0].tolist()
            raise ValueError(
                f"{what}: rows {rows[:8]} are not proper rotations (R R^T = I within 1e-3 and det R = +1; "
                f"det = {[round(float(d), 3) for d in det[bad][:8]]})"
            )


def refine_on_depth(
    model_points: Tensor,
    camera_points: Tensor,
    mask_probs: Tensor,
    boxes: Tensor,
    image_index: Tensor,
    rotations: Tensor,
    translations: Tensor,
    *,
    num_points: int = 1024,
    mask_threshold: float = 0.5,
    turns: Optional[Tensor] = None,
    correspondences: Optional[Correspondences] = None,
    correspondence_weight: float = 0.0,
    recentre: bool = True,
    coarse_points: int = 128,
    coarse_iterations: int = 10,
    iterations: int = 20,
    keep: float = 0.9,
    min_scale: float = 0.002,
    tolerance: Tuple[float, float] = (5e-4, 1e-4),
    point_weight: float = 0.1,
    fine_point_weight: float = 0.01,
    min_points: int = 16,
    observed: Optional[ObservedPoints] = None,
) -> RigidFit:
    """Refine poses against the frame's depth inside each detection's mask, at full resolution.

    1. **Observed points**: up to ``num_points`` per detection on an even lattice of its box
       (:func:`sample_box_points`), weighted by the mask probability and valid depth, with
       normals from the full-resolution depth; points on depth edges (mixed pixels along
       silhouettes) are dropped.
    2. **Starts**: the given pose, or with ``turns`` the given pose turned by each of them in
       the object frame (``R T_h``, the model's centroid kept where the given pose put it);
       with ``recentre`` each start's translation first moves the visible model points'
       centroid onto the observed points' (a coarse global step that takes out most of a
       translation error).
    3. **Coarse**: ``coarse_iterations`` ICP steps from every start on ``coarse_points`` model
       points and a quarter of the observed points; the start whose result leaves the
       smallest residual (the visible model's trimmed depth residual, plus
       ``correspondence_weight`` times the residual of ``correspondences``) is kept.
    4. **Fine**: ICP on every model point and observed point until a step moves the pose less
       than ``tolerance``, at most ``iterations`` steps; each detection stops on its own.

    Every ICP step pairs each observed point with the nearest model point that the camera
    sees under the current pose (:func:`visible_model_points`), so back faces never match the
    observed surface; drops the ``1 - keep`` farthest pairs; weights the rest by a Cauchy
    kernel of their point-to-plane residual (scale: 1.4826 times their median, at least
    ``min_scale``); and takes one Gauss-Newton point-to-plane step.

    Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``; boxes are in the camera
    points' pixels (torchvision's box convention, see :func:`sample_box_points`).

    Args:
        model_points (Tensor): ``[K, P, 3]`` each detection's object model points.
        camera_points (Tensor): ``[B, 3, H, W]`` the frames' camera points ``(x, y, d)`` at full
            resolution (metres; 0 where depth is missing).
        mask_probs (Tensor): ``[K, M, M]`` box-local mask probabilities.
        boxes (Tensor): ``[K, 4]`` ``(x1, y1, x2, y2)`` in the camera points' pixels.
        image_index (Tensor): ``[K]`` int64, the image of each detection.
        rotations (Tensor): ``[K, 3, 3]`` starting rotations (proper).
        translations (Tensor): ``[K, 3]`` starting translations (metres).
        num_points (int): observed points per detection, at most.
        mask_threshold (float): mask probability below which a pixel does not count.
        turns (Tensor, optional): ``[H, 3, 3]`` object-frame rotations to start from (e.g.
            :func:`cube_rotations`); default the given pose alone.
        correspondences (Correspondences, optional): for the choice among starts.
        correspondence_weight (float): their residual's weight in that choice, ``>= 0``.
        recentre (bool): the coarse translation step of 2.
        coarse_points (int): model points in the coarse steps.
        coarse_iterations (int): ICP steps from each start (0 skips the coarse stage).
        iterations (int): the fine stage's cap.
        keep (float): fraction of the weighted pairs kept each step, in ``(0, 1]``.
        min_scale (float): the robust kernel's smallest scale, metres (the depth noise).
        tolerance (tuple[float, float]): a detection stops once a step turns it less than
            ``tolerance[0]`` radians and moves it less than ``tolerance[1]`` metres.
        min_points (int): fewer distinct weighted pixels keep the starting pose, not valid.
        observed (ObservedPoints, optional): :func:`sample_box_points` of these inputs, when the
            caller has sampled them already (with ``num_points`` and ``mask_threshold``); refines
            of several starts on the same detections then sample once.

    Returns:
        RigidFit: ``rotations [K, 3, 3]`` (proper), ``translations [K, 3]`` and ``valid [K]``:
        False where fewer than ``min_points`` distinct pixels counted or a step failed; such
        rows hold the starting pose.
    """
    num = boxes.shape[0] if boxes.ndim == 2 else -1
    if model_points.ndim != 3 or model_points.shape[0] != num or model_points.shape[-1] != 3 or model_points.shape[1] == 0:
        raise ValueError(f"model_points must be [K={num}, P, 3] with P >= 1, got {tuple(model_points.shape)}")
    if not torch.isfinite(model_points).all():
        raise ValueError("model_points holds NaN or inf")
    _check_start_pose(rotations, translations, num)
    _check_min_points(min_points)
    if not (0 < keep <= 1) or iterations < 0 or coarse_iterations < 0 or coarse_points < 1 or not min_scale > 0:
        raise ValueError(
            f"keep must be in (0, 1], iterations and coarse_iterations >= 0, coarse_points >= 1 and min_scale > 0, "
            f"got {keep}, {iterations}, {coarse_iterations}, {coarse_points} and {min_scale}"
        )
    if not (math.isfinite(correspondence_weight) and correspondence_weight >= 0):
        raise ValueError(f"correspondence_weight must be finite and >= 0, got {correspondence_weight}")
    if turns is not None:
        if turns.ndim != 3 or turns.shape[1:] != (3, 3) or turns.shape[0] == 0:
            raise ValueError(f"turns must be [H, 3, 3] rotations, got shape {tuple(turns.shape)}")
        _check_start_pose(turns, torch.zeros(turns.shape[0], 3, dtype=turns.dtype, device=turns.device), turns.shape[0], "turns")
    if observed is None:
        observed = sample_box_points(
            camera_points, mask_probs, boxes, image_index, num_points=num_points, mask_threshold=mask_threshold
        )
    elif observed.weights.shape[0] != num or observed.points.shape != (*observed.weights.shape, 3):
        raise ValueError(
            f"observed must be sample_box_points of the K={num} detections, got points {tuple(observed.points.shape)} "
            f"and weights {tuple(observed.weights.shape)}"
        )
    if num == 0:
        return RigidFit(rotations, translations, torch.zeros(0, dtype=torch.bool, device=rotations.device))
    valid = distinct_pixel_count(observed.pixels, observed.weights) >= min_points
    dtype = rotations.dtype
    # one dtype, the camera points'; each Gauss-Newton step solves in float64 all the same
    work = camera_points.dtype
    model = model_points.to(work)
    R, t = rotations.to(work), translations.to(work)
    if turns is None:
        turns = torch.eye(3, dtype=R.dtype, device=R.device)[None]
    centroid = model.mean(dim=1)
    placed_centroid = (R @ centroid[..., None])[..., 0] + t
    R = (R[:, None] @ turns.to(R)[None]).flatten(0, 1)  # [K*H, 3, 3], detection-major
    t = placed_centroid.repeat_interleave(turns.shape[0], 0) - (R @ centroid.repeat_interleave(turns.shape[0], 0)[..., None])[..., 0]
    observed = _compact(observed)
    if recentre:
        # each start twice: as it is, and moved onto the observed points, for occlusion and a
        # truncated view shift the observed centroid and only the residual can tell which is right
        starts = turns.shape[0]
        model_h = model.repeat_interleave(starts, 0)
        observed_h = ObservedPoints(*(x.repeat_interleave(starts, 0) for x in observed))
        moved = _recentred(model_h, observed_h, R, t)
        R = torch.stack((R.view(num, starts, 3, 3), R.view(num, starts, 3, 3)), dim=2).flatten(0, 2)
        t = torch.stack((t.view(num, starts, 3), moved.view(num, starts, 3)), dim=2).flatten(0, 2)
    hypotheses = R.shape[0] // max(num, 1) if num else 1

    def each(x):
        return x if hypotheses == 1 else x.repeat_interleave(hypotheses, dim=0)

    starts_observed = ObservedPoints(*(each(x) for x in observed))
    starts_model = each(model)
    failed = torch.zeros(num * hypotheses, dtype=torch.bool, device=R.device)
    if coarse_iterations > 0:
        coarse_observed = ObservedPoints(*(x[:, ::4] for x in starts_observed))
        R, t, failed = _robust_icp(
            _stride(starts_model, coarse_points), coarse_observed, R, t, each(valid), iterations=coarse_iterations,
            keep=keep, min_scale=min_scale, tolerance=tolerance, point_weight=point_weight, visibility=_COARSE_VISIBILITY,
        )  # fmt: skip
    if hypotheses > 1:
        scores = _start_score(
            starts_model, starts_observed, R, t, keep,
            None if correspondences is None else Correspondences(*(each(x.to(work)) for x in correspondences)),
            correspondence_weight,
        ).view(num, hypotheses)  # fmt: skip
        scores = torch.where(failed.view(num, hypotheses), torch.full_like(scores, float("inf")), scores)
        best = scores.argmin(dim=1) + hypotheses * torch.arange(num, device=R.device)
        R, t, failed = R[best], t[best], failed[best]
    R, t, fine_failed = _robust_icp(
        model, observed, R, t, valid & ~failed, iterations=iterations, keep=keep, min_scale=min_scale,
        tolerance=tolerance, point_weight=fine_point_weight, visibility=_FINE_VISIBILITY,
    )
    valid = valid & ~failed & ~fine_failed
    R = torch.where(valid[:, None, None], R, rotations.to(work))
    t = torch.where(valid[:, None], t, translations.to(work))
    return RigidFit(R.to(dtype), t.to(translations.dtype), valid)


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
    obj_points, cam_points, weights = _check_correspondences(obj_points, cam_points, weights)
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
    total = weights.sum(dim=-1, keepdim=True)
    w = (weights / torch.where(total > 0, total, torch.ones_like(total)))[..., None]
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

