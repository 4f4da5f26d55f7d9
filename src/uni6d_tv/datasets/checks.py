"""Check a dataset's ground truth against its own depth, masks and models: :func:`check_dataset`.

For each annotated instance of each frame it measures

- the median distance of the back-projected masked depth to the posed model surface (the
  depth, the intrinsics, the pose and the model must agree for it to be small: a real
  RGB-D sensor gives a few millimetres);
- the IoU of the instance's mask with its silhouette rendered from the ground-truth pose,
  with the frame's other instances occluding it (the intrinsics and the pose);
- the ratio of the median masked depth to the pose's distance ``t_z`` (about 1: depth and
  poses in the same units) and of the model's diameter to the extent of the masked points
  (about 1: the model in the poses' units),

and flags what looks wrong: depth or model units, a wrong pose of one instance, or a
frame whose instances all fail (a wrong ``K``, or depth not registered to the colour image).

Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch

__all__ = ["InstanceCheck", "DatasetCheck", "check_dataset"]

#: A median surface distance above this (metres) flags the instance.
MAX_SURFACE_DISTANCE_M = 0.01
#: A silhouette IoU below this flags the instance.
MIN_SILHOUETTE_IOU = 0.5
# depth / t_z is within a factor of 2 of 1 in the same units, a factor of 10 off (cm against
# mm) or 1000 (mm against m) otherwise. The masked points of a partly hidden object span less
# than its diameter, so that ratio has a wider range: it catches millimetres against metres
_DEPTH_RATIO_RANGE = (0.5, 2.0)
_DIAMETER_RATIO_RANGE = (0.1, 30.0)
# surface points sampled per model; their spacing only matters through the plane fit below
_SURFACE_SAMPLES = 40_000
# masked pixels measured per instance, a seeded subset: the median settles long before
_MAX_PIXELS = 4_000
# fewer measured pixels than this: too little of the object is seen to judge it
_MIN_PIXELS = 30


@dataclass(frozen=True)
class InstanceCheck:
    """The checks of one annotated instance.

    Attributes:
        image (str): the frame's name (``scene_image`` for BOP, ``sequence/frame`` for YCB-Video).
        label (int): the instance's class label.
        name (str): the object's name.
        pixels (int): masked pixels with measured depth.
        surface_m (float): median distance of those pixels' camera points to the posed model
            surface, metres (NaN below ``_MIN_PIXELS`` pixels).
        iou (float): IoU of the mask with the silhouette rendered from the pose.
        depth_ratio (float): median masked depth over the pose's ``t_z``.
        diameter_ratio (float): the model's diameter over the masked points' extent.
        flags (tuple[str, ...]): what looks wrong (empty: nothing).
    """

    image: str
    label: int
    name: str
    pixels: int
    surface_m: float
    iou: float
    depth_ratio: float
    diameter_ratio: float
    flags: Tuple[str, ...]


@dataclass(frozen=True)
class DatasetCheck:
    """What :func:`check_dataset` found.

    Attributes:
        instances (tuple[InstanceCheck, ...]): every checked instance, frame by frame.
        frame_flags (dict[str, tuple[str, ...]]): flags of whole frames, by frame name.
        images (int): frames checked.
    """

    instances: Tuple[InstanceCheck, ...]
    frame_flags: Dict[str, Tuple[str, ...]]
    images: int

    @property
    def passed(self) -> bool:
        """No instance and no frame is flagged."""
        return not self.frame_flags and not any(i.flags for i in self.instances)

    def per_object(self) -> List[Tuple[str, int, float, float, int]]:
        """``(name, instances, median surface_m, median iou, flagged)`` per object, by name."""
        rows = []
        for name in sorted({i.name for i in self.instances}):
            mine = [i for i in self.instances if i.name == name]
            surface = [i.surface_m for i in mine if np.isfinite(i.surface_m)]
            rows.append((name, len(mine), float(np.median(surface)) if surface else float("nan"),
                         float(np.median([i.iou for i in mine])), sum(bool(i.flags) for i in mine)))  # fmt: skip
        return rows

    def to_text(self) -> str:
        """Per-instance rows, per-object medians and the verdict, as ``uni6d check`` prints them."""
        lines = [f"{'image':<22} {'object':<24} {'pixels':>7} {'surface mm':>10} {'IoU':>5} "
                 f"{'depth/t_z':>9} {'diam/extent':>11}  flags"]  # fmt: skip
        for i in self.instances:
            lines.append(
                f"{i.image:<22} {i.name:<24} {i.pixels:>7} {i.surface_m * 1e3:>10.2f} {i.iou:>5.2f} "
                f"{i.depth_ratio:>9.3g} {i.diameter_ratio:>11.3g}  {'; '.join(i.flags)}"
            )
        lines += ["", f"{'per object':<24} {'instances':>9} {'median surface mm':>17} {'median IoU':>10} {'flagged':>7}"]
        for name, count, surface, iou, flagged in self.per_object():
            lines.append(f"{name:<24} {count:>9} {surface * 1e3:>17.2f} {iou:>10.2f} {flagged:>7}")
        for image, flags in self.frame_flags.items():
            lines.append(f"frame {image}: {'; '.join(flags)}")
        surfaces = [i.surface_m for i in self.instances if np.isfinite(i.surface_m)]
        flagged = sum(bool(i.flags) for i in self.instances)
        lines.append(
            f"{self.images} images, {len(self.instances)} instances: median surface distance "
            f"{np.median(surfaces) * 1e3 if surfaces else float('nan'):.2f} mm; "
            + ("PASS" if self.passed else f"FLAGGED ({flagged} instances, {len(self.frame_flags)} frames)")
        )
        return "\n".join(lines) + "\n"


class _Surface:
    """Distance of points to a mesh surface: the nearest of dense surface samples, then the
    distance to that sample's tangent plane where the point is near it (removing the samples'
    spacing from the distance)."""

    def __init__(self, mesh: Any):
        from scipy.spatial import cKDTree

        points, faces = mesh.sample(_SURFACE_SAMPLES, return_index=True, seed=0)
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(mesh.face_normals[faces], dtype=np.float64)
        self.tree = cKDTree(self.points)
        self.spacing = float(np.sqrt(mesh.area / _SURFACE_SAMPLES))

    def distance(self, points: np.ndarray) -> np.ndarray:
        euclidean, nearest = self.tree.query(points)
        plane = np.abs(((points - self.points[nearest]) * self.normals[nearest]).sum(-1))
        return np.where(euclidean < 3 * self.spacing, plane, euclidean)


def check_dataset(dataset: Any, *, max_images: Optional[int] = None, seed: int = 0) -> DatasetCheck:
    """Check every instance of a :class:`~uni6d_tv.datasets.BOPDataset` or
    :class:`~uni6d_tv.datasets.YCBVideoDataset` loaded with its models' meshes.

    Args:
        dataset: the dataset; ``dataset.models`` holds each object's mesh and
            ``dataset.label_map`` maps its object ids to the targets' labels. Load it with
            ``check_units=False``: the loaders' unit check refuses a frame that this
            function measures and reports (a refused frame is flagged with the loader's message).
        max_images (int, optional): check the first this many frames only.
        seed (int): seeds the subset of pixels measured per instance.

    Returns:
        DatasetCheck: per-instance measures and flags.

    Raises:
        ValueError: the dataset has no model meshes, or ``max_images`` is not positive.
    """
    from ..frame import frame_points
    from ..overlay import intrinsics_from_frame
    from ..renderer import RaycastRenderer

    models = getattr(dataset, "models", None)
    if models is None or not models.meshes():
        raise ValueError("checking a dataset needs its object models' meshes (load the dataset with its models)")
    if max_images is not None and max_images < 1:
        raise ValueError(f"max_images must be positive, got {max_images}")
    object_of = {label: obj_id for obj_id, label in dataset.label_map.items()}
    renderer = RaycastRenderer(models.meshes())
    surfaces: Dict[int, _Surface] = {}
    generator = np.random.default_rng(seed)
    count = len(dataset) if max_images is None else min(max_images, len(dataset))
    instances: List[InstanceCheck] = []
    frame_flags: Dict[str, Tuple[str, ...]] = {}
    for index in range(count):
        name = _image_name(dataset, index)
        try:
            frame, target = dataset[index]
        except ValueError as exc:  # a loader's own checks (e.g. check_units=True) refused the frame
            frame_flags[name] = (f"cannot be loaded: {exc}",)
            continue
        points = frame_points(frame.as_subclass(torch.Tensor)).numpy().astype(np.float64)  # [3, H, W]
        height, width = points.shape[-2:]
        labels = target["labels"].tolist()
        obj_ids = [object_of[label] for label in labels]
        R, t = target["rotations"].numpy().astype(np.float64), target["translations"].numpy().astype(np.float64)
        rendered = renderer.render(obj_ids, R, t, intrinsics_from_frame(frame).numpy(), width, height)
        checks = []
        for n, (label, obj_id) in enumerate(zip(labels, obj_ids)):
            mask = target["masks"][n].numpy().astype(bool)
            measured = mask & (points[2] > 0)
            camera = points[:, measured].T
            if len(camera) > _MAX_PIXELS:
                camera = camera[generator.choice(len(camera), _MAX_PIXELS, replace=False)]
            silhouette = rendered.instance == n
            union = (mask | silhouette).sum()
            iou = float((mask & silhouette).sum() / union) if union else 0.0
            model = models[obj_id]
            if len(camera) >= _MIN_PIXELS:
                if obj_id not in surfaces:
                    surfaces[obj_id] = _Surface(model.mesh)
                in_object = (camera - t[n]) @ R[n]  # R^T (x - t), row-wise
                surface = float(np.median(surfaces[obj_id].distance(in_object)))
                depth_ratio = float(np.median(camera[:, 2]) / t[n][2]) if t[n][2] > 0 else float("nan")
                spread = np.percentile(camera, 95, axis=0) - np.percentile(camera, 5, axis=0)
                extent = float(np.linalg.norm(spread))
                diameter_ratio = model.diameter / extent if extent > 0 else float("nan")
            else:
                surface = depth_ratio = diameter_ratio = float("nan")
            flags = _flags(len(camera), surface, iou, depth_ratio, diameter_ratio)
            checks.append(InstanceCheck(name, label, model.name, int(measured.sum()), surface, iou, depth_ratio,
                                        diameter_ratio, flags))  # fmt: skip
        if len(checks) > 1 and all("silhouette" in " ".join(c.flags) for c in checks):
            frame_flags[name] = ("every instance's silhouette disagrees with its mask: a wrong K, or depth and "
                                 "colour not registered",)  # fmt: skip
        instances += checks
    return DatasetCheck(tuple(instances), frame_flags, count)


def _flags(pixels: int, surface: float, iou: float, depth_ratio: float, diameter_ratio: float) -> Tuple[str, ...]:
    flags = []
    if pixels < _MIN_PIXELS:
        flags.append(f"only {pixels} masked pixels with depth")
    if np.isfinite(depth_ratio) and not _DEPTH_RATIO_RANGE[0] <= depth_ratio <= _DEPTH_RATIO_RANGE[1]:
        flags.append(f"depth units: the masked depth is {depth_ratio:.3g} x the pose's t_z")
    if np.isfinite(diameter_ratio) and not _DIAMETER_RATIO_RANGE[0] <= diameter_ratio <= _DIAMETER_RATIO_RANGE[1]:
        flags.append(f"model units: the model's diameter is {diameter_ratio:.3g} x the masked points' extent")
    if np.isfinite(surface) and surface > MAX_SURFACE_DISTANCE_M:
        flags.append(f"pose: the depth lies {surface * 1e3:.1f} mm from the posed model")
    if iou < MIN_SILHOUETTE_IOU:
        flags.append(f"silhouette: IoU {iou:.2f} with the mask")
    return tuple(flags)


def _image_name(dataset: Any, index: int) -> str:
    keys = getattr(dataset, "image_keys", None)
    if keys:
        key = keys[index]
        return "_".join(f"{k:06d}" if isinstance(k, int) else str(k) for k in key)
    frames = getattr(dataset, "frames", None)  # YCB-Video: path prefixes, named below the root
    if frames is None:
        return f"{index:06d}"
    prefix = Path(frames[index])
    return str(prefix.relative_to(dataset.root)) if prefix.is_relative_to(dataset.root) else prefix.name

