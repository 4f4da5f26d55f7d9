"""The three pose errors of the BOP score: MSSD, MSPD and VSD.

As the BOP toolkit's ``pose_error.py``: each function compares estimated poses with
ground-truth poses of one object and knows nothing of images, targets or thresholds (those are
:mod:`~uni6d_tv.metrics.bop_scores`' and :class:`~uni6d_tv.metrics.BopScorer`'s). The
definitions are the BOP 2019 challenge page's and Hodaň et al.'s ("BOP: Benchmark for 6D Object
Pose Estimation", ECCV 2018; "BOP Challenge 2020 on 6D Object Localization", ECCV Workshops
2020); see :mod:`uni6d_tv.metrics.bop` for the score they enter.

Convention: metres; ``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with integer
centres. MSSD is returned in metres, MSPD in pixels, VSD is a fraction in ``[0, 1]``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from ..geometry import project, transform_points
from .pose_errors import DEFAULT_CHUNK_SIZE, _check_chunk_size

__all__ = ["BOP_ERROR_TYPES", "BOP_VSD_DELTA", "BOP_VSD_TAUS", "mssd_error", "mspd_error", "vsd_error"]

#: The three pose errors of the BOP 2019-2020 score, in the order of ``AR``.
BOP_ERROR_TYPES = ("vsd", "mssd", "mspd")
#: VSD's tolerance of the visibility test, **metres** (BOP's 15 mm, all datasets but ITODD's 5 mm).
BOP_VSD_DELTA = 0.015
# the ten steps 0.05, 0.10, ..., 0.50 of BOP's tolerances and thresholds
_TENTHS = tuple(round(0.05 * k, 2) for k in range(1, 11))
#: VSD's misalignment tolerances, **fractions of the object diameter**.
BOP_VSD_TAUS = _TENTHS


# --- MSSD, MSPD --------------------------------------------------------------------------------


def _paired_inputs(
    poses: Sequence[Tensor], points: Tensor, sym_R: Tensor, sym_t: Tensor, chunk_size: int
) -> Tuple[int, Tensor, Tensor, Tuple[Tensor, ...]]:
    """The checked inputs of MSSD and MSPD: ``N``, the points in float64, the ``[S, P, 3]``
    symmetric points and the poses ``R_pred, t_pred, R_gt, t_gt`` in the points' dtype and device."""
    R_pred, t_pred, R_gt, t_gt = poses
    _check_chunk_size(chunk_size)
    n = R_pred.shape[0] if R_pred.ndim == 3 else -1
    if not (
        n >= 0
        and R_pred.shape == R_gt.shape == (n, 3, 3)
        and t_pred.shape == t_gt.shape == (n, 3)
        and points.ndim == 2
        and points.shape[-1] == 3
        and points.shape[0] > 0
    ):
        raise ValueError(
            "expected R_pred, R_gt [N, 3, 3], t_pred, t_gt [N, 3] (metres) and points [P, 3] with P >= 1, got "
            f"{tuple(R_pred.shape)}, {tuple(R_gt.shape)}, {tuple(t_pred.shape)}, {tuple(t_gt.shape)}, {tuple(points.shape)}"
        )
    if sym_R.ndim != 3 or sym_R.shape[1:] != (3, 3) or sym_t.shape != (sym_R.shape[0], 3) or sym_R.shape[0] == 0:
        raise ValueError(
            f"symmetries must be [S, 3, 3] rotations and [S, 3] translations, S >= 1 (the identity included), "
            f"got {tuple(sym_R.shape)} and {tuple(sym_t.shape)}"
        )
    points = points.to(torch.float64)
    symmetric = transform_points(sym_R.to(points), sym_t.to(points), points)  # [S, P, 3]
    return n, points, symmetric, tuple(x.to(points) for x in poses)


