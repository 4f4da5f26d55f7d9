"""Refinement of poses on a frame's depth inside each detection's mask, at full resolution,
from one start or many (:func:`refine_on_depth`).

Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``; boxes in the camera points'
pixels (torchvision's box convention).
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor

from ..geometry import quaternion_to_rotation_matrix, transform_points
from .box_points import ObservedPoints, distinct_pixel_count, sample_box_points
from .icp import (
    _check_model_points,
    _point_to_plane_step,
    _trimmed,
    correspondence_residual,
    depth_residual,
    nearest_model_points,
    visible_model_points,
)
from .rigid_fit import RigidFit, _check_min_points, _check_start_pose

__all__ = ["Correspondences", "refine_on_depth"]


# the coarse steps start far from the pose: a back face matched there pulls hardest, so they
# keep only the front layer; the fine steps keep every front point, for the accuracy
# a model point in free space counts at most this far (metres): a pose's violation is the
# object's thickness at worst, and beyond it a hole or a mask error would decide alone
_FREE_SPACE_CAP = 0.02
_COARSE_VISIBILITY = dict(cells=8, depth_margin=0.15, max_slope=0.0)
_FINE_VISIBILITY = dict(cells=16, depth_margin=0.05, max_slope=45.0)
# a choice among more hypotheses than this scores them all on the coarse points first, and only
# this many on every point
_SHORTLIST = 4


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


def _pinhole(camera_points: Tensor) -> Tensor:
    """``[B, 4]`` ``(fx, fy, cx, cy)`` of each frame, from its own camera points.

    A measured pixel ``(u, v)`` has ``u = fx x/d + cx`` and ``v = fy y/d + cy`` (the camera
    points are its back-projection), so a line fit along each axis gives them; every 4th pixel
    each way is plenty for a fit of two numbers.
    """
    step = 4
    sub = camera_points[:, :, ::step, ::step].to(torch.float64)
    depth = sub[:, 2]
    measured = (depth > 0).to(sub.dtype)
    rows = step * torch.arange(sub.shape[-2], dtype=sub.dtype, device=sub.device)[:, None].expand_as(depth[0])
    cols = step * torch.arange(sub.shape[-1], dtype=sub.dtype, device=sub.device)[None, :].expand_as(depth[0])
    count = measured.sum(dim=(1, 2)).clamp_min(1)

    def line(ray: Tensor, pixel: Tensor) -> Tuple[Tensor, Tensor]:
        ray_mean = (ray * measured).sum(dim=(1, 2)) / count
        pixel_mean = (pixel * measured).sum(dim=(1, 2)) / count
        centred = (ray - ray_mean[:, None, None]) * measured
        slope = (centred * (pixel - pixel_mean[:, None, None])).sum(dim=(1, 2)) / centred.square().sum(dim=(1, 2))
        return slope, pixel_mean - slope * ray_mean

    safe = depth.clamp_min(1e-9)
    fx, cx = line(sub[:, 0] / safe, cols)
    fy, cy = line(sub[:, 1] / safe, rows)
    return torch.stack((fx, fy, cx, cy), dim=-1)


def _free_space_violation(
    model_points: Tensor, R: Tensor, t: Tensor, camera_points: Tensor, image_index: Tensor, *, margin: float
) -> Tensor:
    """``[K]`` how far the frame's depth lies behind the model points the camera would see under
    the pose, mean over those that project onto measured pixels, each clamped to
    ``[0, _FREE_SPACE_CAP]`` beyond ``margin`` (the depth noise).

    Each such metre is space the camera saw through where the pose puts the object. An
    occluder in front of the object costs nothing, so the term tells look-alike poses apart
    (a turned mug whose handle would stand in front of the background) without punishing
    occlusion, unlike a residual from the model to the observed points.
    """
    placed = transform_points(R, t, model_points)
    visible = visible_model_points(model_points, R, t, **_FINE_VISIBILITY)
    fx, fy, cx, cy = (x[image_index, None] for x in _pinhole(camera_points).to(placed.dtype).unbind(-1))
    depth = placed[..., 2]
    safe = depth.clamp_min(1e-6)
    # a frame without enough measured pixels has no intrinsics (NaN): nothing inside, no term
    col = torch.nan_to_num((fx * placed[..., 0] / safe + cx).round(), nan=-1.0)
    row = torch.nan_to_num((fy * placed[..., 1] / safe + cy).round(), nan=-1.0)
    height, width = camera_points.shape[-2:]
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height) & (depth > 0) & visible
    pixel = (row.clamp(0, height - 1) * width + col.clamp(0, width - 1)).long()
    seen = camera_points[:, 2].flatten(1)[image_index[:, None], pixel].to(depth.dtype)
    counted = (inside & (seen > 0)).to(depth.dtype)
    behind = (seen - depth - margin).clamp(0, _FREE_SPACE_CAP) * counted
    return torch.nan_to_num(behind.sum(dim=1) / counted.sum(dim=1).clamp_min(1))


def _axis_turns(model_points: Tensor, degrees: Sequence[float]) -> Tensor:
    """``[K, 6 * len(degrees), 3, 3]`` object-frame turns by ``+-degrees`` about each principal
    axis of each detection's model points: a near-symmetric object (a bottle, a mug whose
    handle is out of view, a box seen along a face) leaves a turn about one of them nearly
    free, a local minimum of every depth-only objective."""
    centred = (model_points - model_points.mean(dim=1, keepdim=True)).to(torch.float64)
    axes = torch.linalg.eigh(centred.transpose(1, 2) @ centred).eigenvectors.transpose(1, 2)  # [K, 3, 3], rows
    angles = [sign * math.radians(d) for d in degrees for sign in (1.0, -1.0)]
    half = torch.tensor(angles, dtype=torch.float64, device=axes.device)[None, None, :, None] / 2  # [1, 1, A, 1]
    quaternions = torch.cat((half.cos().expand(*axes.shape[:2], -1, 1), half.sin() * axes[:, :, None, :]), dim=-1)
    return quaternion_to_rotation_matrix(quaternions.flatten(1, 2)).to(model_points.dtype)


def _start_score(
    model_points: Tensor, observed: ObservedPoints, R: Tensor, t: Tensor, keep: float, correspondences, weight: float
) -> Tensor:
    """:func:`depth_residual` against the visible model points, plus ``weight`` times
    :func:`correspondence_residual` when correspondences are given."""
    score = depth_residual(model_points, observed.points, observed.weights, R, t, keep=keep, visible=True)
    if correspondences is not None and weight > 0:
        score = score + weight * correspondence_residual(*correspondences, R, t, keep=keep)
    return score


def _coarse(observed: ObservedPoints) -> ObservedPoints:
    """The observed points of the coarse stage: every 4th."""
    return ObservedPoints(*(x[:, ::4] for x in observed))


def _chosen_starts(
    model: Tensor, observed: ObservedPoints, R: Tensor, t: Tensor, failed: Tensor, choice: "_StartChoice", each,
    num: int, starts: int, keep: float, min_scale: float, coarse_points: int,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Each detection's best-scoring hypothesis (``[K*H, ...]`` rows, detection-major) by
    :func:`refine_on_depth`'s score. Beyond ``_SHORTLIST`` hypotheses, all are first scored on
    the coarse stage's points, and only the best few (and the best given one, which sets the
    turned starts' handicap) on every point: the full score is most of a wide search's cost."""
    hypotheses = R.shape[0] // num
    given = choice.given * hypotheses // starts
    turned = torch.arange(hypotheses, device=R.device) >= given  # [H]
    flat = torch.arange(num * hypotheses, device=R.device).view(num, hypotheses)

    def scored(index: Tensor, model_h: Tensor, observed_h: ObservedPoints) -> Tensor:
        correspondences = choice.correspondences
        if correspondences is not None:
            correspondences = Correspondences(*(each(x.to(R.dtype))[index] for x in correspondences))
        score = _start_score(model_h, observed_h, R[index], t[index], keep, correspondences, choice.correspondence_weight)
        if choice.free_space_weight > 0:
            score = score + choice.free_space_weight * _free_space_violation(
                model_h, R[index], t[index], choice.camera_points, each(choice.image_index)[index], margin=min_scale
            )
        return torch.where(failed[index], torch.full_like(score, float("inf")), score)

    def handicapped(scores: Tensor, columns: Tensor) -> Tensor:
        # a start turned about a principal axis must explain the depth clearly better than
        # the given ones: about a true symmetry axis the depth cannot tell them apart, and the
        # given pose is then the only evidence of the turn (scores below the depth noise
        # tell nothing apart, hence the floor)
        is_turned = turned[columns]
        if not is_turned.any():
            return scores
        base = scores.masked_fill(is_turned, float("inf")).amin(dim=1, keepdim=True).clamp_min(min_scale)
        return torch.where(is_turned, scores + choice.turn_margin * base, scores)

    columns = torch.arange(hypotheses, device=R.device).expand(num, -1)
    if hypotheses > _SHORTLIST:
        cheap = handicapped(scored(flat.flatten(), _stride(model, coarse_points), _coarse(observed)).view(num, -1), columns)
        best_given = cheap[:, :given].argmin(dim=1, keepdim=True)
        columns = torch.cat((best_given, cheap.argsort(dim=1)[:, :_SHORTLIST]), dim=1)
    index = flat.gather(1, columns)
    rows = index.flatten()
    scores = scored(rows, model[rows], ObservedPoints(*(x[rows] for x in observed))).view(num, -1)
    best = index.gather(1, handicapped(scores, columns).argmin(dim=1, keepdim=True))[:, 0]
    return R[best], t[best], failed[best]


