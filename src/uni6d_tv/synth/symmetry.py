"""Symmetries of a mesh, found by testing candidate rotations, and their BOP ``models_info`` entries.

A candidate rotation about an axis through the surface's centroid is a symmetry when it maps
the surface onto itself: the mean distance from the moved surface points to the surface stays
within ``tolerance`` of the diameter. Candidate axes are the surface's principal axes and the
frame's own x, y, z. About each axis the search tries a continuous symmetry (every tested
angle passes), else the largest discrete order n of 2-8 whose 360/n degrees passes, on a
quick nearest-sample distance; the discrete ones found are closed into their group, and
every entry written passes the exact distance (:func:`symmetry_error`).

The entries are what :func:`uni6d_tv.datasets.object_models.load_bop_models` reads:
``symmetries_discrete`` as flattened row-major 4x4 matrices ``[R | t]`` with ``t`` in mm,
``symmetries_continuous`` as ``{"axis": unit vector, "offset": a point on the axis in mm}``.

Convention: metres in the object frame; a symmetry ``(R, t)`` maps ``x -> R x + t``.
"""

from __future__ import annotations

from typing import Dict, List, Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.distance import pdist

__all__ = ["bop_discrete", "bop_continuous", "symmetry_error", "find_symmetries"]

# angles (degrees) a continuous symmetry must pass: unrelated to any discrete order up to 8
_CONTINUOUS_ANGLES = (17.0, 49.0, 103.0, 161.0, 227.0, 301.0)
_DISCRETE_ORDERS = (8, 6, 5, 4, 3, 2)
_AXIS_DUPLICATE_COS = np.cos(np.deg2rad(5.0))
_NEAREST_FACES = 16


def bop_discrete(R: np.ndarray, t: np.ndarray) -> List[float]:
    """A BOP ``symmetries_discrete`` entry: ``[R | t]`` as a flattened row-major 4x4, ``t`` given in metres."""
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = R, np.asarray(t, dtype=np.float64) * 1000.0
    return [round(float(x), 12) + 0.0 for x in matrix.ravel()]


def bop_continuous(axis: Sequence[float], offset: Sequence[float] = (0.0, 0.0, 0.0)) -> Dict[str, List[float]]:
    """A BOP ``symmetries_continuous`` entry: a unit ``axis`` and a point ``offset`` on it (metres)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return {
        "axis": [round(float(a), 12) + 0.0 for a in axis],
        "offset": [round(float(o) * 1000.0, 9) + 0.0 for o in offset],
    }


def _axis_rotation(axis: np.ndarray, angle_deg: float) -> np.ndarray:
    return trimesh.transformations.rotation_matrix(np.deg2rad(angle_deg), axis)[:3, :3]


def _surface_samples(mesh: trimesh.Trimesh, count: int, seed: int) -> np.ndarray:
    """``count`` area-weighted surface points, the same for the same mesh and seed."""
    rng = np.random.default_rng(seed)
    triangles = np.asarray(mesh.triangles, dtype=np.float64)
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    face = rng.choice(len(triangles), size=count, p=area / area.sum())
    a, b = rng.random((2, count, 1))
    flip = (a + b) > 1.0  # fold the unit square onto the triangle
    a, b = np.where(flip, 1.0 - a, a), np.where(flip, 1.0 - b, b)
    corners = triangles[face]
    return corners[:, 0] + a * (corners[:, 1] - corners[:, 0]) + b * (corners[:, 2] - corners[:, 0])


def symmetry_error(
    mesh: trimesh.Trimesh, R: np.ndarray, t: np.ndarray, *, num_points: int = 500, seed: int = 0
) -> float:
    """Mean distance (metres) from the mesh's surface points moved by ``x -> R x + t`` to the
    mesh's surface: 0 for a symmetry of the mesh.

    Each moved point's distance is the exact point-triangle distance to the nearest of the
    ``_NEAREST_FACES`` triangles whose centroids are closest to it.
    """
    return _SurfaceDistance(mesh)(_surface_samples(mesh, num_points, seed) @ np.asarray(R).T + np.asarray(t))


class _SurfaceDistance:
    """Mean exact distance from points to a mesh's surface, through a tree of its triangles' centroids."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.triangles = np.asarray(mesh.triangles, dtype=np.float64)
        self.tree = cKDTree(self.triangles.mean(axis=1))
        self.count = min(_NEAREST_FACES, len(self.triangles))

    def __call__(self, points: np.ndarray) -> float:
        _, faces = self.tree.query(points, k=self.count)
        repeated = np.repeat(points, self.count, axis=0)
        closest = trimesh.triangles.closest_point(self.triangles[faces.reshape(-1)], repeated)
        distance = np.linalg.norm(closest - repeated, axis=1).reshape(len(points), self.count)
        return float(distance.min(axis=1).mean())


