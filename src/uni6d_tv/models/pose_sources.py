"""Where Uni6D's inference poses come from: the pose sources, one small strategy object each.

A pose source turns what the RoI heads know about each detection (:class:`PoseInputs`, built
once per forward) into a pose, ``(R, t, fallback)`` (:class:`PoseEstimate`):

========== ===========================================================================
``rt``      the paper's RT head, no post-processing
``abc``     a robust rigid fit (IRLS-weighted Kabsch) of the abc head's object coordinates
            to the frame's camera points on the same RoI grid, weighted by the mask
            probability and valid depth
``rt+icp``  the ``rt`` pose refined on the depth inside the mask at full resolution
            (:func:`~uni6d_tv.pose.refine_on_depth`)
``abc+icp`` the ``abc`` pose refined the same way (the default)
``auto``    per detection the best-scoring of the four and of a refinement started from the
            ``abc`` pose turned by each of the 24 quarter turns; the score is the depth
            residual plus a small weight on the abc correspondences' residual
========== ===========================================================================

``fallback`` marks detections where a source could not fit (too few distinct pixels with mask
and depth), so it returned the pose it started from (the RT head's, for ``abc``).

Convention: poses map object to camera, ``x_cam = R x_obj + t``, metres, OpenCV camera frame;
boxes are in the full-resolution frame's pixels.
"""

from typing import Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

import torch
from torch import Tensor

from ..pose import (
    Correspondences,
    ObservedPoints,
    RigidFit,
    correspondence_residual,
    cube_rotations,
    depth_residual,
    distinct_pixel_count,
    fit_rigid_irls,
    refine_on_depth,
    sample_box_points,
)

__all__ = [
    "PoseInputs",
    "PoseEstimate",
    "PoseSource",
    "RTSource",
    "ABCSource",
    "abc_correspondences",
    "fit_abc_pose",
    "RefinedSource",
    "AutoSource",
    "POSE_SOURCE_REGISTRY",
    "POSE_SOURCES",
    "DEFAULT_POSE_SOURCE",
    "describe_pose_sources",
    "pose_output_keys",
    "required_sources",
    "estimate_poses",
]

# a rigid fit from fewer distinct pixels is noise, not a pose
MIN_FIT_PIXELS = 16
MASK_THRESHOLD = 0.5
IRLS_ITERATIONS = 10
IRLS_SCALE_M = 0.005
# auto's search and score: a few coarse steps from each quarter turn, and a small weight on the
# abc correspondences, which tell apart the rotations under which a shape's depth looks the same
_SEARCH_COARSE_ITERATIONS = 5
_CORRESPONDENCE_WEIGHT = 0.1
_SCORE_KEEP = 0.9
# the refinement's retry of fits that put the object where the camera saw through is left out of
# the ``*+icp`` sources: each retried detection costs several times a refinement, and on
# benchmarks/bench_pose.py's random weights every detection is retried
_REFINED_AXIS_TURNS = ()


class PoseInputs(NamedTuple):
    """What the pose sources read, per detection (``K`` of them over ``B`` images).

    Attributes:
        rt_rotations (Tensor): ``[K, 3, 3]`` the RT head's rotations.
        rt_translations (Tensor): ``[K, 3]`` its translations (metres).
        camera_points (Tensor): ``[B, 3, H, W]`` the frames' camera points ``(x, y, d)`` at full
            resolution (metres; 0 where depth is missing).
        boxes (Tensor): ``[K, 4]`` the detections' boxes in those pixels.
        image_index (Tensor): ``[K]`` int64, each detection's image.
        mask_probs (Tensor): ``[K, M, M]`` box-local mask probabilities (the mask head's grid).
        model_points (Tensor, optional): ``[K, P, 3]`` each detection's class model points.
        correspondences (Correspondences, optional): the abc head's object coordinates and the
            camera points on the same ``G x G`` RoI grid, ``[K, G*G, 3]`` each, and their weights.
        grid_pixels (Tensor, optional): ``[K, G*G]`` the pixel of each grid cell.
        observed (ObservedPoints, optional): the depth points inside each box
            (:func:`~uni6d_tv.pose.sample_box_points`), sampled once for every refinement.
    """

    rt_rotations: Tensor
    rt_translations: Tensor
    camera_points: Tensor
    boxes: Tensor
    image_index: Tensor
    mask_probs: Tensor
    model_points: Optional[Tensor] = None
    correspondences: Optional[Correspondences] = None
    grid_pixels: Optional[Tensor] = None
    observed: Optional[ObservedPoints] = None