class _StartChoice(NamedTuple):
    """How :func:`_refine_from_starts` chooses among a detection's starts: the score's terms
    (see :func:`refine_on_depth`, 3.) and the handicap of the starts after the ``given`` first."""

    correspondences: Optional[Correspondences]
    correspondence_weight: float
    camera_points: Tensor
    image_index: Tensor
    free_space_weight: float
    turn_margin: float
    given: int


def _refine_from_starts(
    model: Tensor,
    observed: ObservedPoints,
    R: Tensor,
    t: Tensor,
    valid: Tensor,
    turns: Tensor,
    *,
    choice: _StartChoice,
    recentre: bool,
    coarse_points: int,
    coarse_iterations: int,
    iterations: int,
    keep: float,
    min_scale: float,
    tolerance: Tuple[float, float],
    point_weight: float,
    fine_point_weight: float,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Steps 2-4 of :func:`refine_on_depth` from the poses ``R``, ``t`` ``[K, ...]`` turned by
    each of ``turns`` ``[K, H, 3, 3]`` (object frame); returns the poses and which rows failed."""
    num, starts = turns.shape[:2]
    centroid = model.mean(dim=1)
    placed_centroid = (R @ centroid[..., None])[..., 0] + t
    R = (R[:, None] @ turns).flatten(0, 1)  # [K*H, 3, 3], detection-major
    t = placed_centroid.repeat_interleave(starts, 0) - (R @ centroid.repeat_interleave(starts, 0)[..., None])[..., 0]
    if recentre:
        # each start twice: as it is, and moved onto the observed points, for occlusion and a
        # truncated view shift the observed centroid and only the residual can tell which is right
        model_h = model.repeat_interleave(starts, 0)
        observed_h = ObservedPoints(*(x.repeat_interleave(starts, 0) for x in observed))
        moved = _recentred(model_h, observed_h, R, t)
        R = torch.stack((R.view(num, starts, 3, 3), R.view(num, starts, 3, 3)), dim=2).flatten(0, 2)
        t = torch.stack((t.view(num, starts, 3), moved.view(num, starts, 3)), dim=2).flatten(0, 2)
    hypotheses = R.shape[0] // num

    def each(x):
        return x if hypotheses == 1 else x.repeat_interleave(hypotheses, dim=0)

    starts_observed = ObservedPoints(*(each(x) for x in observed))
    starts_model = each(model)
    failed = torch.zeros(num * hypotheses, dtype=torch.bool, device=R.device)
    if coarse_iterations > 0:
        coarse_observed = _coarse(starts_observed)
        R, t, failed = _robust_icp(
            _stride(starts_model, coarse_points), coarse_observed, R, t, each(valid), iterations=coarse_iterations,
            keep=keep, min_scale=min_scale, tolerance=tolerance, point_weight=point_weight, visibility=_COARSE_VISIBILITY,
        )  # fmt: skip
    if hypotheses > 1:
        R, t, failed = _chosen_starts(
            starts_model, starts_observed, R, t, failed, choice, each, num, starts, keep, min_scale, coarse_points
        )
    R, t, fine_failed = _robust_icp(
        model, observed, R, t, valid & ~failed, iterations=iterations, keep=keep, min_scale=min_scale,
        tolerance=tolerance, point_weight=fine_point_weight, visibility=_FINE_VISIBILITY,
    )
    return R, t, failed | fine_failed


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
    axis_turns: Sequence[float] = (20.0,),
    axis_turn_margin: float = 0.1,
    retry_above: Optional[float] = None,
    free_space_weight: float = 1.0,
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
       smallest score is kept: the visible model's trimmed depth residual, plus
       ``correspondence_weight`` times the residual of ``correspondences``. Among more than a
       few starts (``turns``), all are scored on the coarse stage's points first and only the
       best few on every point.
    4. **Fine**: ICP on every model point and observed point until a step moves the pose less
       than ``tolerance``, at most ``iterations`` steps; each detection stops on its own.
    5. **Retry**: a fit whose free-space violation (how far, on average over the model points
       the camera would see, the observed depth lies behind them beyond ``min_scale``: space
       the camera saw through where the pose puts the object; occluders in front cost nothing)
       exceeds ``retry_above`` starts again, from itself and from itself turned by each of
       ``axis_turns`` both ways about each principal axis of the model points (a
       near-symmetric object's free turn, a local minimum of the residual), through 2-4; the
       choice adds ``free_space_weight`` times the violation to the score, and a turned start
       must score ``axis_turn_margin`` (a fraction of the first fit's score, at least
       ``min_scale``) better: about a true symmetry axis only the first fit knows the turn.
       Fits that explain the depth pay nothing for it.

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
        axis_turns (sequence of float): degrees in ``(0, 180)``, the retry's turns (step 5);
            each adds six starts. ``()`` turns the retry off.
        axis_turn_margin (float): ``>= 0``, the handicap of the turned starts, a fraction of
            the first fit's score.
        retry_above (float, optional): ``>= 0``, the free-space violation (metres) above which a
            fit is retried; default ``min_scale`` (the depth noise); 0 retries every fit.
        free_space_weight (float): ``>= 0``, the weight of the free-space violation in the
            retry's choice (metres per metre).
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
    _check_model_points(model_points, num)
    _check_start_pose(rotations, translations, num)
    _check_min_points(min_points)
    if not (0 < keep <= 1) or iterations < 0 or coarse_iterations < 0 or coarse_points < 1 or not min_scale > 0:
        raise ValueError(
            f"keep must be in (0, 1], iterations and coarse_iterations >= 0, coarse_points >= 1 and min_scale > 0, "
            f"got {keep}, {iterations}, {coarse_iterations}, {coarse_points} and {min_scale}"
        )
    for name, value in (("correspondence_weight", correspondence_weight), ("free_space_weight", free_space_weight),
                        ("axis_turn_margin", axis_turn_margin)):  # fmt: skip
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be finite and >= 0, got {value}")
    if retry_above is not None and not (math.isfinite(retry_above) and retry_above >= 0):
        raise ValueError(f"retry_above must be finite and >= 0 (metres) or None, got {retry_above}")
    if not all(isinstance(a, (int, float)) and math.isfinite(a) and 0 < a < 180 for a in axis_turns):
        raise ValueError(f"axis_turns must be angles in (0, 180) degrees, got {axis_turns!r}")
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
    R0, t0 = rotations.to(work), translations.to(work)
    if turns is None:
        turns = torch.eye(3, dtype=work, device=R0.device)[None]
    observed = _compact(observed)
    stages = dict(
        recentre=recentre, coarse_points=coarse_points, coarse_iterations=coarse_iterations, iterations=iterations,
        keep=keep, min_scale=min_scale, tolerance=tolerance, point_weight=point_weight, fine_point_weight=fine_point_weight,
    )  # fmt: skip
    R, t, failed = _refine_from_starts(
        model, observed, R0, t0, valid, turns.to(R0)[None].expand(num, -1, -1, -1), **stages,
        choice=_StartChoice(correspondences, correspondence_weight, camera_points, image_index, 0.0, 0.0, turns.shape[0]),
    )  # fmt: skip
    valid = valid & ~failed
    if axis_turns:
        # a fit that puts the object where the camera saw through, by more than the depth noise
        # on average, is wrong whatever its residual (a near-symmetric object's free turn is a
        # local minimum of the residual): only those start again, from themselves turned about
        # each principal axis, so that the extra starts cost the detections that need them
        retry_above = min_scale if retry_above is None else retry_above
        violation = _free_space_violation(model, R, t, camera_points, image_index, margin=min_scale)
        rows = torch.where(valid & (violation > retry_above))[0]
        if rows.numel():
            sub = ObservedPoints(*(x[rows] for x in observed))
            eye = torch.eye(3, dtype=work, device=R.device).expand(rows.numel(), 1, 3, 3)
            R_retry, t_retry, failed_retry = _refine_from_starts(
                model[rows], sub, R[rows], t[rows], valid[rows], torch.cat((eye, _axis_turns(model[rows], axis_turns)), dim=1),
                **stages, choice=_StartChoice(
                    None if correspondences is None else Correspondences(*(x[rows] for x in correspondences)),
                    correspondence_weight, camera_points, image_index[rows], free_space_weight, axis_turn_margin, 1,
                ),
            )  # fmt: skip
            keep_retry = ~failed_retry
            R[rows] = torch.where(keep_retry[:, None, None], R_retry, R[rows])
            t[rows] = torch.where(keep_retry[:, None], t_retry, t[rows])
    R = torch.where(valid[:, None, None], R, R0)
    t = torch.where(valid[:, None], t, t0)
    return RigidFit(R.to(dtype), t.to(translations.dtype), valid)
