"""Object models: model points, evaluation points, diameters, symmetry flags and class names.

An :class:`ObjectModel` is everything the model, the losses and the metrics need to know about
one object; an :class:`ObjectModelSet` maps dataset object ids to them. Three loaders build
sets from what datasets ship:

* :func:`load_bop_models` - a BOP ``models/`` or ``models_eval/`` folder: ``models_info.json``
  (diameter, symmetries) and ``obj_XXXXXX.ply`` meshes, millimetres.
* :func:`load_ycbv_models` - a YCB-Video ``models/`` folder: ``<name>/points.xyz`` (the points
  the YCB-Video protocol evaluates ADD / ADD-S on) and, where present, a mesh; metres.
* :meth:`ObjectModelSet.from_meshes` - any trimesh meshes, for one's own objects.

Convention: everything is metres in the object frame (BOP's millimetres are converted once, at
load). Surface sampling is deterministic: the same mesh and seed give the same points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
import trimesh
from scipy.spatial import ConvexHull, QhullError
from torch import Tensor

from ..geometry import ROTATION_TOLERANCE, rotation_error
from ..models.object_points import resample_points
from .classes import DatasetClasses
from .files import int_keyed, read_json, require_file

__all__ = [
    "ObjectModel",
    "ObjectModelSet",
    "YCBV_CLASSES",
    "YCBV_SYMMETRIC_IDS",
    "BOP_YCBV_SYMMETRIC_IDS",
    "BOP_SYMMETRY_CENTROID_TOLERANCE",
    "point_set_diameter",
    "sample_surface_points",
    "load_mesh",
    "load_bop_models",
    "read_models_info",
    "load_ycbv_models",
]

#: YCB-Video's 21 classes; class id = position + 1 (the order of the dataset's ``classes.txt``).
YCBV_CLASSES: Tuple[str, ...] = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can",
    "006_mustard_bottle", "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box",
    "010_potted_meat_can", "011_banana", "019_pitcher_base", "021_bleach_cleanser", "024_bowl",
    "025_mug", "035_power_drill", "036_wood_block", "037_scissors", "040_large_marker",
    "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
)  # fmt: skip

#: Symmetric classes under the YCB-Video (PoseCNN) protocol: bowl, wood block, large clamp,
#: extra-large clamp, foam brick.
YCBV_SYMMETRIC_IDS: Tuple[int, ...] = (13, 16, 19, 20, 21)

#: Farthest a ``models_info.json`` symmetry may move the model's surface centroid (a discrete
#: symmetry) or pass from it (a continuous symmetry's axis), a fraction of the diameter: a
#: symmetry maps the surface onto itself, and an approximate one of a scanned model still nearly.
BOP_SYMMETRY_CENTROID_TOLERANCE = 0.05
#: BOP's ycbv list of symmetric objects adds the master chef can, the mug and the marker.
BOP_YCBV_SYMMETRIC_IDS: Tuple[int, ...] = (1, 13, 14, 16, 18, 19, 20, 21)

_MM = 0.001


def point_set_diameter(points: np.ndarray, chunk: int = 2048) -> float:
    """The largest distance between two points of a set, exactly.

    The farthest pair of a point set lies on its convex hull, so only hull vertices are
    compared (brute force, in chunks); degenerate (flat) sets fall back to all points.

    Args:
        points (ndarray): ``[N, 3]`` points.
        chunk (int): rows compared at once, to bound memory.

    Returns:
        float: the diameter, in the points' unit.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be a non-empty [N, 3] array, got shape {points.shape}")
    try:
        candidates = points[ConvexHull(points).vertices]
    except QhullError:  # flat or tiny sets have no 3D hull: every point is a candidate then
        candidates = points
    best = 0.0
    for start in range(0, len(candidates), chunk):
        block = candidates[start : start + chunk]
        d2 = ((block[:, None, :] - candidates[None, :, :]) ** 2).sum(-1)
        best = max(best, float(d2.max()))
    return float(np.sqrt(best))