class PoseEstimate(NamedTuple):
    """One source's poses: ``rotations [K, 3, 3]``, ``translations [K, 3]`` (metres) and
    ``fallback [K]`` bool (True where the source kept the pose it started from)."""

    rotations: Tensor
    translations: Tensor
    fallback: Tensor


class PoseSource:
    """A pose source: ``source(inputs, estimates) -> PoseEstimate``.

    Attributes:
        name (str): the name users pass as ``pose_source``.
        starts_from (tuple[str, ...]): sources whose estimates it reads (computed first).
        needs_abc (bool): it reads the abc head's coordinates (``inputs.correspondences``).
        needs_model_points (bool): it reads ``inputs.model_points``.
        description (str): what it does, in a few words, for help texts.
    """

    name: str = ""
    description: str = ""
    starts_from: Tuple[str, ...] = ()
    needs_abc: bool = False
    needs_model_points: bool = False

    def __call__(self, inputs: PoseInputs, estimates: Dict[str, PoseEstimate]) -> PoseEstimate:
        raise NotImplementedError


class RTSource(PoseSource):
    """The RT head's pose (the paper's path)."""

    name = "rt"
    description = "the RT head, no post-processing"

    def __call__(self, inputs: PoseInputs, estimates: Dict[str, PoseEstimate]) -> PoseEstimate:
        fallback = torch.zeros(inputs.rt_rotations.shape[0], dtype=torch.bool, device=inputs.rt_rotations.device)
        return PoseEstimate(inputs.rt_rotations, inputs.rt_translations, fallback)


class ABCSource(PoseSource):
    """A robust rigid fit of the abc head's coordinates to the grid's camera points."""

    name = "abc"
    description = "rigid fit to the abc head's object coordinates"
    starts_from = ("rt",)
    needs_abc = True

    def __call__(self, inputs: PoseInputs, estimates: Dict[str, PoseEstimate]) -> PoseEstimate:
        rt = estimates["rt"]
        return fit_abc_pose(inputs.correspondences, inputs.grid_pixels, rt.rotations, rt.translations)


def abc_correspondences(obj_coords: Tensor, grid_points: Tensor, grid_probs: Tensor) -> Correspondences:
    """The abc head's object coordinates paired with the frame's camera points on the same grid,
    weighted by the mask probability where it reaches ``MASK_THRESHOLD`` and by measured depth.

    The one place of that rule, for the RoI heads and the exported graph
    (:func:`uni6d_tv.export.abc_pose`).

    Args:
        obj_coords (Tensor): ``[K, 3, G, G]`` the abc head's object coordinates (metres).
        grid_points (Tensor): ``[K, G*G, 3]`` the camera points at the grid's cells, rows first
            (:func:`~uni6d_tv.pose.sample_roi_grid`); depth 0 where missing.
        grid_probs (Tensor): ``[K, G*G]`` the pasted mask probabilities at those cells.

    Returns:
        Correspondences: ``obj_points`` and ``cam_points`` ``[K, G*G, 3]``, ``weights [K, G*G]``.
    """
    weights = grid_probs * (grid_probs >= MASK_THRESHOLD) * (grid_points[..., 2] > 0)
    return Correspondences(obj_coords.flatten(2).transpose(1, 2), grid_points, weights)


