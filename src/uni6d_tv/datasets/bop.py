"""BOP-format datasets (LineMOD, LineMOD-Occlusion, YCB-Video, T-LESS, ... and ``uni6d synth``).

Layout read (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    <root>/models/models_info.json            diameter, symmetries per obj_id (mm)
    <root>/models/obj_000001.ply              meshes (mm); also models_eval/
    <root>/<split>/<scene:06d>/scene_gt.json       per image: [{obj_id, cam_R_m2c, cam_t_m2c (mm)}]
    <root>/<split>/<scene:06d>/scene_camera.json   per image: {cam_K (row-major), depth_scale}
    <root>/<split>/<scene:06d>/scene_gt_info.json  per image: [{visib_fract, px_count_visib, ...}]
    <root>/<split>/<scene:06d>/rgb/<im:06d>.png|jpg
    <root>/<split>/<scene:06d>/depth/<im:06d>.png  depth * depth_scale = mm
    <root>/<split>/<scene:06d>/mask_visib/<im:06d>_<gt:06d>.png   (and mask/)
    <root>/test_targets_bop19.json            the official test targets

Everything is converted to metres once, at load. Object coordinates are rendered from the
models at the ground-truth poses (BOP ships none).

Convention: metres; ``x_cam = R @ x_obj + t``; see :mod:`uni6d_tv.datasets.targets` for the
sample.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch.utils.data

from ..geometry import ROTATION_TOLERANCE, check_intrinsics, rotation_error
from .bad_frames import BadFrameSkipper
from .classes import DatasetClasses
from .files import int_keyed, json_int, read_image, read_image_size, read_json
from .object_coords import ObjectCoordinateRenderer
from .object_models import ObjectModelSet, load_bop_models
from .targets import build_sample, check_depth_units

__all__ = ["BOPDataset", "read_bop_test_targets"]

_MM = 0.001
_MASK_TYPES = ("mask_visib", "mask")
_RGB_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif")


@dataclass(frozen=True)
class _Instance:
    gt_index: int
    obj_id: int
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3] metres
    visib_fract: Optional[float]


@dataclass(frozen=True)
class _Image:
    scene_dir: Path
    scene_id: int
    im_id: int
    K: np.ndarray  # [3, 3]
    depth_scale: float  # mm per depth unit
    instances: Tuple[_Instance, ...]


def _numbers(value: Any, count: int, where: str, key: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        array = None
    if array is None or array.size != count or not np.isfinite(array).all():
        raise ValueError(f"malformed {where}: '{key}' must be {count} finite numbers, got {value!r}")
    return array


def _rotation(value: Any, where: str) -> np.ndarray:
    R = _numbers(value, 9, where, "cam_R_m2c").reshape(3, 3)
    error = float(rotation_error(torch.from_numpy(R)))
    if not error <= ROTATION_TOLERANCE:
        raise ValueError(
            f"malformed {where}: 'cam_R_m2c' must be a rotation (orthonormal, determinant +1, within "
            f"{ROTATION_TOLERANCE:g}), got {R.tolist()} (R R^T - I or det R - 1 is off by {error:.3g})"
        )
    return R


def _intrinsics(value: Any, where: str) -> np.ndarray:
    K = _numbers(value, 9, where, "cam_K").reshape(3, 3)
    try:
        check_intrinsics(torch.from_numpy(K))
    except ValueError as exc:
        raise ValueError(f"malformed {where}: 'cam_K' (row-major [fx, 0, cx, 0, fy, cy, 0, 0, 1]) is wrong: {exc}") from exc
    return K


def read_bop_test_targets(path: Union[str, Path]) -> List[Tuple[int, int]]:
    """The sorted, unique ``(scene_id, im_id)`` pairs of a BOP test-target list.

    Reads both ``test_targets_bop19.json`` (``scene_id, im_id, obj_id, inst_count`` entries)
    and ``test_targets_bop24.json`` (``scene_id, im_id``) style lists.
    """
    path = Path(path)
    entries = read_json(path, "BOP test targets file")
    if not isinstance(entries, list):
        raise ValueError(f"malformed BOP test targets file {path}: expected a list of {{scene_id, im_id, ...}} entries")
    pairs = set()
    for n, entry in enumerate(entries):
        try:
            where = f"entry {n} of BOP test targets file {path}"
            pairs.add((json_int(entry["scene_id"], where, "scene_id"), json_int(entry["im_id"], where, "im_id")))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(
                f"malformed entry {n} of BOP test targets file {path}: needs integer scene_id and im_id, got {entry!r}"
            ) from exc
    return sorted(pairs)


class BOPDataset(torch.utils.data.Dataset):
    """A BOP split as ``(frame, target)`` samples for ``uni6d_tv`` models.

    Labels are ``label_map[obj_id]``; objects outside ``label_map`` are not targets (they
    still occlude). Instances are dropped when their mask has fewer than
    ``min_visible_pixels`` pixels or their ``visib_fract`` is below ``min_visib_fract``.

    Args:
        root (str or Path): the dataset folder (holding ``models/`` and the split folders).
        split (str): the split folder, e.g. ``"test"``, ``"train_pbr"``, ``"train_synt"``.
        models_dir (str): the models folder inside ``root``: ``"models"`` or ``"models_eval"``.
            Its meshes also render the object coordinates, so ``"models"`` (the full surface)
            gives the targets that match the masks best.
        models (ObjectModelSet, optional): use these models instead of loading ``models_dir``.
        mask_type (str): ``"mask_visib"`` (visible masks, default) or ``"mask"`` (full masks).
        targets_file (str or Path, optional): a test-target list (e.g.
            ``"test_targets_bop19.json"``, relative to ``root`` or absolute) that selects the
            images; every annotated instance of a selected image is kept.
        scene_ids (Iterable[int], optional): only these scenes.
        label_map (Mapping[int, int], optional): obj_id -> class label (>= 1); the identity over
            the models' ids by default.
        min_visible_pixels (int): smallest kept mask, in pixels (at least 1).
        min_visib_fract (float): smallest kept ``visib_fract`` (needs ``scene_gt_info.json``).
        transforms (callable, optional): ``transforms(frame, target) -> (frame, target)``.
        depth_fill (callable, optional): applied to the metric ``[H, W]`` depth before encoding,
            e.g. :class:`~uni6d_tv.datasets.DepthHoleFilling`; off by default.
        check_units (bool): compare the depth with the poses and the models' size (see
            :func:`~uni6d_tv.datasets.targets.check_depth_units`).
        num_points (int): model points sampled per object when loading ``models_dir``.
        skip_bad_frames (bool): return ``None`` for a frame that cannot be loaded (a missing or
            unreadable image, an all-zero depth image, depth that disagrees with the poses),
            with a warning naming it, instead of raising; :attr:`skipped_frames` lists them.
            The engine's ``collate_fn`` and training loader leave such frames out. Off by
            default: a bad frame is an error.

    Images that ``scene_camera.json`` (or ``targets_file``) lists but ``scene_gt.json`` does not
    annotate are left out with a warning.

    Raises:
        FileNotFoundError: a missing folder or file, named.
        ValueError: a malformed JSON entry (e.g. a ``cam_R_m2c`` that is not a rotation, a
            ``cam_K`` that is not an intrinsics matrix), or an object id missing from
            ``models_info.json``, naming the file and the image.
    """

    def __init__(
        self,
        root: Union[str, Path],
        split: str = "test",
        *,
        models_dir: str = "models",
        models: Optional[ObjectModelSet] = None,
        mask_type: str = "mask_visib",
        targets_file: Union[str, Path, None] = None,
        scene_ids: Optional[Iterable[int]] = None,
        label_map: Optional[Mapping[int, int]] = None,
        min_visible_pixels: int = 1,
        min_visib_fract: float = 0.0,
        transforms: Optional[Callable[[Any, Dict[str, Any]], Tuple[Any, Dict[str, Any]]]] = None,
        depth_fill: Optional[Callable[[np.ndarray], np.ndarray]] = None,
        check_units: bool = True,
        num_points: int = 1024,
        skip_bad_frames: bool = False,
    ):
        if mask_type not in _MASK_TYPES:
            raise ValueError(f"mask_type must be one of {_MASK_TYPES}, got {mask_type!r}")
        self.root = Path(root)
        self.split = split
        self.mask_type = mask_type
        self.min_visible_pixels = int(min_visible_pixels)
        self.min_visib_fract = float(min_visib_fract)
        self.transforms = transforms
        self.depth_fill = depth_fill
        self.check_units = check_units
        split_dir = self.root / split
        if not split_dir.is_dir():
            raise FileNotFoundError(f"missing BOP split folder: {split_dir} does not exist")

        self.models_info_path = self.root / models_dir / "models_info.json"
        self.models = models if models is not None else load_bop_models(self.root / models_dir, num_points=num_points)
        if label_map is None:
            label_map = {i: i for i in self.models}
        self.label_map: Dict[int, int] = {int(k): int(v) for k, v in label_map.items()}
        bad = {k: v for k, v in self.label_map.items() if v < 1}
        if bad:
            raise ValueError(f"label_map must map obj_ids to labels >= 1 (0 is background), got {bad}")
        unmodelled = sorted(set(self.label_map) - set(self.models))
        if unmodelled:
            raise ValueError(f"label_map names object ids {unmodelled} that are missing from {self.models_info_path}")

        selected = read_bop_test_targets(self._resolve(targets_file)) if targets_file is not None else None
        wanted_scenes = None if scene_ids is None else {int(s) for s in scene_ids}
        if selected is not None:
            targeted = {s for s, _ in selected}
            wanted_scenes = targeted if wanted_scenes is None else wanted_scenes & targeted
        self.images: List[_Image] = self._index(split_dir, wanted_scenes, None if selected is None else set(selected))
        if not self.images:
            raise ValueError(f"no images selected in {split_dir} (scene_ids={scene_ids}, targets_file={targets_file})")
        if selected is not None:
            unannotated = sorted(set(selected) - set(self.image_keys))
            if unannotated:
                warnings.warn(
                    f"{len(unannotated)} (scene_id, im_id) pairs of {targets_file} have no scene_gt.json entry in "
                    f"{split_dir} and are left out: {unannotated[:10]}{' ...' if len(unannotated) > 10 else ''}",
                    stacklevel=2,
                )
        self._skipper = BadFrameSkipper(len(self.images)) if skip_bad_frames else None
        self._coords_renderer = ObjectCoordinateRenderer(self.models.meshes())

    def _resolve(self, path: Union[str, Path]) -> Path:
        path = Path(path)
        return path if path.is_absolute() or path.exists() else self.root / path

    # --- index ------------------------------------------------------------------------------
    def _index(self, split_dir: Path, scenes: Optional[set], pairs: Optional[set]) -> List[_Image]:
        scene_dirs = sorted(
            (p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: (int(p.name), p.name)
        )
        for first, second in zip(scene_dirs, scene_dirs[1:]):
            if int(first.name) == int(second.name):
                raise ValueError(
                    f"malformed BOP split {split_dir}: the folders {first.name} and {second.name} are both scene "
                    f"{int(first.name)} (BOP names scene folders with 6 digits, e.g. {int(first.name):06d})"
                )
        if scenes is not None:
            missing = sorted(scenes - {int(p.name) for p in scene_dirs})
            if missing:
                raise FileNotFoundError(f"missing BOP scene folders {missing} in {split_dir}")
            scene_dirs = [p for p in scene_dirs if int(p.name) in scenes]
        images = []
        for scene_dir in scene_dirs:
            images += self._index_scene(scene_dir, pairs)
        return images

    def _index_scene(self, scene_dir: Path, pairs: Optional[set]) -> List[_Image]:
        scene_id = int(scene_dir.name)
        gt_path, camera_path, info_path = (scene_dir / f for f in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"))
        scene_gt = int_keyed(read_json(gt_path, "BOP scene_gt.json"), str(gt_path), "image id")
        scene_camera = int_keyed(read_json(camera_path, "BOP scene_camera.json"), str(camera_path), "image id")
        need_info = self.min_visib_fract > 0
        scene_info = {}
        if need_info or info_path.is_file():
            scene_info = int_keyed(read_json(info_path, "BOP scene_gt_info.json"), str(info_path), "image id")
        unannotated = sorted(set(scene_camera) - set(scene_gt))
        if pairs is not None:
            unannotated = [im_id for im_id in unannotated if (scene_id, im_id) in pairs]
        if unannotated:
            warnings.warn(
                f"{len(unannotated)} images of {camera_path} have no entry in {gt_path} and are left out: "
                f"{unannotated[:10]}{' ...' if len(unannotated) > 10 else ''}",
                stacklevel=4,
            )
        images = []
        for im_id in sorted(scene_gt):
            if pairs is not None and (scene_id, im_id) not in pairs:
                continue
            if im_id not in scene_camera:
                raise ValueError(f"malformed {camera_path}: no entry for image {im_id} that {gt_path} annotates")
            camera = scene_camera[im_id]
            where = f"{camera_path} image {im_id}"
            if not isinstance(camera, dict):
                raise ValueError(f"malformed {where}: expected an object with cam_K and depth_scale")
            K = _intrinsics(camera.get("cam_K"), where)
            depth_scale = float(_numbers(camera.get("depth_scale", 1.0), 1, where, "depth_scale")[0])
            if depth_scale <= 0:
                raise ValueError(f"malformed {where}: depth_scale must be positive (mm per depth unit), got {depth_scale}")
            infos = scene_info.get(im_id) if scene_info else None
            instances = self._parse_instances(scene_gt[im_id], infos, gt_path, info_path, im_id)
            images.append(_Image(scene_dir, scene_id, im_id, K, depth_scale, instances))
        return images

    def _parse_instances(self, entries: Any, infos: Any, gt_path: Path, info_path: Path, im_id: int) -> Tuple[_Instance, ...]:
        if not isinstance(entries, list):
            raise ValueError(f"malformed {gt_path} image {im_id}: expected a list of ground-truth instances")
        if infos is not None and (not isinstance(infos, list) or len(infos) != len(entries)):
            raise ValueError(
                f"malformed {info_path} image {im_id}: expected one entry per ground-truth instance ({len(entries)})"
            )
        if infos is None and self.min_visib_fract > 0:
            raise ValueError(f"malformed {info_path}: no entry for image {im_id}, needed for min_visib_fract")
        instances = []
        for gt_index, entry in enumerate(entries):
            where = f"{gt_path} image {im_id} instance {gt_index}"
            if not isinstance(entry, dict) or "obj_id" not in entry:
                raise ValueError(f"malformed {where}: expected an object with obj_id, cam_R_m2c, cam_t_m2c")
            obj_id = json_int(entry["obj_id"], where, "obj_id")
            if obj_id not in self.models:
                raise ValueError(
                    f"{where} has obj_id {obj_id}, which is missing from {self.models_info_path} "
                    f"(it has {sorted(self.models)})"
                )
            rotation = _rotation(entry.get("cam_R_m2c"), where)
            translation = _numbers(entry.get("cam_t_m2c"), 3, where, "cam_t_m2c") * _MM
            visib_fract = None
            if infos is not None:
                info = infos[gt_index] if isinstance(infos[gt_index], dict) else {}
                where_info = f"{info_path} image {im_id} instance {gt_index}"
                visib_fract = float(_numbers(info.get("visib_fract"), 1, where_info, "visib_fract")[0])
            instances.append(_Instance(gt_index, obj_id, rotation, translation, visib_fract))
        return tuple(instances)

    # --- dataset protocol -------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.images)

    @property
    def image_keys(self) -> List[Tuple[int, int]]:
        """``(scene_id, im_id)`` of each sample; ``target["image_id"]`` is the position in this list."""
        return [(image.scene_id, image.im_id) for image in self.images]

    @property
    def classes(self) -> DatasetClasses:
        """The labelled objects' ids, names, symmetric labels, points and diameters, by label."""
        return DatasetClasses.from_models(self.models, self.label_map)

    def _rgb_path(self, image: _Image) -> Path:
        for ext in _RGB_EXTENSIONS:
            path = image.scene_dir / "rgb" / f"{image.im_id:06d}{ext}"
            if path.is_file():
                return path
        stem = image.scene_dir / "rgb" / f"{image.im_id:06d}"
        raise FileNotFoundError(f"missing BOP colour image: {stem}.png (or {', '.join(_RGB_EXTENSIONS[1:])}) does not exist")

    def get_height_and_width(self, index: int) -> Tuple[int, int]:
        """``(height, width)`` of image ``index``, from its header (no decoding)."""
        return read_image_size(self._rgb_path(self.images[index]), "BOP colour image")

    def _kept(self, image: _Image) -> List[_Instance]:
        return [
            inst
            for inst in image.instances
            if inst.obj_id in self.label_map and (self.min_visib_fract <= 0 or (inst.visib_fract or 0.0) >= self.min_visib_fract)
        ]

    @property
    def skipped_frames(self) -> List[int]:
        """Indices of the frames skipped as bad so far (``skip_bad_frames=True``), in any process."""
        return self._skipper.skipped if self._skipper is not None else []

    def _describe(self, index: int) -> str:
        image = self.images[index]
        return f"{index} (scene {image.scene_id} image {image.im_id} of {self.root / self.split})"

    def __getitem__(self, index: int):
        if self._skipper is not None:
            return self._skipper.load(index, self._load, self._describe)
        return self._load(index)

    def _load(self, index: int):
        image = self.images[index]
        rgb = read_image(self._rgb_path(image), "BOP colour image", color=True)
        depth_path = image.scene_dir / "depth" / f"{image.im_id:06d}.png"
        depth = read_image(depth_path, "BOP depth image", depth=True).astype(np.float32)
        depth *= np.float32(image.depth_scale * _MM)
        if not (depth > 0).any():
            raise ValueError(
                f"BOP depth image {depth_path} (scene {image.scene_id} image {image.im_id}) has no depth: every "
                "pixel is 0 (expected depth in units of depth_scale mm, 0 only where unmeasured)"
            )
        if depth.shape != rgb.shape[:2]:
            raise ValueError(f"BOP depth image {depth_path} is {depth.shape} but the colour image is {rgb.shape[:2]}")
        instances = self._kept(image)
        masks = np.zeros((len(instances),) + depth.shape, dtype=bool)
        for n, inst in enumerate(instances):
            mask_path = image.scene_dir / self.mask_type / f"{image.im_id:06d}_{inst.gt_index:06d}.png"
            mask = read_image(mask_path, f"BOP {self.mask_type} image")
            if mask.shape != depth.shape:
                raise ValueError(f"BOP mask {mask_path} is {mask.shape} but the image is {depth.shape}")
            masks[n] = mask > 0
        rotations = np.stack([inst.rotation for inst in instances]) if instances else np.zeros((0, 3, 3))
        translations = np.stack([inst.translation for inst in instances]) if instances else np.zeros((0, 3))
        if self.check_units:
            diameters = [self.models[inst.obj_id].diameter for inst in instances]
            check_depth_units(depth, masks, translations, diameters, depth_path=depth_path)
        obj_coords = self._render_coords(image, instances, masks)

        return build_sample(
            rgb,
            depth,
            image.K,
            depth_fill=self.depth_fill,
            transforms=self.transforms,
            masks=masks,
            labels=[self.label_map[inst.obj_id] for inst in instances],
            rotations=rotations,
            translations=translations,
            obj_coords=obj_coords,
            image_id=index,
            min_visible_pixels=self.min_visible_pixels,
        )

    def _render_coords(self, image: _Image, instances: Sequence[_Instance], masks: np.ndarray) -> np.ndarray:
        # every annotated instance with a mesh is rendered, so that non-target objects occlude
        rendered = [inst for inst in image.instances if inst.obj_id in self._coords_renderer.meshes]
        height, width = masks.shape[-2:]
        if not instances or not rendered:
            return np.zeros((height, width, 3), dtype=np.float32)
        position = {inst.gt_index: n for n, inst in enumerate(instances)}
        render_masks = np.zeros((len(rendered), height, width), dtype=bool)
        for n, inst in enumerate(rendered):
            if inst.gt_index in position:
                render_masks[n] = masks[position[inst.gt_index]]
        return self._coords_renderer(
            [inst.obj_id for inst in rendered],
            np.stack([inst.rotation for inst in rendered]),
            np.stack([inst.translation for inst in rendered]),
            image.K,
            render_masks,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(root={str(self.root)!r}, split={self.split!r}, "
            f"{len(self)} images, {len(self.label_map)} objects)"
        )