def sample_surface_points(mesh: trimesh.Trimesh, num_points: int, seed: int = 0) -> np.ndarray:
    """``num_points`` points on a mesh's surface, area-weighted, deterministic for a seed.

    Returns:
        ndarray: ``[num_points, 3]`` float32 points in the mesh's frame and unit.
    """
    if num_points <= 0:
        raise ValueError(f"num_points must be positive, got {num_points}")
    points, _ = trimesh.sample.sample_surface(mesh, int(num_points), seed=seed)
    return np.asarray(points, dtype=np.float32)


def load_mesh(path: Path, *, scale: float = 1.0, textures: bool = False) -> trimesh.Trimesh:
    """Load one mesh file as a single ``trimesh.Trimesh``, scaled to metres.

    Args:
        path (Path): a mesh file trimesh reads (``.ply``, ``.obj``, ``.stl``, ...).
        scale (float): metres per file unit (``0.001`` for BOP's millimetres).
        textures (bool): keep materials and textures (slow for large texture maps); geometry
            and vertex colours otherwise.
    """
    path = require_file(path, "object model mesh")
    kwargs = {} if textures else {"skip_materials": True}
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False, **kwargs)
    except Exception as exc:  # noqa: BLE001 - trimesh raises many types; re-raised with the path
        raise ValueError(f"unreadable object model mesh {path}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"object model mesh {path} has no triangles")
    if scale != 1.0:
        mesh.apply_scale(scale)
    return mesh


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One object's geometry, in metres, in its object frame.

    Args:
        obj_id (int): the dataset's id of the object (BOP ``obj_id``, YCB-Video class id).
        name (str): a human-readable class name.
        points (Tensor): ``[P, 3]`` float32 model points (surface samples) for the model's
            ``object_points`` and its ADD / ADD-S loss.
        eval_points (Tensor): ``[Q, 3]`` float32 points the metrics evaluate ADD / ADD-S on
            (YCB-Video ``points.xyz``, BOP ``models_eval`` vertices).
        diameter (float): the largest distance between two points of the object, metres.
        symmetric (bool): whether the object is evaluated with ADD-S.
        mesh (trimesh.Trimesh, optional): the surface, metres; needed to render object
            coordinates.
        symmetries_discrete (Tensor): ``[S, 4, 4]`` float32 BOP discrete symmetries
            (translation in metres), possibly empty.
        symmetries_continuous (tuple): BOP continuous symmetries as ``(axis [3], offset [3]
            metres)`` pairs.
    """

    obj_id: int
    name: str
    points: Tensor
    eval_points: Tensor
    diameter: float
    symmetric: bool
    mesh: Optional[trimesh.Trimesh] = None
    symmetries_discrete: Tensor = field(default_factory=lambda: torch.zeros(0, 4, 4))
    symmetries_continuous: Tuple[Tuple[Tuple[float, ...], Tuple[float, ...]], ...] = ()

    def __post_init__(self):
        for name in ("points", "eval_points"):
            value = getattr(self, name)
            if value.ndim != 2 or value.shape[1] != 3 or value.shape[0] == 0:
                raise ValueError(f"ObjectModel {self.obj_id} {name} must be a non-empty [N, 3] tensor, got {tuple(value.shape)}")
        if not self.diameter > 0:
            raise ValueError(f"ObjectModel {self.obj_id} diameter must be positive metres, got {self.diameter}")

    @classmethod
    def from_mesh(
        cls,
        obj_id: int,
        mesh: trimesh.Trimesh,
        *,
        name: Optional[str] = None,
        symmetric: bool = False,
        num_points: int = 1024,
        eval_points: Optional[np.ndarray] = None,
        diameter: Optional[float] = None,
        seed: int = 0,
    ) -> "ObjectModel":
        """Build a model from a mesh in metres.

        Args:
            obj_id (int): the object's id.
            mesh (trimesh.Trimesh): the surface in the object frame, metres.
            name (str, optional): class name; ``obj_<id>`` by default.
            symmetric (bool): whether the object is evaluated with ADD-S.
            num_points (int): model points sampled on the surface (deterministic for ``seed``).
            eval_points (ndarray, optional): ``[Q, 3]`` evaluation points; the mesh vertices
                by default.
            diameter (float, optional): metres; the exact vertex diameter by default.
            seed (int): sampling seed.
        """
        vertices = np.asarray(mesh.vertices, dtype=np.float64)
        eval_points = vertices if eval_points is None else np.asarray(eval_points)
        return cls(
            obj_id=int(obj_id),
            name=name if name is not None else f"obj_{int(obj_id):06d}",
            points=torch.from_numpy(sample_surface_points(mesh, num_points, seed=seed + int(obj_id))),
            eval_points=torch.as_tensor(eval_points, dtype=torch.float32),
            diameter=float(diameter) if diameter is not None else point_set_diameter(vertices),
            symmetric=bool(symmetric),
            mesh=mesh,
        )


class ObjectModelSet(Mapping[int, ObjectModel]):
    """The object models of a dataset, keyed by the dataset's object id.

    Args:
        models (Iterable[ObjectModel]): the models; ids must be unique.
    """

    def __init__(self, models: Iterable[ObjectModel]):
        self._models: Dict[int, ObjectModel] = {}
        for model in models:
            if model.obj_id in self._models:
                raise ValueError(f"duplicate object id {model.obj_id} in ObjectModelSet")
            self._models[model.obj_id] = model
        self._models = dict(sorted(self._models.items()))

    def __getitem__(self, obj_id: int) -> ObjectModel:
        try:
            return self._models[int(obj_id)]
        except KeyError:
            raise KeyError(f"object id {obj_id} has no model; known ids: {sorted(self._models)}") from None

    def __iter__(self) -> Iterator[int]:
        return iter(self._models)

    def __len__(self) -> int:
        return len(self._models)

    def __repr__(self) -> str:
        return f"ObjectModelSet({len(self)} objects: {', '.join(m.name for m in self._models.values())})"

    @classmethod
    def from_meshes(
        cls,
        meshes: Mapping[int, trimesh.Trimesh],
        *,
        names: Optional[Mapping[int, str]] = None,
        symmetric_ids: Iterable[int] = (),
        num_points: int = 1024,
        seed: int = 0,
    ) -> "ObjectModelSet":
        """Models from meshes in metres (one's own objects).

        Args:
            meshes (Mapping[int, trimesh.Trimesh]): object id -> mesh, object frame, metres.
            names (Mapping[int, str], optional): object id -> class name.
            symmetric_ids (Iterable[int]): ids evaluated with ADD-S.
            num_points (int): model points sampled per object.
            seed (int): sampling seed.
        """
        symmetric_ids = {int(i) for i in symmetric_ids}
        names = dict(names or {})
        return cls(
            ObjectModel.from_mesh(
                obj_id, mesh, name=names.get(obj_id), symmetric=obj_id in symmetric_ids, num_points=num_points, seed=seed
            )
            for obj_id, mesh in meshes.items()
        )

    # --- views used by the model, the metrics and the renderer ------------------------------
    @property
    def names(self) -> Dict[int, str]:
        """Object id -> class name."""
        return {i: m.name for i, m in self._models.items()}

    @property
    def symmetric_ids(self) -> Tuple[int, ...]:
        """Ids of the objects evaluated with ADD-S."""
        return tuple(i for i, m in self._models.items() if m.symmetric)

    @property
    def diameters(self) -> Dict[int, float]:
        """Object id -> diameter in metres."""
        return {i: m.diameter for i, m in self._models.items()}

    def meshes(self) -> Dict[int, trimesh.Trimesh]:
        """Object id -> mesh (metres) for every model that has one, e.g. for a renderer."""
        return {i: m.mesh for i, m in self._models.items() if m.mesh is not None}

    def object_points(self, label_map: Optional[Mapping[int, int]] = None, num_points: Optional[int] = None) -> Tensor:
        """Model points stacked by class label, for the model's ``object_points``.

        Args:
            label_map (Mapping[int, int], optional): object id -> class label (1-based, as
                the dataset's targets); identity by default.
            num_points (int, optional): points per class (see
                :meth:`DatasetClasses.object_points <uni6d_tv.datasets.DatasetClasses.object_points>`).

        Returns:
            Tensor: ``[num_classes, P, 3]`` float32, metres, indexed by label; row 0 is the
            background and stays zero, so ``num_classes = max label + 1`` as torchvision
            counts classes.
        """
        label_map = {i: i for i in self._models} if label_map is None else dict(label_map)
        return DatasetClasses.from_models(self, label_map).object_points(num_points)


# --- BOP ---------------------------------------------------------------------------------------


def read_models_info(path: Path) -> Dict[int, Dict[str, Any]]:
    """A BOP ``models_info.json``: each object's entry (``diameter``, ``symmetries_*``, mm) by obj_id.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not JSON, not an object, or keys that are not integer obj_ids.
    """
    return int_keyed(read_json(path, "BOP models_info.json"), f"BOP models_info.json {path}", "obj_id")


def _bop_symmetries(info: Mapping, info_path: Path, obj_id: int):
    try:
        discrete = np.asarray(info.get("symmetries_discrete", []), dtype=np.float64).reshape(-1, 4, 4)
        continuous = tuple(
            (tuple(float(a) for a in s["axis"]), tuple(float(o) * _MM for o in s["offset"]))
            for s in info.get("symmetries_continuous", [])
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"malformed symmetries of object {obj_id} in {info_path}: {exc}") from exc
    discrete[:, :3, 3] *= _MM
    return discrete, continuous


def _surface_centroid(mesh: trimesh.Trimesh) -> np.ndarray:
    """The centroid of the mesh's surface (its triangles' centres weighted by their areas)."""
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    centres = np.asarray(mesh.triangles_center, dtype=np.float64)
    return (area[:, None] * centres).sum(axis=0) / max(float(area.sum()), np.finfo(np.float64).tiny)


def _check_symmetries(
    discrete: np.ndarray, continuous: Sequence, mesh: trimesh.Trimesh, diameter: float, info_path: Path, obj_id: int
) -> None:
    """Refuse ``models_info.json`` symmetries that cannot be symmetries of the mesh.

    A symmetry maps the surface onto itself, and so keeps the surface's centroid: a discrete
    one must be a proper rigid motion (a rotation, bottom row ``0 0 0 1``) that moves the
    centroid by at most ``BOP_SYMMETRY_CENTROID_TOLERANCE`` diameters, a continuous one's axis
    must pass that close to the centroid. Entries that break this (a NaN, a reflection, a
    translation that shifts the object) would score wrong poses as right.
    """
    where = f"object {obj_id} in {info_path}"
    limit = BOP_SYMMETRY_CENTROID_TOLERANCE * diameter
    centroid = _surface_centroid(mesh)
    for n, matrix in enumerate(discrete):
        if not np.isfinite(matrix).all():
            raise ValueError(f"malformed symmetries_discrete {n} of {where}: not finite, got {matrix.tolist()}")
        if np.abs(matrix[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
            raise ValueError(
                f"malformed symmetries_discrete {n} of {where}: the last row must be 0 0 0 1, got {matrix[3].tolist()}"
            )
        error = float(rotation_error(torch.from_numpy(matrix[:3, :3])))
        if not error <= ROTATION_TOLERANCE:
            raise ValueError(
                f"malformed symmetries_discrete {n} of {where}: its 3x3 part must be a rotation (R R^T = I and "
                f"det R = +1 within {ROTATION_TOLERANCE:g}), got {matrix[:3, :3].tolist()} (off by {error:.3g})"
            )
        shift = float(np.linalg.norm(matrix[:3, :3] @ centroid + matrix[:3, 3] - centroid))
        if shift > limit:
            raise ValueError(
                f"malformed symmetries_discrete {n} of {where}: it moves the model's surface centroid by "
                f"{shift / _MM:.4g} mm, more than {BOP_SYMMETRY_CENTROID_TOLERANCE:g} of the diameter "
                f"({limit / _MM:.4g} mm); a symmetry maps the model onto itself (translations are mm)"
            )
    for n, (axis, offset) in enumerate(continuous):
        axis, offset = np.asarray(axis, dtype=np.float64), np.asarray(offset, dtype=np.float64)
        if axis.shape != (3,) or offset.shape != (3,) or not (np.isfinite(axis).all() and np.isfinite(offset).all()):
            raise ValueError(f"malformed symmetries_continuous {n} of {where}: needs a finite axis [3] and offset [3]")
        if not np.linalg.norm(axis) > 0:
            raise ValueError(f"malformed symmetries_continuous {n} of {where}: the axis is zero")
        axis = axis / np.linalg.norm(axis)
        away = centroid - offset
        distance = float(np.linalg.norm(away - (away @ axis) * axis))
        if distance > limit:
            raise ValueError(
                f"malformed symmetries_continuous {n} of {where}: its axis passes {distance / _MM:.4g} mm from the "
                f"model's surface centroid, more than {BOP_SYMMETRY_CENTROID_TOLERANCE:g} of the diameter "
                f"({limit / _MM:.4g} mm); a symmetry axis runs through the model (offsets are mm)"
            )


def _check_mesh_scale(mesh: trimesh.Trimesh, diameter: float, mesh_path: Path, info_path: Path, obj_id: int) -> None:
    """Refuse a mesh whose size disagrees with its ``models_info.json`` diameter (another unit).

    A point set's diameter lies between the longest side of its bounding box and the box's
    diagonal; half the side and twice the diagonal leave room for a diameter measured on
    other points of the same surface (e.g. ``models_eval``), and none for a mesh in metres
    or centimetres where millimetres are expected.
    """
    extents = np.asarray(mesh.extents, dtype=np.float64)
    low, high = 0.5 * float(extents.max()), 2.0 * float(np.linalg.norm(extents))
    if not low <= diameter <= high:
        raise ValueError(
            f"object {obj_id}: {mesh_path} spans {extents.max() / _MM:.4g} mm (longest bounding-box side) but "
            f"{info_path} gives a diameter of {diameter / _MM:.4g} mm: the mesh or the diameter is in another unit "
            "(BOP meshes and diameters are millimetres)"
        )


def load_bop_models(
    models_dir: Path,
    *,
    obj_ids: Optional[Iterable[int]] = None,
    names: Optional[Mapping[int, str]] = None,
    num_points: int = 1024,
    seed: int = 0,
) -> ObjectModelSet:
    """Load a BOP models folder (``models/``, ``models_eval/``, ...), converting mm to metres.

    Reads ``models_info.json`` (``diameter`` in mm, ``symmetries_discrete`` /
    ``symmetries_continuous``) and ``obj_XXXXXX.ply`` for each object. An object is symmetric
    when it has any symmetry. The evaluation points are the mesh vertices (BOP evaluates on
    the ``models_eval`` vertices: load that folder for them).

    Args:
        models_dir (Path): the folder holding ``models_info.json`` and the ``.ply`` files.
        obj_ids (Iterable[int], optional): load only these objects; all by default.
        names (Mapping[int, str], optional): object id -> class name (``obj_XXXXXX`` by default).
        num_points (int): model points sampled per object.
        seed (int): sampling seed.

    Raises:
        FileNotFoundError: a missing ``models_info.json`` or ``.ply``.
        ValueError: malformed entries, or an ``obj_ids`` entry that ``models_info.json`` lacks.
    """
    models_dir = Path(models_dir)
    info_path = models_dir / "models_info.json"
    infos = read_models_info(info_path)
    wanted = sorted(infos) if obj_ids is None else sorted({int(i) for i in obj_ids})
    missing = [i for i in wanted if i not in infos]
    if missing:
        raise ValueError(f"object ids {missing} are missing from {info_path} (it has {sorted(infos)})")
    names = dict(names or {})
    models = []
    for obj_id in wanted:
        info = infos[obj_id]
        try:
            diameter = float(info["diameter"]) * _MM
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed entry for object {obj_id} in {info_path}: needs a numeric 'diameter' (mm)") from exc
        if not (math.isfinite(diameter) and diameter > 0):
            raise ValueError(
                f"malformed entry for object {obj_id} in {info_path}: 'diameter' must be a positive number of mm, "
                f"got {info['diameter']!r}"
            )
        discrete, continuous = _bop_symmetries(info, info_path, obj_id)
        mesh_path = models_dir / f"obj_{obj_id:06d}.ply"
        mesh = load_mesh(mesh_path, scale=_MM)
        _check_mesh_scale(mesh, diameter, mesh_path, info_path, obj_id)
        _check_symmetries(discrete, continuous, mesh, diameter, info_path, obj_id)
        base = ObjectModel.from_mesh(obj_id, mesh, name=names.get(obj_id), num_points=num_points, diameter=diameter, seed=seed)
        models.append(
            ObjectModel(
                obj_id=obj_id,
                name=base.name,
                points=base.points,
                eval_points=base.eval_points,
                diameter=diameter,
                symmetric=len(discrete) > 0 or len(continuous) > 0,
                mesh=mesh,
                symmetries_discrete=torch.as_tensor(discrete, dtype=torch.float32),
                symmetries_continuous=continuous,
            )
        )
    return ObjectModelSet(models)


# --- YCB-Video ---------------------------------------------------------------------------------

_YCBV_MESH_FILES = ("textured.obj", "textured.ply", "nontextured.ply", "textured_simple.obj")


def _read_points_xyz(path: Path) -> np.ndarray:
    path = require_file(path, "YCB-Video points.xyz")
    try:
        points = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise ValueError(f"malformed YCB-Video points file {path}: {exc}") from exc
    if points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"malformed YCB-Video points file {path}: expected rows of 3 numbers, got shape {points.shape}")
    return points


def load_ycbv_models(
    models_dir: Path,
    *,
    classes: Sequence[str] = YCBV_CLASSES,
    symmetric_ids: Iterable[int] = YCBV_SYMMETRIC_IDS,
    meshes: bool = True,
    num_points: int = 1024,
    seed: int = 0,
) -> ObjectModelSet:
    """Load YCB-Video models: ``<models_dir>/<class name>/points.xyz`` (+ a mesh where present).

    The class id is the 1-based position in ``classes``. The evaluation points and the
    diameter come from ``points.xyz``, as the YCB-Video protocol uses them. The model points
    are surface samples of the mesh (the first of ``textured.obj``, ``textured.ply``,
    ``nontextured.ply``, ``textured_simple.obj`` found), or a deterministic subset of
    ``points.xyz`` without a mesh.

    Args:
        models_dir (Path): the ``models`` folder.
        classes (Sequence[str]): class names in id order.
        symmetric_ids (Iterable[int]): class ids evaluated with ADD-S; YCB-Video's
            (PoseCNN) set by default, ``BOP_YCBV_SYMMETRIC_IDS`` for BOP's.
        meshes (bool): load meshes (needed to render object coordinates).
        num_points (int): model points per object.
        seed (int): sampling seed.
    """
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise FileNotFoundError(f"missing YCB-Video models folder: {models_dir} does not exist")
    symmetric_ids = {int(i) for i in symmetric_ids}
    models = []
    for obj_id, name in enumerate(classes, start=1):
        folder = models_dir / name
        eval_points = _read_points_xyz(folder / "points.xyz")
        diameter = point_set_diameter(eval_points)
        mesh_path = next((folder / f for f in _YCBV_MESH_FILES if (folder / f).is_file()), None) if meshes else None
        mesh = load_mesh(mesh_path) if mesh_path is not None else None
        if mesh is not None:
            points = sample_surface_points(mesh, num_points, seed=seed + obj_id)
        else:
            points = resample_points(torch.as_tensor(eval_points), num_points, seed=seed + obj_id).numpy()
        models.append(
            ObjectModel(
                obj_id=obj_id,
                name=name,
                points=torch.from_numpy(points),
                eval_points=torch.as_tensor(eval_points, dtype=torch.float32),
                diameter=diameter,
                symmetric=obj_id in symmetric_ids,
                mesh=mesh,
            )
        )
    return ObjectModelSet(models)