def fit_abc_pose(
    correspondences: Correspondences,
    grid_pixels: Tensor,
    start_rotations: Tensor,
    start_translations: Tensor,
    *,
    fit: Callable[..., RigidFit] = fit_rigid_irls,
) -> PoseEstimate:
    """The ``abc`` source's fit: a robust rigid fit of the correspondences, kept where at least
    ``MIN_FIT_PIXELS`` distinct pixels carry weight (the starting pose elsewhere, a fallback).

    The one place of the abc fit's rule and constants, for the eager source and the exported
    graph (:func:`uni6d_tv.export.abc_pose`, which passes ``fit=fit_rigid_horn_irls``).

    Args:
        correspondences (Correspondences): ``[K, G*G, 3]`` object coordinates and camera points
            on the RoI grid, and ``[K, G*G]`` weights.
        grid_pixels (Tensor): ``[K, G*G]`` the pixel of each grid cell
            (:func:`~uni6d_tv.pose.roi_grid_pixels`).
        start_rotations (Tensor): ``[K, 3, 3]`` the poses kept where the fit falls back.
        start_translations (Tensor): ``[K, 3]`` metres.
        fit (callable): the IRLS fit, :func:`~uni6d_tv.pose.fit_rigid_irls` or its ONNX form
            :func:`~uni6d_tv.pose.fit_rigid_horn_irls`.

    Returns:
        PoseEstimate: ``rotations [K, 3, 3]``, ``translations [K, 3]`` and ``fallback [K]``.
    """
    obj, cam, weights = correspondences
    result = fit(obj, cam, weights, iterations=IRLS_ITERATIONS, scale=IRLS_SCALE_M, min_points=3)
    # a fit needs that many distinct pixels, not grid cells (a small box repeats its pixels)
    fitted = result.valid & (distinct_pixel_count(grid_pixels, weights) >= MIN_FIT_PIXELS)
    R = torch.where(fitted[:, None, None], result.rotations, start_rotations)
    t = torch.where(fitted[:, None], result.translations, start_translations)
    return PoseEstimate(R, t, ~fitted)


class RefinedSource(PoseSource):
    """Another source's pose refined on the full-resolution depth (:func:`~uni6d_tv.pose.refine_on_depth`)."""

    needs_model_points = True

    def __init__(self, start: str):
        self.start = start
        self.name = f"{start}+icp"
        self.description = f"the {start} pose refined on the depth inside the mask"
        self.starts_from = (start,)
        self.needs_abc = start == "abc"

    def __call__(self, inputs: PoseInputs, estimates: Dict[str, PoseEstimate]) -> PoseEstimate:
        start = estimates[self.start]
        fit = refine_on_depth(
            inputs.model_points, inputs.camera_points, inputs.mask_probs, inputs.boxes, inputs.image_index,
            start.rotations, start.translations, mask_threshold=MASK_THRESHOLD, min_points=MIN_FIT_PIXELS,
            observed=inputs.observed, axis_turns=_REFINED_AXIS_TURNS,
        )  # fmt: skip
        return PoseEstimate(fit.rotations, fit.translations, start.fallback | ~fit.valid)


class AutoSource(PoseSource):
    """Per detection the best-scoring of every other source and of a refinement from the abc
    pose turned by each of the 24 quarter turns (:func:`~uni6d_tv.pose.cube_rotations`)."""

    name = "auto"
    description = (
        "per detection the best of the others and of a refinement from 24 quarter turns, by agreement with "
        "the depth and the abc coordinates; the slowest"
    )
    starts_from = ("rt", "abc", "rt+icp", "abc+icp")
    needs_abc = True
    needs_model_points = True

    def __call__(self, inputs: PoseInputs, estimates: Dict[str, PoseEstimate]) -> PoseEstimate:
        abc = estimates["abc"]
        searched = refine_on_depth(
            inputs.model_points, inputs.camera_points, inputs.mask_probs, inputs.boxes, inputs.image_index,
            abc.rotations, abc.translations, mask_threshold=MASK_THRESHOLD, min_points=MIN_FIT_PIXELS,
            turns=cube_rotations(dtype=abc.rotations.dtype, device=abc.rotations.device), recentre=False,
            coarse_iterations=_SEARCH_COARSE_ITERATIONS, correspondences=inputs.correspondences,
            correspondence_weight=_CORRESPONDENCE_WEIGHT, observed=inputs.observed, axis_turns=_REFINED_AXIS_TURNS,
        )  # fmt: skip
        poses = [(e.rotations, e.translations) for e in (estimates[s] for s in self.starts_from)]
        poses.append((searched.rotations, searched.translations))
        observed = inputs.observed
        if observed is None:
            observed = sample_box_points(
                inputs.camera_points, inputs.mask_probs, inputs.boxes, inputs.image_index, mask_threshold=MASK_THRESHOLD
            )
        scores = torch.stack([self.score(inputs, observed.points, observed.weights, R, t) for R, t in poses])
        best = scores.argmin(dim=0)
        rows = torch.arange(best.shape[0], device=best.device)
        R, t = (torch.stack([pose[i] for pose in poses])[best, rows] for i in range(2))
        # too few pixels for any fit: every candidate is the RT pose, which is a fallback
        fallback = distinct_pixel_count(observed.pixels, observed.weights) < MIN_FIT_PIXELS
        return PoseEstimate(R, t, fallback)

    @staticmethod
    def score(inputs: PoseInputs, observed: Tensor, weights: Tensor, R: Tensor, t: Tensor) -> Tensor:
        """``[K]`` lower is better: the visible model's depth residual plus a weight on the abc
        correspondences' residual."""
        depth = depth_residual(inputs.model_points, observed, weights, R, t, keep=_SCORE_KEEP, visible=True)
        return depth + _CORRESPONDENCE_WEIGHT * correspondence_residual(*inputs.correspondences, R, t, keep=_SCORE_KEEP)