def _close_group(rotations: List[np.ndarray], limit: int = 64) -> List[np.ndarray]:
    """Every product of the rotations (a finite group when they are symmetries), identity excluded."""
    group = [np.eye(3)]
    frontier = list(rotations)
    while frontier and len(group) < limit:
        candidate = frontier.pop()
        if all(np.abs(candidate - g).max() > 1e-6 for g in group):
            group.append(candidate)
            frontier += [candidate @ g for g in group] + [g @ candidate for g in group]
    return group[1:]


def find_symmetries(
    mesh: trimesh.Trimesh, *, tolerance: float = 0.01, num_points: int = 2000, seed: int = 0
) -> Dict[str, list]:
    """The mesh's rotational symmetries as BOP ``models_info`` entries (empty when none passes).

    Args:
        mesh (trimesh.Trimesh): the object in its frame, metres.
        tolerance (float): a rotation is a symmetry when the moved surface lies within this
            fraction of the diameter (the largest distance between two vertices) of the
            surface on average; the quick search subtracts the floor that the identity itself
            gives, which comes from the sampling.
        num_points (int): surface samples moved by each candidate; 10 times as many form the
            reference.
        seed (int): sampling seed.

    Returns:
        dict: ``symmetries_continuous`` and/or ``symmetries_discrete`` entries, omitted when
        empty. A continuous axis keeps the half-turns across it that pass (a cylinder's flip).
    """
    reference = _surface_samples(mesh, 10 * num_points, seed)
    moved = _surface_samples(mesh, num_points, seed + 1)
    tree = cKDTree(reference)
    centre = reference.mean(axis=0)
    hull = mesh.convex_hull.vertices if len(mesh.vertices) > 4 else mesh.vertices
    diameter = float(pdist(np.asarray(hull, dtype=np.float64)).max())
    floor = float(tree.query(moved)[0].mean())

    # distances beyond the bound are cut to it: far points end the tree search early, and
    # a candidate that passes on cut distances is checked exactly by holds()
    bound = 10.0 * tolerance * diameter

    def passes(R: np.ndarray) -> bool:
        distance, _ = tree.query((moved - centre) @ R.T + centre, distance_upper_bound=bound)
        return float(np.minimum(distance, bound).mean()) - floor <= tolerance * diameter

    surface_distance, checked = _SurfaceDistance(mesh), moved[:: max(1, num_points // 500)]

    def holds(R: np.ndarray) -> bool:
        return surface_distance((checked - centre) @ R.T + centre) <= tolerance * diameter

    _, principal = np.linalg.eigh(np.cov((reference - centre).T))
    axes: List[np.ndarray] = []
    for axis in list(principal.T) + list(np.eye(3)):
        if all(abs(float(axis @ other)) < _AXIS_DUPLICATE_COS for other in axes):
            axes.append(axis / np.linalg.norm(axis))

    continuous, generators = [], []
    for axis in axes:
        if all(passes(_axis_rotation(axis, angle)) for angle in _CONTINUOUS_ANGLES):
            if all(holds(_axis_rotation(axis, angle)) for angle in _CONTINUOUS_ANGLES[::2]):
                continuous.append(axis)
            continue
        for order in _DISCRETE_ORDERS:
            R = _axis_rotation(axis, 360.0 / order)
            if passes(R):
                generators.append(R)
                break
    info: Dict[str, list] = {}
    if continuous:
        info["symmetries_continuous"] = [bop_continuous(axis, centre) for axis in continuous]
    discrete = [R for R in _close_group(generators) if holds(R)]
    if continuous:  # rotations about the continuous axis itself are already covered
        discrete = [R for R in discrete if abs(float(_rotation_axis(R) @ continuous[0])) < _AXIS_DUPLICATE_COS]
    if discrete:
        info["symmetries_discrete"] = [bop_discrete(R, centre - R @ centre) for R in discrete]
    return info


def _rotation_axis(R: np.ndarray) -> np.ndarray:
    """The unit axis of a non-identity rotation."""
    values, vectors = np.linalg.eig(R)
    axis = np.real(vectors[:, np.argmin(np.abs(values - 1.0))])
    return axis / np.linalg.norm(axis)
