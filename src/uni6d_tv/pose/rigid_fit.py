"""Rigid fits from 3D-3D correspondences: least squares, robust (IRLS, RANSAC) and the
ONNX-exportable Horn IRLS, batched over detections; the checks every pose function shares.

Convention: metres; OpenCV camera frame; a pose maps object to camera,
``x_cam = R x_obj + t``; the quaternion is ``(w, x, y, z)`` (see :mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

import itertools
from typing import NamedTuple, Optional, Tuple

import torch
from torch import Tensor

from ..geometry import quaternion_to_rotation_matrix, transform_points

__all__ = ["RigidFit", "fit_rigid", "fit_rigid_irls", "fit_rigid_ransac", "fit_rigid_horn_irls", "cube_rotations"]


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
    if iterations < 0 or not scale > 0:
        raise ValueError(f"iterations must be >= 0 and scale > 0 metres, got {iterations} and {scale}")
    return _irls(obj_points, cam_points, weights, _kabsch, iterations=iterations, scale=scale, min_points=min_points)


def _irls(
    obj_points: Tensor, cam_points: Tensor, weights: Tensor, fit, *, iterations: int, scale: float, min_points: int
) -> RigidFit:
    """The Cauchy re-weighting of :func:`fit_rigid_irls`, with ``fit(obj, cam, weights)`` the
    weighted fit (``[K, 3, 4]``); only operators that ONNX has, so that a trace records it."""
    obj_points, cam_points, weights = _check_correspondences(obj_points, cam_points, weights)
    _check_min_points(min_points)
    obj, cam, prior = obj_points.to(_FIT_DTYPE), cam_points.to(_FIT_DTYPE), weights.to(_FIT_DTYPE)
    counted = prior > 0
    count = counted.sum(dim=-1)
    pose = fit(obj, cam, prior)
    for _ in range(iterations if prior.shape[-1] else 0):  # a median of no points is an error
        residual = _residuals(pose, obj, cam)
        # the lower median of the counted residuals (torch.nanmedian's), by a sort: uncounted
        # residuals sort last as +inf
        ordered = torch.where(counted, residual, torch.full_like(residual, float("inf"))).sort(dim=-1).values
        middle = ((count - 1).clamp_min(0) // 2)[:, None]
        spread = torch.where(count > 0, ordered.gather(-1, middle)[:, 0], torch.full_like(ordered[:, 0], scale))
        spread = (1.4826 * spread).clamp_min(scale)
        pose = fit(obj, cam, prior / (1 + (residual / spread[:, None]).square()))
    return _result(pose, count >= min_points, obj_points.dtype)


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
    if iterations < 0 or not scale > 0 or squarings < 1:
        raise ValueError(
            f"iterations must be >= 0, scale > 0 metres and squarings >= 1, got {iterations}, {scale} and {squarings}"
        )

    def fit(obj: Tensor, cam: Tensor, w: Tensor) -> Tensor:
        return _horn(obj, cam, w, squarings)

    return _irls(obj_points, cam_points, weights, fit, iterations=iterations, scale=scale, min_points=min_points)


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


def _check_pose(R: Tensor, t: Tensor, num: int) -> None:
    if R.shape != (num, 3, 3) or t.shape != (num, 3):
        raise ValueError(f"the pose must be R [K={num}, 3, 3] and t [K, 3], got {tuple(R.shape)} and {tuple(t.shape)}")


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