#: The pose sources by name, in the order their dependencies allow.
POSE_SOURCE_REGISTRY: Dict[str, PoseSource] = {
    source.name: source for source in (RTSource(), ABCSource(), RefinedSource("rt"), RefinedSource("abc"), AutoSource())
}
#: The names of the pose sources (``Uni6D(pose_source=...)``).
POSE_SOURCES: Tuple[str, ...] = tuple(POSE_SOURCE_REGISTRY)
#: The pose source of a model built without one, where it has model points: the abc head's
#: correspondences learn the rotation long before the RT head does, and the refinement on the
#: depth adds the accuracy the grid cannot give.
DEFAULT_POSE_SOURCE = "abc+icp"


def describe_pose_sources() -> str:
    """Every pose source with its description, one clause each, for help texts."""
    return ", ".join(f"{source.name} ({source.description})" for source in POSE_SOURCE_REGISTRY.values())


def pose_output_keys(source: str) -> Tuple[str, str, str]:
    """The output keys of one pose source's candidate (``return_pose_candidates``).

    Args:
        source (str): one of :data:`POSE_SOURCES`.

    Returns:
        tuple[str, str, str]: the rotation, translation and fallback keys, e.g.
        ``("rotations_abc_icp", "translations_abc_icp", "pose_fallback_abc_icp")``.
    """
    if source not in POSE_SOURCE_REGISTRY:
        raise ValueError(f"unknown pose source {source!r}; expected one of {list(POSE_SOURCES)}")
    suffix = source.replace("+", "_")
    return f"rotations_{suffix}", f"translations_{suffix}", f"pose_fallback_{suffix}"


def required_sources(sources: Sequence[str]) -> List[PoseSource]:
    """The sources to run for ``sources``, with what they start from, in registry order."""
    needed, pending = set(), list(sources)
    while pending:
        name = pending.pop()
        if name not in POSE_SOURCE_REGISTRY:
            raise ValueError(f"unknown pose source {name!r}; expected one of {list(POSE_SOURCES)}")
        if name not in needed:
            needed.add(name)
            pending.extend(POSE_SOURCE_REGISTRY[name].starts_from)
    return [source for name, source in POSE_SOURCE_REGISTRY.items() if name in needed]


def estimate_poses(sources: Sequence[str], inputs: PoseInputs) -> Dict[str, PoseEstimate]:
    """Run ``sources`` (and what they start from) on ``inputs``.

    Args:
        sources (sequence of str): pose source names.
        inputs (PoseInputs): what they read.

    Returns:
        dict[str, PoseEstimate]: every source that ran, by name.
    """
    estimates: Dict[str, PoseEstimate] = {}
    for source in required_sources(sources):
        estimates[source.name] = source(inputs, estimates)
    return estimates
