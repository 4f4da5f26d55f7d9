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

The modules, by role: :mod:`.rigid_fit` (the fits from correspondences), :mod:`.roi_grid`
(the RoI grid's camera points), :mod:`.icp` (ICP, the residuals, visibility),
:mod:`.box_points` (the depth points inside each box at full resolution) and
:mod:`.depth_refinement` (:func:`refine_on_depth`); every public name is imported from here.

Every function checks its inputs at entry: weights must be finite and non-negative, starting
rotations proper; a point that is NaN or inf counts as weight 0, so that it costs its own
row's fit at most, and a row whose fit fails is marked invalid, never the batch. Every
returned rotation is proper.

Convention: metres; OpenCV camera frame; a pose maps object to camera,
``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with pixel centres at integers
(see :mod:`uni6d_tv.geometry`). A *weight* of 0 marks a point that does not count (missing
depth, background): weights are never negative.
"""

from .box_points import ObservedPoints, distinct_pixel_count, pasted_mask_values, sample_box_points
from .depth_refinement import Correspondences, refine_on_depth
from .icp import correspondence_residual, depth_residual, icp, nearest_model_points, visible_model_points
from .rigid_fit import RigidFit, cube_rotations, fit_rigid, fit_rigid_horn_irls, fit_rigid_irls, fit_rigid_ransac
from .roi_grid import roi_grid_pixels, sample_roi_grid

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