def _blocks(n: int, per_item: int, chunk_size: int) -> Iterable[slice]:
    step = max(1, chunk_size // max(1, per_item))
    return (slice(i, i + step) for i in range(0, n, step))


def mssd_error(
    R_pred: Tensor,
    t_pred: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    points: Tensor,
    sym_R: Tensor,
    sym_t: Tensor,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Tensor:
    """MSSD: the maximum symmetry-aware surface distance, in metres.

    Definition (the BOP 2019 challenge page): ``min_S max_x ||(R x + t) - (R* (S_R x + S_t) + t*)||``
    over the model points ``x`` (BOP: the ``models_eval`` vertices) and the symmetry
    transformations ``S`` (:func:`~uni6d_tv.metrics.symmetry_transforms`). It is computed in
    the ground truth's frame, ``||R*^T (R x + t - t*) - S x||``, so the symmetric points are
    posed once per object.

    Args:
        R_pred, t_pred, R_gt, t_gt (Tensor): ``[N, 3, 3]`` and ``[N, 3]`` (metres) estimated
            and ground-truth poses, paired.
        points (Tensor): ``[P, 3]`` model points, object frame, metres.
        sym_R, sym_t (Tensor): ``[S, 3, 3]``, ``[S, 3]`` symmetry transformations (metres).
        chunk_size (int): the most point distances held at once.

    Returns:
        Tensor: ``[N]`` errors in metres, float64, on ``points``' device.
    """
    inputs = _paired_inputs((R_pred, t_pred, R_gt, t_gt), points, sym_R, sym_t, chunk_size)
    n, points, symmetric, (R_pred, t_pred, R_gt, t_gt) = inputs
    # R*^T (R x + t - t*) = (R*^T R) x + R*^T (t - t*)
    A = R_gt.transpose(-1, -2) @ R_pred
    b = (R_gt.transpose(-1, -2) @ (t_pred - t_gt)[..., None]).squeeze(-1)
    errors = []
    for block in _blocks(n, symmetric.shape[0] * symmetric.shape[1], chunk_size):
        posed = transform_points(A[block], b[block], points)  # [n, P, 3]
        distance = (posed[:, None] - symmetric[None]).norm(dim=-1)  # [n, S, P]
        errors.append(distance.amax(dim=-1).amin(dim=-1))
    return torch.cat(errors) if errors else points.new_zeros(0)


def mspd_error(
    R_pred: Tensor,
    t_pred: Tensor,
    R_gt: Tensor,
    t_gt: Tensor,
    K: Tensor,
    points: Tensor,
    sym_R: Tensor,
    sym_t: Tensor,
    *,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
) -> Tensor:
    """MSPD: the maximum symmetry-aware projection distance, in pixels.

    MSSD's distance taken in the image (the BOP 2019 challenge page):
    ``min_S max_x ||proj(K, R x + t) - proj(K, R* (S_R x + S_t) + t*)||`` over the model
    points and the symmetry transformations. The BOP thresholds are pixels of a 640 px wide
    image: :class:`~uni6d_tv.metrics.BopScorer` multiplies the error by ``640 / width`` before
    comparing. A point behind the camera, which has no image, is projected with its depth
    clamped to ``1e-9`` m (:func:`uni6d_tv.geometry.project`), where the toolkit divides by the
    depth as is.

    Args:
        R_pred, t_pred, R_gt, t_gt (Tensor): paired poses, see :func:`mssd_error`.
        K (Tensor): ``[3, 3]`` intrinsics shared by the pairs, or ``[N, 3, 3]``.
        points (Tensor): ``[P, 3]`` model points, object frame, metres.
        sym_R, sym_t (Tensor): ``[S, 3, 3]``, ``[S, 3]`` symmetry transformations (metres).
        chunk_size (int): the most point distances held at once.

    Returns:
        Tensor: ``[N]`` errors in pixels, float64.
    """
    inputs = _paired_inputs((R_pred, t_pred, R_gt, t_gt), points, sym_R, sym_t, chunk_size)
    n, points, symmetric, (R_pred, t_pred, R_gt, t_gt) = inputs
    K = torch.as_tensor(K).to(points)
    if K.shape not in ((3, 3), (n, 3, 3)):
        raise ValueError(f"K must be [3, 3] or [N, 3, 3] with N={n}, got {tuple(K.shape)}")
    K = K.expand(n, 3, 3)
    errors = []
    for block in _blocks(n, 2 * symmetric.shape[0] * symmetric.shape[1], chunk_size):
        estimated = project(transform_points(R_pred[block], t_pred[block], points), K[block])  # [n, P, 2]
        truth = project(transform_points(R_gt[block, None], t_gt[block, None], symmetric), K[block, None])  # [n, S, P, 2]
        errors.append((estimated[:, None] - truth).norm(dim=-1).amax(dim=-1).amin(dim=-1))
    return torch.cat(errors) if errors else points.new_zeros(0)


# --- VSD ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _DistanceCrop:
    """A rendered distance image (ray length to the surface, metres, 0 = none) inside a box."""

    u0: int
    v0: int
    distance: np.ndarray  # [h, w] float64


def _ray_lengths(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """``[H, W]`` length of each pixel's ray per unit of depth: distance = depth * this."""
    from ..renderer import pixel_rays

    vs, us = np.mgrid[0:height, 0:width]
    return np.linalg.norm(pixel_rays(K, us.ravel(), vs.ravel()), axis=1).reshape(height, width)


def _vsd_from_crops(
    test_distance: np.ndarray,
    estimated: Optional[_DistanceCrop],
    truth: Optional[_DistanceCrop],
    delta: float,
    taus: np.ndarray,
) -> np.ndarray:
    """``[T]`` VSD errors, each ``tau`` in metres; crops of None saw nothing."""
    crops = [c for c in (estimated, truth) if c is not None]
    if not crops:
        return np.ones(len(taus))
    u0, v0 = min(c.u0 for c in crops), min(c.v0 for c in crops)
    u1 = max(c.u0 + c.distance.shape[1] for c in crops)
    v1 = max(c.v0 + c.distance.shape[0] for c in crops)

    def window(crop: Optional[_DistanceCrop]) -> np.ndarray:
        out = np.zeros((v1 - v0, u1 - u0))
        if crop is not None:
            h, w = crop.distance.shape
            out[crop.v0 - v0 : crop.v0 - v0 + h, crop.u0 - u0 : crop.u0 - u0 + w] = crop.distance
        return out

    d_est, d_gt, d_test = window(estimated), window(truth), test_distance[v0:v1, u0:u1]
    missing = d_test == 0
    # the BOP 2019 visibility: a pixel of missing depth counts as visible
    visible_gt = (d_gt > 0) & ((d_gt - d_test <= delta) | missing)
    visible_est = ((d_est > 0) & ((d_est - d_test <= delta) | missing)) | (visible_gt & (d_est > 0))
    both = visible_gt & visible_est
    union = int((visible_gt | visible_est).sum())
    if union == 0:
        return np.ones(len(taus))
    misaligned = np.abs(d_gt[both] - d_est[both])[:, None] >= taus[None, :]
    return (misaligned.sum(axis=0) + (union - int(both.sum()))) / union


def vsd_error(
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    mesh: Any,
    diameter: float,
    *,
    delta: float = BOP_VSD_DELTA,
    taus: Sequence[float] = BOP_VSD_TAUS,
) -> np.ndarray:
    """VSD, the visible surface discrepancy of one estimate, for each misalignment tolerance.

    Definition (Hodaň et al., "BOP: Benchmark for 6D Object Pose Estimation", ECCV 2018,
    with the "step" cost and the BOP 2019 visibility): the model is rendered at both
    poses; ``D``, ``D*`` and ``D_I`` are the *distance* images (ray lengths, not depths) of
    the two renderings and of the test depth; the visible masks are
    ``V* = D* > 0 and (D* - D_I <= delta or D_I missing)`` and
    ``V = (D > 0 and (D - D_I <= delta or D_I missing)) or (V* and D > 0)``; then
    ``e = 1 - |{p in V and V*: |D(p) - D*(p)| < tau}| / |V or V*|``, and 1 when the union is
    empty. Rendering uses the package's ray caster (:class:`uni6d_tv.renderer.RaycastRenderer`).
    The ray lengths come from ``K^-1`` exactly (a skewed ``K`` included; the toolkit ignores
    the skew, which BOP cameras do not have).
    This function scores one pair; :class:`~uni6d_tv.metrics.BopScorer` renders each pose once
    and scores all pairs of an image from the same renderings.

    Args:
        R_pred, t_pred, R_gt, t_gt (ndarray): ``[3, 3]`` and ``[3]`` (metres) poses.
        depth (ndarray): ``[H, W]`` test depth image, metres, 0 = missing.
        K (ndarray): ``[3, 3]`` intrinsics.
        mesh (trimesh.Trimesh): the object's surface (BOP: the ``models_eval`` mesh), metres.
        diameter (float): the object diameter, metres.
        delta (float): the visibility tolerance, **metres** (BOP: 0.015).
        taus (Sequence[float]): misalignment tolerances, **fractions of the diameter**.

    Returns:
        ndarray: ``[T]`` errors in ``[0, 1]``, one per ``tau``.
    """
    from ..renderer import RaycastRenderer

    depth = np.asarray(depth, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be an [H, W] image in metres, got shape {depth.shape}")
    height, width = depth.shape
    view = _CropRenderer(RaycastRenderer({0: mesh}), {0: np.asarray(mesh.vertices, dtype=np.float64)})
    lengths = _ray_lengths(K, width, height)
    crops = [
        view.render(0, np.asarray(R, np.float64), np.asarray(t, np.float64), K, lengths)
        for R, t in ((R_pred, t_pred), (R_gt, t_gt))
    ]
    return _vsd_from_crops(depth * lengths, crops[0], crops[1], delta, np.asarray(taus, dtype=np.float64) * diameter)


class _CropRenderer:
    """Renders one object's distance image inside its projected box only.

    The box is the projection of the mesh vertices (a ray can only hit the mesh inside their
    hull); the renderer is called with the principal point moved to the box corner, which is
    the same camera restricted to those pixels, so the arrays it fills are the box's size.
    """

    def __init__(self, renderer: Any, vertices: Mapping[int, np.ndarray]):
        self.renderer = renderer
        self.vertices = vertices

    def render(
        self, obj_id: int, R: np.ndarray, t: np.ndarray, K: np.ndarray, ray_lengths: np.ndarray
    ) -> Optional[_DistanceCrop]:
        """The distance crop of the object at ``(R, t)``; ``None`` when no pixel can see it."""
        height, width = ray_lengths.shape
        camera = self.vertices[obj_id] @ R.T + t
        in_front = camera[:, 2] > 0
        if not in_front.any():
            return None
        if in_front.all():
            uv = camera @ K.T
            uv = uv[:, :2] / uv[:, 2:]
            u0, v0 = (max(int(np.floor(uv[:, i].min())), 0) for i in (0, 1))
            u1 = min(int(np.ceil(uv[:, 0].max())) + 1, width)
            v1 = min(int(np.ceil(uv[:, 1].max())) + 1, height)
            if u0 >= u1 or v0 >= v1:
                return None
        else:  # the object crosses the camera plane: its projection is unbounded
            u0, v0, u1, v1 = 0, 0, width, height
        shifted = K.copy()
        shifted[0, 2] -= u0
        shifted[1, 2] -= v0
        depth = self.renderer.render([obj_id], R[None], t[None], shifted, u1 - u0, v1 - v0).depth
        return _DistanceCrop(u0, v0, depth.astype(np.float64) * ray_lengths[v0:v1, u0:u1])


def _sphere_projections_overlap(radius: float, t_a: np.ndarray, t_b: np.ndarray) -> bool:
    """The BOP toolkit's quick test whether two bounding spheres' images overlap (approximately)."""
    if t_a[2] == 0 or t_b[2] == 0:
        return False
    distance = np.linalg.norm(t_a[:2] / t_a[2] - t_b[:2] / t_b[2])
    return bool(distance < radius * (1.0 / t_a[2] + 1.0 / t_b[2]))
