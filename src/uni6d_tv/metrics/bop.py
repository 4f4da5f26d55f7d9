"""The BOP Challenge pose score: MSSD, MSPD, VSD and their Average Recall ``AR``.

Every method compares with this score on YCB-V, LM-O, T-LESS and the other BOP datasets since
2019: ``AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3`` (Hodaň et al., "BOP Challenge 2020 on 6D
Object Localization", ECCV Workshops 2020; the BOP 2019 challenge page). Each ``AR_e`` is the
recall of the estimates averaged over a range of thresholds of correctness of the pose error
``e``:

* **MSSD**, the maximum symmetry-aware surface distance (:func:`mssd_error`), thresholds
  ``0.05, 0.10, ..., 0.50`` times the object diameter;
* **MSPD**, the maximum symmetry-aware projection distance in pixels (:func:`mspd_error`),
  thresholds ``5, 10, ..., 50`` px for a 640 px wide image (the error is multiplied by
  ``640 / image width``);
* **VSD**, the visible surface discrepancy (:func:`vsd_error`, Hodaň et al., "BOP: Benchmark
  for 6D Object Pose Estimation", ECCV 2018), with ``delta = 15 mm`` and the misalignment
  tolerance ``tau = 0.05, ..., 0.50`` times the diameter, thresholds ``0.05, ..., 0.50``:
  ``AR_VSD`` averages the recall over the 10 x 10 pairs.

MSSD and MSPD take the minimum over the object's symmetry transformations
(:func:`symmetry_transforms`), read from ``models_info.json``, with each continuous symmetry
discretised so that no vertex moves more than 1 % of the diameter between steps. The errors are
computed on the vertices and meshes of ``models_eval/`` when the dataset has it, as BOP does.

:class:`BopScorer` scores estimates (:class:`~uni6d_tv.metrics.BopResult`, as read from any
method's BOP results CSV) against the ground truth of a split (:class:`BopImage`, loaded by
:func:`load_bop_images`):

* the **targets**: ``test_targets_bop19.json`` when given (``inst_count`` instances of each
  listed object per image); a ground-truth instance is a target only if it is at least
  ``visib_gt_min = 0.1`` visible (``visib_fract`` of ``scene_gt_info.json``, the BOP 2019
  rule, the toolkit's ``visib_gt_min = 0.1``); without a targets file every instance at
  least that visible is one. (Since 2024 the toolkit's default instead takes the
  ``inst_count`` most visible instances of each listed object; for the official target lists,
  made with the 10 % rule, both give the same instances.)
* per image and object, only the ``inst_count`` best-scoring estimates are evaluated (BOP's
  ``n_top = -1``); estimates of objects that are not targets of the image are ignored;
* the **matching**, for every threshold: estimates in decreasing score each take the
  still-unmatched target instance of their object with the smallest error strictly below the
  threshold; the recall is the number of matched targets over the number of targets.

Where the definitions leave a choice open, the BOP toolkit's (github.com/thodan/bop_toolkit,
``scripts/eval_bop19_pose.py``) is taken and said so where it is made. One difference
remains by construction: VSD's depth images come from this package's ray caster (a ray
through each pixel centre), not the toolkit's OpenGL rasteriser, so a silhouette's edge pixels
can differ; given the same rendered depth, the errors agree with the toolkit's.

Convention: metres and radians inside, as everywhere in uni6d_tv (BOP files are millimetres,
converted at load); ``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with integer
centres. MSSD is returned in metres, MSPD in pixels, VSD is a fraction in ``[0, 1]``; the
thresholds above are the only places where the diameter or the image width enter.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from ..geometry import project, transform_points
from .bop_results import BopResult
from .pose_errors import DEFAULT_CHUNK_SIZE, _check_chunk_size
from .._temporary_files import write_text_atomically
from .report import _percent

__all__ = [
    "BOP_ERROR_TYPES",
    "BOP_VSD_DELTA",
    "BOP_VSD_TAUS",
    "BOP_VSD_THRESHOLDS",
    "BOP_MSSD_THRESHOLDS",
    "BOP_MSPD_THRESHOLDS",
    "BOP_MSPD_REFERENCE_WIDTH",
    "BOP_MAX_SYM_DISC_STEP",
    "BOP_VISIB_GT_MIN",
    "BOP_TARGETS_NAME",
    "symmetry_transforms",
    "mssd_error",
    "mspd_error",
    "vsd_error",
    "BopImage",
    "read_bop_target_counts",
    "write_bop_target_counts",
    "load_bop_images",
    "open_bop_split",
    "BopScorer",
    "BopObjectScores",
    "BopScores",
]

#: The three pose errors of the BOP 2019-2020 score, in the order of ``AR``.
BOP_ERROR_TYPES = ("vsd", "mssd", "mspd")
#: VSD's tolerance of the visibility test, **metres** (BOP's 15 mm, all datasets but ITODD's 5 mm).
BOP_VSD_DELTA = 0.015
_TENTHS = tuple(round(0.05 * k, 2) for k in range(1, 11))
#: VSD's misalignment tolerances, **fractions of the object diameter**.
BOP_VSD_TAUS = _TENTHS
#: Thresholds of correctness of the VSD error (a fraction, unitless).
BOP_VSD_THRESHOLDS = _TENTHS
#: Thresholds of correctness of MSSD, **fractions of the object diameter**.
BOP_MSSD_THRESHOLDS = _TENTHS
#: Thresholds of correctness of MSPD, **pixels of a 640 px wide image**.
BOP_MSPD_THRESHOLDS = tuple(float(5 * k) for k in range(1, 11))
#: The image width the MSPD thresholds are given for.
BOP_MSPD_REFERENCE_WIDTH = 640
#: Largest step of a discretised continuous symmetry, a fraction of the diameter that the
#: vertex farthest from the axis may travel.
BOP_MAX_SYM_DISC_STEP = 0.01
#: Smallest visible fraction of a ground-truth instance that counts as a target.
BOP_VISIB_GT_MIN = 0.1
#: The file name of a BOP 2019 test-target list, in a dataset folder or beside a results file.
BOP_TARGETS_NAME = "test_targets_bop19.json"


# --- symmetries ------------------------------------------------------------------------------


def _axis_angle_matrices(axis: Tensor, angles: Tensor) -> Tensor:
    """``[A, 3, 3]`` rotations by ``angles`` (radians) about the unit ``axis`` [3] (Rodrigues)."""
    x, y, z = axis.tolist()
    cross = axis.new_tensor([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    cos, sin = angles.cos()[:, None, None], angles.sin()[:, None, None]
    eye = torch.eye(3, dtype=axis.dtype)
    return cos * eye + sin * cross + (1.0 - cos) * torch.outer(axis, axis)


def symmetry_transforms(
    symmetries_discrete: Union[Tensor, np.ndarray, Sequence] = (),
    symmetries_continuous: Sequence[Tuple[Sequence[float], Sequence[float]]] = (),
    *,
    max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP,
) -> Tuple[Tensor, Tensor]:
    """The symmetry transformations of an object, continuous symmetries discretised.

    Definition (BOP 2019 challenge page, "symmetry transformations"; the BOP toolkit's
    ``misc.get_symmetry_transformations``): the identity and each discrete symmetry ``S_d``,
    each composed with every step of every continuous symmetry, ``S = C_k S_d``. A continuous
    symmetry about ``axis`` through ``offset`` is discretised into
    ``n = ceil(pi / max_sym_disc_step)`` rotations by ``2 pi i / n``: the vertex farthest from
    the axis (at most half the diameter) then travels at most ``max_sym_disc_step`` diameters
    between steps. Each step is ``x -> R_i (x - offset) + offset``. Several continuous
    symmetries are listed one after another (not composed with each other), as the toolkit
    does; a transformation maps model points to model points, so a pose ``(R, t)`` and
    ``(R S_R, R S_t + t)`` look the same.

    Args:
        symmetries_discrete: ``[D, 4, 4]`` homogeneous transformations, translation in metres
            (:attr:`uni6d_tv.datasets.ObjectModel.symmetries_discrete`).
        symmetries_continuous: ``(axis [3], offset [3] metres)`` pairs
            (:attr:`uni6d_tv.datasets.ObjectModel.symmetries_continuous`).
        max_sym_disc_step (float): see above; BOP's 0.01.

    Returns:
        tuple[Tensor, Tensor]: ``[S, 3, 3]`` rotations and ``[S, 3]`` translations (metres),
        float64, the identity first.
    """
    if not (isinstance(max_sym_disc_step, (int, float)) and 0 < max_sym_disc_step <= math.pi):
        raise ValueError(f"max_sym_disc_step must be in (0, pi], got {max_sym_disc_step!r}")
    discrete = torch.as_tensor(np.asarray(symmetries_discrete, dtype=np.float64)).reshape(-1, 4, 4)
    if not torch.isfinite(discrete).all():
        raise ValueError("symmetries_discrete must be finite [D, 4, 4] transformations: they hold NaN or inf")
    R_discrete = torch.cat((torch.eye(3, dtype=torch.float64)[None], discrete[:, :3, :3]))
    t_discrete = torch.cat((torch.zeros(1, 3, dtype=torch.float64), discrete[:, :3, 3]))
    if not len(symmetries_continuous):
        return R_discrete, t_discrete
    steps = int(math.ceil(math.pi / max_sym_disc_step))
    angles = torch.arange(steps, dtype=torch.float64) * (2.0 * math.pi / steps)
    R_steps, t_steps = [], []
    for n, symmetry in enumerate(symmetries_continuous):
        try:
            axis, offset = (torch.as_tensor(np.asarray(v, dtype=np.float64).reshape(3)) for v in symmetry)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"continuous symmetry {n} must be (axis [3], offset [3]), got {symmetry!r}") from exc
        if not float(axis.norm()) > 0:
            raise ValueError(f"continuous symmetry {n} has a zero axis")
        R = _axis_angle_matrices(axis / axis.norm(), angles)
        R_steps.append(R)
        t_steps.append(offset - R @ offset)
    R_continuous, t_continuous = torch.cat(R_steps), torch.cat(t_steps)
    # for each discrete symmetry (identity first), each continuous step: C R_d, C t_d + t_c
    R = R_continuous[None] @ R_discrete[:, None]
    t = (R_continuous[None] @ t_discrete[:, None, :, None]).squeeze(-1) + t_continuous[None]
    return R.reshape(-1, 3, 3), t.reshape(-1, 3)


# --- MSSD, MSPD --------------------------------------------------------------------------------


def _check_pairs(R_pred: Tensor, t_pred: Tensor, R_gt: Tensor, t_gt: Tensor, points: Tensor) -> int:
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
    return n


def _symmetric_points(points: Tensor, sym_R: Tensor, sym_t: Tensor) -> Tensor:
    if sym_R.ndim != 3 or sym_R.shape[1:] != (3, 3) or sym_t.shape != (sym_R.shape[0], 3) or sym_R.shape[0] == 0:
        raise ValueError(
            f"symmetries must be [S, 3, 3] rotations and [S, 3] translations, S >= 1 (the identity included), "
            f"got {tuple(sym_R.shape)} and {tuple(sym_t.shape)}"
        )
    return transform_points(sym_R.to(points), sym_t.to(points), points)  # [S, P, 3]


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

    Definition (BOP 2019 challenge page; Hodaň et al. 2020, "BOP Challenge 2020 on 6D
    Object Localization"): ``min_S max_x ||(R x + t) - (R* (S_R x + S_t) + t*)||`` over the
    model points ``x`` (BOP: the ``models_eval`` vertices) and the symmetry transformations ``S``
    (:func:`symmetry_transforms`). It is computed in the ground truth's frame,
    ``||R*^T (R x + t - t*) - S x||``, so the symmetric points are posed once per object.

    Args:
        R_pred, t_pred, R_gt, t_gt (Tensor): ``[N, 3, 3]`` and ``[N, 3]`` (metres) estimated
            and ground-truth poses, paired.
        points (Tensor): ``[P, 3]`` model points, object frame, metres.
        sym_R, sym_t (Tensor): ``[S, 3, 3]``, ``[S, 3]`` symmetry transformations (metres).
        chunk_size (int): the most point distances held at once.

    Returns:
        Tensor: ``[N]`` errors in metres, float64, on ``points``' device.
    """
    _check_chunk_size(chunk_size)
    n = _check_pairs(R_pred, t_pred, R_gt, t_gt, points)
    points = points.to(torch.float64)
    symmetric = _symmetric_points(points, sym_R, sym_t)
    R_pred, t_pred, R_gt, t_gt = (x.to(points) for x in (R_pred, t_pred, R_gt, t_gt))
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

    Definition (BOP 2019 challenge page; Hodaň et al. 2020, "BOP Challenge 2020 on 6D
    Object Localization"): ``min_S max_x ||proj(K, R x + t) - proj(K, R* (S_R x + S_t) + t*)||`` over the model
    points and the symmetry transformations. The BOP thresholds are pixels of a 640 px wide
    image: :class:`BopScorer` multiplies the error by ``640 / width`` before comparing. A
    point behind the camera, which has no image, is projected with its depth clamped to
    ``1e-9`` m (:func:`uni6d_tv.geometry.project`), where the toolkit divides by the depth as is.

    Args:
        R_pred, t_pred, R_gt, t_gt (Tensor): paired poses, see :func:`mssd_error`.
        K (Tensor): ``[3, 3]`` intrinsics shared by the pairs, or ``[N, 3, 3]``.
        points (Tensor): ``[P, 3]`` model points, object frame, metres.
        sym_R, sym_t (Tensor): ``[S, 3, 3]``, ``[S, 3]`` symmetry transformations (metres).
        chunk_size (int): the most point distances held at once.

    Returns:
        Tensor: ``[N]`` errors in pixels, float64.
    """
    _check_chunk_size(chunk_size)
    n = _check_pairs(R_pred, t_pred, R_gt, t_gt, points)
    points = points.to(torch.float64)
    K = torch.as_tensor(K).to(points)
    if K.shape not in ((3, 3), (n, 3, 3)):
        raise ValueError(f"K must be [3, 3] or [N, 3, 3] with N={n}, got {tuple(K.shape)}")
    K = K.expand(n, 3, 3)
    symmetric = _symmetric_points(points, sym_R, sym_t)
    R_pred, t_pred, R_gt, t_gt = (x.to(points) for x in (R_pred, t_pred, R_gt, t_gt))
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
    This function scores one pair; :class:`BopScorer` renders each pose once and scores all
    pairs of an image from the same renderings.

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


# --- ground truth --------------------------------------------------------------------------------


@dataclass(frozen=True)
class BopImage:
    """The ground truth of one test image, as the BOP score needs it.

    Attributes:
        scene_id (int), im_id (int): the image.
        K (ndarray): ``[3, 3]`` intrinsics.
        width (int), height (int): the image size in pixels.
        obj_ids (ndarray): ``[M]`` object id of each annotated instance (all of them, in
            ``scene_gt.json`` order).
        rotations (ndarray): ``[M, 3, 3]``; translations (ndarray): ``[M, 3]`` metres.
        visib_fract (ndarray): ``[M]`` visible fractions (``scene_gt_info.json``).
        depth (ndarray or Path): the ``[H, W]`` test depth in metres, or the BOP depth PNG
            (read when VSD needs it, times ``depth_scale``).
        depth_scale (float): metres per unit of the depth PNG.
        targets (dict[int, int], optional): ``obj_id -> inst_count`` of the test-target list;
            ``None``: every instance at least ``visib_gt_min`` visible is a target.
    """

    scene_id: int
    im_id: int
    K: np.ndarray
    width: int
    height: int
    obj_ids: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    visib_fract: np.ndarray
    depth: Union[np.ndarray, Path, None] = None
    depth_scale: float = 0.001
    targets: Optional[Mapping[int, int]] = None

    def load_depth(self) -> np.ndarray:
        """The test depth image in metres, ``[H, W]`` float64."""
        if self.depth is None:
            raise ValueError(f"scene {self.scene_id} image {self.im_id} has no depth image; VSD needs one")
        if isinstance(self.depth, np.ndarray):
            depth = self.depth.astype(np.float64)
        else:
            from ..datasets.files import read_image

            depth = read_image(Path(self.depth), "BOP depth image", depth=True).astype(np.float64) * self.depth_scale
        if depth.shape != (self.height, self.width):
            raise ValueError(
                f"the depth of scene {self.scene_id} image {self.im_id} is {depth.shape}, expected {(self.height, self.width)}"
            )
        return depth


def read_bop_target_counts(path: Union[str, Path]) -> Dict[Tuple[int, int], Dict[int, int]]:
    """``(scene_id, im_id) -> {obj_id: inst_count}`` of a ``test_targets_bop19.json``.

    Raises:
        FileNotFoundError: if the file does not exist.
        ValueError: on an entry without integer ``scene_id``, ``im_id``, ``obj_id`` and
            ``inst_count`` (BOP 2024's image-only lists have no ``inst_count``).
    """
    from ..datasets.files import json_int, read_json

    path = Path(path)
    entries = read_json(path, "BOP test targets file")
    if not isinstance(entries, list):
        raise ValueError(f"malformed BOP test targets file {path}: expected a list of entries")
    counts: Dict[Tuple[int, int], Dict[int, int]] = {}
    for n, entry in enumerate(entries):
        try:
            where = f"entry {n} of {path}"
            scene_id, im_id, obj_id, inst_count = (
                json_int(entry[key], where, key) for key in ("scene_id", "im_id", "obj_id", "inst_count")
            )
            counts.setdefault((scene_id, im_id), {})[obj_id] = inst_count
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"entry {n} of {path} needs integer scene_id, im_id, obj_id and inst_count (a BOP 2019 "
                f"test-target list), got {entry!r}"
            ) from exc
    return counts


def write_bop_target_counts(
    path: Union[str, Path], images: Sequence[BopImage], *, visib_gt_min: float = BOP_VISIB_GT_MIN
) -> Path:
    """Write the targets of ``images`` as a BOP 2019 test-target list (``test_targets_bop19.json``).

    Each image lists, per object, the ``inst_count`` of its instances at least ``visib_gt_min``
    visible: the targets :class:`BopScorer` takes from these images without a list, so scoring
    with the file gives the same AR and leaves out every image it does not name. Written
    atomically.

    Args:
        path (str or Path): the ``.json`` file to write.
        images (Sequence[BopImage]): the scored images, e.g. from :func:`load_bop_images`.
        visib_gt_min (float): the smallest ``visib_fract`` of a target instance.

    Returns:
        Path: ``path``.
    """
    from .._temporary_files import write_text_atomically

    entries = []
    for image in images:
        visible = image.obj_ids[image.visib_fract >= visib_gt_min].tolist()
        for obj_id in sorted(set(visible)):
            entries.append({"im_id": int(image.im_id), "inst_count": visible.count(obj_id), "obj_id": int(obj_id),
                            "scene_id": int(image.scene_id)})  # fmt: skip
    return write_text_atomically(path, json.dumps(entries, indent=1) + "\n", what="BOP test-target list")


def load_bop_images(dataset: Any, *, targets_file: Union[str, Path, None] = None) -> List[BopImage]:
    """The ground truth of a :class:`~uni6d_tv.datasets.BOPDataset`'s images, for :class:`BopScorer`.

    Every annotated instance is kept, whatever the dataset's ``label_map`` and filters.

    Args:
        dataset (BOPDataset): the split (its images, in order).
        targets_file (str or Path, optional): a ``test_targets_bop19.json`` giving each
            image's targets (relative to the dataset root, or absolute).

    Raises:
        ValueError: if an image lacks ``scene_gt_info.json`` visible fractions.
    """
    counts = None
    if targets_file is not None:
        path = Path(targets_file)
        counts = read_bop_target_counts(path if path.is_absolute() or path.exists() else dataset.root / path)
    images = []
    for index, image in enumerate(dataset.images):
        if any(inst.visib_fract is None for inst in image.instances):
            raise ValueError(
                f"scene {image.scene_id} image {image.im_id} has no visib_fract in scene_gt_info.json: "
                "the BOP score counts only instances at least 10 % visible"
            )
        height, width = dataset.get_height_and_width(index)
        instances = image.instances
        images.append(
            BopImage(
                scene_id=image.scene_id,
                im_id=image.im_id,
                K=image.K,
                width=int(width),
                height=int(height),
                obj_ids=np.array([inst.obj_id for inst in instances], dtype=np.int64),
                rotations=np.array([inst.rotation for inst in instances], dtype=np.float64).reshape(-1, 3, 3),
                translations=np.array([inst.translation for inst in instances], dtype=np.float64).reshape(-1, 3),
                visib_fract=np.array([inst.visib_fract for inst in instances], dtype=np.float64),
                depth=image.scene_dir / "depth" / f"{image.im_id:06d}.png",
                depth_scale=image.depth_scale * 0.001,
                targets=None if counts is None else counts.get((image.scene_id, image.im_id), {}),
            )
        )
    return images


def _chosen_file(root: Path, value: Union[str, Path, None], auto: Path) -> Optional[Path]:
    if value == "auto":
        return auto if auto.exists() else None
    return None if value is None else Path(value)


def open_bop_split(
    root: Union[str, Path],
    split: str = "test",
    *,
    targets_file: Union[str, Path, None] = "auto",
    models_dir: Union[str, None] = "auto",
) -> Tuple[List[BopImage], Any, str]:
    """The ground truth and the evaluation models of a BOP split, for :class:`BopScorer`.

    Args:
        root (str or Path): the BOP dataset folder.
        split (str): the split folder (``"test"``, ...).
        targets_file (str, Path or None): a ``test_targets_bop19.json`` (relative to ``root``
            or absolute); ``"auto"`` (default): ``root/test_targets_bop19.json`` when present
            and the split is a test split; ``None``: every image, every instance at least
            ``visib_gt_min`` visible.
        models_dir (str, optional): the model folder inside ``root``; ``"auto"`` (default):
            ``models_eval`` when the dataset has it (as BOP scores), else ``models``.

    Returns:
        tuple: the :class:`BopImage` list, the ``ObjectModelSet`` and the model folder's name.
    """
    from ..datasets import BOPDataset, load_bop_models

    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"BOP dataset folder {root} does not exist")
    if models_dir in (None, "auto"):
        models_dir = "models_eval" if (root / "models_eval" / "models_info.json").is_file() else "models"
    targets = _chosen_file(
        root, targets_file, root / BOP_TARGETS_NAME if split.startswith("test") else root / "no targets"
    )
    models = load_bop_models(root / models_dir)
    dataset = BOPDataset(root, split, models=models, targets_file=targets)
    return load_bop_images(dataset, targets_file=targets), models, str(models_dir)


# --- scores ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BopObjectScores:
    """The BOP scores of one object, or of all pooled (``obj_id`` is ``None``).

    Attributes:
        name (str): the object name, or ``"all (pooled)"``.
        obj_id (int, optional): the BOP object id.
        targets (int): target instances.
        ar_vsd, ar_mssd, ar_mspd (float): the average recalls in ``[0, 1]``; ``NaN`` for an
            error that was not computed (or without targets).
        ar (float): their mean, ``NaN`` unless all three were computed.
    """

    name: str
    obj_id: Optional[int]
    targets: int
    ar_vsd: float
    ar_mssd: float
    ar_mspd: float
    ar: float


@dataclass(frozen=True)
class BopScores:
    """What :meth:`BopScorer.score` computes.

    Attributes:
        per_object (tuple[BopObjectScores, ...]): one row per object with targets, by id.
        overall (BopObjectScores): all targets pooled; the numbers the BOP leaderboard shows.
        recalls (dict[str, tuple[float, ...]]): the pooled recall at each threshold (VSD: each
            ``tau`` for each threshold, ``tau``-major).
        models (str): which model folder the errors were computed on (``"models_eval"``, ...).
    """

    per_object: Tuple[BopObjectScores, ...]
    overall: BopObjectScores
    recalls: Mapping[str, Tuple[float, ...]]
    models: str = ""

    def rows(self) -> List[BopObjectScores]:
        """The per-object rows, then the pooled row."""
        return [*self.per_object, self.overall]

    def as_dicts(self) -> List[Dict[str, Any]]:
        """:meth:`rows` as plain dicts."""
        return [asdict(row) for row in self.rows()]

    def summary(self) -> Dict[str, float]:
        """``bop_ar``, ``bop_ar_vsd``, ``bop_ar_mssd``, ``bop_ar_mspd`` (pooled), flat."""
        return {f"bop_{key}": getattr(self.overall, key) for key in ("ar", "ar_vsd", "ar_mssd", "ar_mspd")}

    def as_json(self) -> Dict[str, Any]:
        """The models, the pooled summary, the per-object rows and the recalls; ``NaN`` as ``None``."""

        def finite(value: Any) -> Any:
            return None if isinstance(value, float) and not math.isfinite(value) else value

        return {
            "models": self.models,
            **{key: finite(value) for key, value in self.summary().items()},
            "per_object": [{k: finite(v) for k, v in row.items()} for row in self.as_dicts()],
            "recalls": {error: list(values) for error, values in self.recalls.items()},
        }

    def to_csv(self, path: Union[str, Path]) -> Path:
        """Write :meth:`as_dicts` as CSV, atomically."""
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=[f.name for f in fields(BopObjectScores)], lineterminator="\n")
        writer.writeheader()
        writer.writerows(self.as_dicts())
        return write_text_atomically(path, buffer.getvalue(), what="BOP scores CSV")

    def _table(self) -> Tuple[List[str], List[List[str]]]:
        header = ["object", "targets", "AR_VSD", "AR_MSSD", "AR_MSPD", "AR"]
        body = [
            [row.name, str(row.targets), *(_percent(getattr(row, k)) for k in ("ar_vsd", "ar_mssd", "ar_mspd", "ar"))]
            for row in self.rows()
        ]
        return header, body

    def to_markdown(self) -> str:
        """A Markdown table, recalls in percent."""
        header, body = self._table()
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join([" --- "] + [" ---: "] * (len(header) - 1)) + "|"]
        return "\n".join(lines + ["| " + " | ".join(cells) + " |" for cells in body]) + "\n"

    def to_text(self) -> str:
        """A fixed-width text table, recalls in percent, and the models used."""
        header, body = self._table()
        widths = [max(len(cells[i]) for cells in [header, *body]) for i in range(len(header))]

        def line(cells: List[str]) -> str:
            return "  ".join([cells[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(cells[1:], widths[1:])])

        rule = "-" * len(line(header))
        title = "BOP 2019 average recall (%)" + (f", errors on {self.models}/" if self.models else "")
        return "\n".join([title, line(header), rule, *map(line, body[:-1]), rule, line(body[-1])]) + "\n"

    def __str__(self) -> str:
        return self.to_text()


@dataclass
class _Group:
    """The evaluated estimates of one object in one image and their errors to its instances."""

    obj_id: int
    valid: np.ndarray  # [G] bool: which instances of the object are targets
    errors: Dict[str, np.ndarray]  # type -> [E, G, K] normalised errors, estimates by decreasing score


def _matched_count(errors: np.ndarray, valid: np.ndarray, threshold: float) -> int:
    """Targets matched by the greedy BOP matching of ``[E, G]`` errors (estimates by score)."""
    free = valid.copy()
    matched = 0
    for row in errors:
        candidates = np.where(free & (row < threshold), row, np.inf)
        if candidates.size and np.isfinite(candidates.min()):
            free[int(np.argmin(candidates))] = False
            matched += 1
    return matched


class BopScorer:
    """Scores pose estimates with the BOP 2019-2020 Average Recall (see the module docstring).

    Args:
        models (Mapping[int, ObjectModel]): the objects by BOP id (an ``ObjectModelSet``);
            BOP computes the errors on ``models_eval/``: its ``eval_points`` (the vertices)
            for MSSD and MSPD and its ``mesh`` for VSD, its ``diameter`` and symmetries.
        errors (Sequence[str]): which of ``"vsd"``, ``"mssd"``, ``"mspd"`` to compute.
        models_name (str): the model folder's name, printed with the scores.
        vsd_delta (float): VSD's visibility tolerance, **metres**.
        vsd_taus (Sequence[float]): VSD's misalignment tolerances, fractions of the diameter.
        vsd_thresholds, mssd_thresholds (Sequence[float]): fractions (of the diameter, MSSD).
        mspd_thresholds (Sequence[float]): pixels of a 640 px wide image.
        visib_gt_min (float): the smallest ``visib_fract`` of a target instance.
        max_sym_disc_step (float): see :func:`symmetry_transforms`.
        chunk_size (int): the most point distances held at once by MSSD and MSPD.

    Choices the definitions leave open, taken as the BOP toolkit takes them: the toolkit's
    shortcuts, VSD = 1 without computing it when the images of the two bounding spheres do not
    overlap, and MSSD = inf when the two poses' origins are a diameter or more apart; ties of
    score keep the results file's order; of equal errors, the first ground-truth instance
    (``scene_gt.json`` order) is matched.
    """

    def __init__(
        self,
        models: Mapping[int, Any],
        *,
        errors: Sequence[str] = BOP_ERROR_TYPES,
        models_name: str = "",
        vsd_delta: float = BOP_VSD_DELTA,
        vsd_taus: Sequence[float] = BOP_VSD_TAUS,
        vsd_thresholds: Sequence[float] = BOP_VSD_THRESHOLDS,
        mssd_thresholds: Sequence[float] = BOP_MSSD_THRESHOLDS,
        mspd_thresholds: Sequence[float] = BOP_MSPD_THRESHOLDS,
        visib_gt_min: float = BOP_VISIB_GT_MIN,
        max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        self._settings = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        unknown = sorted(set(errors) - set(BOP_ERROR_TYPES))
        if unknown or not errors:
            raise ValueError(f"errors must be a non-empty subset of {BOP_ERROR_TYPES}, got {list(errors)}")
        if not models:
            raise ValueError("models must hold at least one object model")
        _check_chunk_size(chunk_size)
        self.errors = tuple(e for e in BOP_ERROR_TYPES if e in errors)
        self.models_name = models_name
        self.vsd_delta = float(vsd_delta)
        self.vsd_taus = np.asarray(vsd_taus, dtype=np.float64)
        self.thresholds = {
            "vsd": np.asarray(vsd_thresholds, dtype=np.float64),
            "mssd": np.asarray(mssd_thresholds, dtype=np.float64),
            "mspd": np.asarray(mspd_thresholds, dtype=np.float64),
        }
        self.visib_gt_min = float(visib_gt_min)
        self.chunk_size = chunk_size
        self.models = dict(models)
        self.names = {obj_id: model.name for obj_id, model in self.models.items()}
        self.diameters = {obj_id: float(model.diameter) for obj_id, model in self.models.items()}
        self.points = {obj_id: model.eval_points.to(torch.float64) for obj_id, model in self.models.items()}
        self.symmetries = {
            obj_id: symmetry_transforms(
                model.symmetries_discrete, model.symmetries_continuous, max_sym_disc_step=max_sym_disc_step
            )
            for obj_id, model in self.models.items()
        }
        self._view = None
        self._ray_lengths_cache: Tuple[Any, Optional[np.ndarray]] = (None, None)
        if "vsd" in self.errors:
            from ..renderer import RaycastRenderer

            meshless = sorted(obj_id for obj_id, model in self.models.items() if model.mesh is None)
            if meshless:
                raise ValueError(f"VSD renders the object models, but objects {meshless} have no mesh")
            meshes = {obj_id: model.mesh for obj_id, model in self.models.items()}
            vertices = {obj_id: np.asarray(mesh.vertices, dtype=np.float64) for obj_id, mesh in meshes.items()}
            self._view = _CropRenderer(RaycastRenderer(meshes), vertices)

    # --- errors of one image ----------------------------------------------------------------
    def _ray_lengths_of(self, image: BopImage) -> np.ndarray:
        """:func:`_ray_lengths` of the image's camera, kept while the camera stays the same."""
        key = (image.width, image.height, image.K.tobytes())
        if self._ray_lengths_cache[0] != key:
            self._ray_lengths_cache = (key, _ray_lengths(image.K, image.width, image.height))
        return self._ray_lengths_cache[1]

    def _targets(self, image: BopImage) -> Tuple[Dict[int, int], np.ndarray]:
        """``obj_id -> estimates evaluated`` and the ``[M]`` mask of target instances."""
        visible = image.visib_fract >= self.visib_gt_min
        if image.targets is None:
            valid = visible
            counts: Dict[int, int] = {}
            for obj_id in image.obj_ids[valid].tolist():
                counts[obj_id] = counts.get(obj_id, 0) + 1
        else:
            counts = {int(k): int(v) for k, v in image.targets.items() if int(v) > 0}
            valid = visible & np.isin(image.obj_ids, list(counts))
        return counts, valid

    def image_groups(self, image: BopImage, estimates: Sequence[BopResult]) -> List[_Group]:
        """The errors of one image's evaluated estimates to its instances, by object."""
        counts, valid = self._targets(image)
        unknown = sorted(set(image.obj_ids.tolist()) - set(self.models))
        if unknown:
            raise ValueError(f"scene {image.scene_id} image {image.im_id} annotates objects {unknown} without a model")
        by_object: Dict[int, List[BopResult]] = {}
        for estimate in estimates:
            by_object.setdefault(estimate.obj_id, []).append(estimate)
        test_distance, ray_lengths, gt_crops = None, None, {}
        groups = []
        for obj_id, count in sorted(counts.items()):
            rows = np.flatnonzero(image.obj_ids == obj_id)
            # the inst_count best-scoring estimates; sorted() is stable, so ties keep file order
            chosen = sorted(by_object.get(obj_id, []), key=lambda e: e.score, reverse=True)[:count]
            group = _Group(obj_id, valid[rows], {})
            groups.append(group)
            if not chosen or not len(rows):
                continue
            R_pred = torch.stack([e.R for e in chosen])
            t_pred = torch.stack([e.t for e in chosen])
            E, G = len(chosen), len(rows)
            R_gt = torch.from_numpy(image.rotations[rows])
            t_gt = torch.from_numpy(image.translations[rows])
            pairs_e = torch.arange(E).repeat_interleave(G)
            pairs_g = torch.arange(G).repeat(E)
            diameter = self.diameters[obj_id]
            sym_R, sym_t = self.symmetries[obj_id]
            if "mssd" in self.errors:
                far = (t_pred[pairs_e] - t_gt[pairs_g]).norm(dim=-1) >= diameter
                mssd = torch.full((E * G,), math.inf, dtype=torch.float64)
                near = (~far).nonzero().squeeze(1)
                if near.numel():
                    mssd[near] = mssd_error(
                        R_pred[pairs_e[near]], t_pred[pairs_e[near]], R_gt[pairs_g[near]], t_gt[pairs_g[near]],
                        self.points[obj_id], sym_R, sym_t, chunk_size=self.chunk_size,
                    )  # fmt: skip
                group.errors["mssd"] = (mssd / diameter).reshape(E, G, 1).numpy()
            if "mspd" in self.errors:
                mspd = mspd_error(
                    R_pred[pairs_e], t_pred[pairs_e], R_gt[pairs_g], t_gt[pairs_g], torch.from_numpy(image.K),
                    self.points[obj_id], sym_R, sym_t, chunk_size=self.chunk_size,
                )  # fmt: skip
                group.errors["mspd"] = (mspd * (BOP_MSPD_REFERENCE_WIDTH / image.width)).reshape(E, G, 1).numpy()
            if "vsd" in self.errors:
                if test_distance is None:
                    ray_lengths = self._ray_lengths_of(image)
                    test_distance = image.load_depth() * ray_lengths
                vsd = np.ones((E, G, len(self.vsd_taus)))
                estimate_crops: Dict[int, Optional[_DistanceCrop]] = {}
                for e, g in zip(pairs_e.tolist(), pairs_g.tolist()):
                    t_e, t_g = t_pred[e].numpy(), image.translations[rows[g]]
                    if not _sphere_projections_overlap(diameter / 2, t_e, t_g):
                        continue
                    if e not in estimate_crops:
                        estimate_crops[e] = self._view.render(obj_id, R_pred[e].numpy(), t_e, image.K, ray_lengths)
                    gt = int(rows[g])
                    if gt not in gt_crops:
                        gt_crops[gt] = self._view.render(obj_id, image.rotations[gt], t_g, image.K, ray_lengths)
                    vsd[e, g] = _vsd_from_crops(
                        test_distance, estimate_crops[e], gt_crops[gt], self.vsd_delta, self.vsd_taus * diameter
                    )
                group.errors["vsd"] = vsd
        return groups

    # --- the score ------------------------------------------------------------------------------
    def score(self, images: Sequence[BopImage], estimates: Iterable[BopResult], *, workers: int = 1) -> BopScores:
        """The BOP recalls and average recalls of ``estimates`` on ``images``.

        Estimates of images that are not in ``images`` are ignored, as the BOP toolkit
        ignores estimates outside the test targets.

        Args:
            images (Sequence[BopImage]): the ground truth.
            estimates (Iterable[BopResult]): the estimates (any order).
            workers (int): processes computing the errors, each on a share of the images with
                its own ray caster (``spawn``-started: a script calling this with
                ``workers > 1`` needs an ``if __name__ == "__main__":`` guard); 1 computes
                them here.

        Raises:
            ValueError: if no image has a target, or an image annotates an object without a model.
        """
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        by_image: Dict[Tuple[int, int], List[BopResult]] = {}
        for estimate in estimates:
            if not isinstance(estimate, BopResult):
                raise TypeError(f"estimates must be BopResult entries, got {type(estimate).__name__}")
            by_image.setdefault((estimate.scene_id, estimate.im_id), []).append(estimate)
        work = [(image, by_image.get((image.scene_id, image.im_id), [])) for image in images]
        groups: List[_Group] = []
        if workers > 1 and len(work) > 1:
            import multiprocessing

            # small batches in order: the processes share the images as they finish them
            batches = [work[i : i + _IMAGES_PER_TASK] for i in range(0, len(work), _IMAGES_PER_TASK)]
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(workers, len(batches)), _start_worker, (self._settings,)) as pool:
                for part in pool.imap(_worker_groups, batches):
                    groups += part
                pool.close()
                pool.join()
        else:
            for image, image_estimates in work:
                groups += self.image_groups(image, image_estimates)
        return self.scores_of(groups)

    def scores_of(self, groups: Sequence[_Group]) -> BopScores:
        """Match and count: the recalls of groups from :meth:`image_groups`."""
        obj_ids = sorted({g.obj_id for g in groups if g.valid.any()})
        if not obj_ids:
            raise ValueError(
                f"no ground-truth instance is a target (at least {self.visib_gt_min:g} visible, and listed in the "
                "test targets when they are given): nothing to score"
            )
        targets = {obj_id: int(sum(g.valid.sum() for g in groups if g.obj_id == obj_id)) for obj_id in obj_ids}
        recalls: Dict[str, Tuple[float, ...]] = {}
        object_ar: Dict[str, Dict[int, float]] = {}
        for error in self.errors:
            settings = [(k, th) for k in range(len(self.vsd_taus) if error == "vsd" else 1) for th in self.thresholds[error]]
            matched = np.zeros((len(settings), len(obj_ids)))
            for group in groups:
                if group.obj_id not in targets or error not in group.errors:
                    continue
                column = obj_ids.index(group.obj_id)
                values = group.errors[error]
                if values.shape[:2] == (1, 1):  # the common case, one estimate of one instance: no matching
                    passed = values[0, 0][[k for k, _ in settings]] < np.array([th for _, th in settings])
                    matched[:, column] += passed & group.valid[0]
                    continue
                for s, (k, threshold) in enumerate(settings):
                    matched[s, column] += _matched_count(values[:, :, k], group.valid, threshold)
            counts = np.array([targets[i] for i in obj_ids], dtype=np.float64)
            recalls[error] = tuple(float(v) for v in matched.sum(axis=1) / counts.sum())
            object_ar[error] = dict(zip(obj_ids, (matched / counts).mean(axis=0).tolist()))

        def row(name: str, obj_id: Optional[int], count: int, ar: Dict[str, float]) -> BopObjectScores:
            values = {e: ar.get(e, math.nan) for e in BOP_ERROR_TYPES}
            mean = sum(values.values()) / 3 if all(e in ar for e in BOP_ERROR_TYPES) else math.nan
            return BopObjectScores(name, obj_id, count, values["vsd"], values["mssd"], values["mspd"], mean)

        per_object = tuple(
            row(
                self.names.get(obj_id, f"obj_{obj_id:06d}"),
                obj_id,
                targets[obj_id],
                {e: object_ar[e][obj_id] for e in self.errors},
            )
            for obj_id in obj_ids
        )
        overall = row("all (pooled)", None, sum(targets.values()), {e: float(np.mean(recalls[e])) for e in self.errors})
        return BopScores(per_object=per_object, overall=overall, recalls=recalls, models=self.models_name)


_IMAGES_PER_TASK = 4
_worker_scorer: Optional[BopScorer] = None  # the BopScorer of a worker process


def _start_worker(settings: Dict[str, Any]) -> None:
    global _worker_scorer
    torch.set_num_threads(1)  # the processes already share the cores
    _worker_scorer = BopScorer(**settings)


def _worker_groups(batch: Sequence[Tuple[BopImage, List[BopResult]]]) -> List[_Group]:
    return [group for image, estimates in batch for group in _worker_scorer.image_groups(image, estimates)]
