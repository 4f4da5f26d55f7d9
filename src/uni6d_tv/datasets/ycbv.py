"""YCB-Video in the dataset's own layout (Xiang et al., PoseCNN).

Layout read::

    <root>/data/<seq>/<frame>-color.png    RGB
    <root>/data/<seq>/<frame>-depth.png    uint16, metres = value / factor_depth
    <root>/data/<seq>/<frame>-label.png    uint8 class id per pixel, 0 = background
    <root>/data/<seq>/<frame>-meta.mat     poses (3, 4, N) object to camera, cls_indexes (N, 1)
                                           1-based, intrinsic_matrix, factor_depth, vertmap
    <root>/data_syn/<frame>-*.png|mat      the synthetic frames, same files
    <root>/image_sets/<name>.txt           frame lists such as train.txt, keyframe.txt
    <root>/image_sets/classes.txt          the 21 class names (class id = line number)
    <root>/models/<class name>/points.xyz  evaluation points (+ meshes)

A plain folder of such frames (``000001-color.png``, ...) loads with ``image_set=None``.

Convention: metres; ``x_cam = R @ x_obj + t``; see :mod:`uni6d_tv.datasets.targets` for the
sample.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import scipy.io
import torch.utils.data

from .bad_frames import BadFrameSkipper
from .classes import DatasetClasses
from .files import path_inside, read_image, read_image_size, require_file
from .object_coords import ObjectCoordinateRenderer
from .object_models import YCBV_CLASSES, YCBV_SYMMETRIC_IDS, ObjectModelSet, load_ycbv_models
from .targets import build_sample, check_depth_units

__all__ = ["YCBVideoDataset", "list_ycbv_frames"]

#: Size bound for the units check when no models are loaded: the largest YCB-Video object
#: (the pitcher base) is about 27 cm across.
_YCBV_MAX_DIAMETER = 0.3

_SYNTHETIC_SETS = ("syn", "data_syn")


def _read_meta(path: Path) -> Dict[str, np.ndarray]:
    path = require_file(path, "YCB-Video meta file")
    try:
        meta = scipy.io.loadmat(str(path))
    except Exception as exc:  # noqa: BLE001 - scipy raises several types for broken .mat files
        raise ValueError(f"unreadable YCB-Video meta file {path}: {exc}") from exc
    missing = [k for k in ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth") if k not in meta]
    if missing:
        raise ValueError(f"malformed YCB-Video meta file {path}: missing {missing}")
    cls_indexes = np.asarray(meta["cls_indexes"]).astype(np.int64).reshape(-1)
    poses = np.asarray(meta["poses"], dtype=np.float64)
    if poses.ndim == 2:
        poses = poses[..., None]
    if poses.shape != (3, 4, len(cls_indexes)):
        raise ValueError(
            f"malformed YCB-Video meta file {path}: poses must be (3, 4, N) for N={len(cls_indexes)} "
            f"cls_indexes, got {poses.shape}"
        )
    factor_depth = float(np.asarray(meta["factor_depth"]).reshape(-1)[0])
    if not factor_depth > 0:
        raise ValueError(f"malformed YCB-Video meta file {path}: factor_depth must be positive, got {factor_depth}")
    K = np.asarray(meta["intrinsic_matrix"], dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"malformed YCB-Video meta file {path}: intrinsic_matrix must be 3x3, got {K.shape}")
    out = {"cls_indexes": cls_indexes, "poses": poses, "factor_depth": factor_depth, "K": K}
    if "vertmap" in meta:
        out["vertmap"] = np.asarray(meta["vertmap"], dtype=np.float32)
    return out


def _read_classes(path: Path) -> Tuple[str, ...]:
    lines = require_file(path, "YCB-Video classes.txt").read_text().splitlines()
    names = []
    for number, line in enumerate(lines, start=1):
        name = line.strip()
        if name:
            if len(Path(path_inside(name, f"{path} line {number}", "class name")).parts) != 1:
                raise ValueError(f"malformed {path} line {number}: class name {name!r} must not contain '/'")
            names.append(name)
    if not names:
        raise ValueError(f"malformed YCB-Video classes file {path}: no class names")
    return tuple(names)


def list_ycbv_frames(root: Path, image_set: Optional[str]) -> List[Path]:
    """The frame prefixes (``<root>/data/0048/000001``: the files are ``<prefix>-color.png``, ...)
    of a YCB-Video image set, as :class:`YCBVideoDataset` reads them (see its ``image_set``).

    Raises:
        FileNotFoundError: a missing image-set file or frame folder, or a folder without frames.
        ValueError: an empty image set, or a line that leads outside the dataset folder.
    """
    root = Path(root)
    if image_set is None or image_set in _SYNTHETIC_SETS:
        folder = root if image_set is None else root / "data_syn"
        if not folder.is_dir():
            raise FileNotFoundError(f"missing YCB-Video frame folder: {folder} does not exist")
        frames = sorted(folder.glob("*-color.png"))
        if not frames:
            raise FileNotFoundError(f"no YCB-Video frames (*-color.png) in {folder}")
        return [f.with_name(f.name[: -len("-color.png")]) for f in frames]
    listing = require_file(root / "image_sets" / f"{image_set}.txt", f"YCB-Video image set {image_set!r}")
    entries = [
        path_inside(line.strip(), f"{listing} line {number}", "frame")
        for number, line in enumerate(listing.read_text().splitlines(), start=1)
        if line.strip()
    ]
    if not entries:
        raise ValueError(f"YCB-Video image set {listing} lists no frames (expected lines such as 0048/000001)")
    return [root / "data" / entry for entry in entries]


class YCBVideoDataset(torch.utils.data.Dataset):
    """YCB-Video frames as ``(frame, target)`` samples for ``uni6d_tv`` models.

    Labels are YCB-Video class ids (1..21 in ``classes.txt`` order). Masks are ``label.png ==
    class id``; object coordinates come from the frame's ``vertmap`` restricted to those masks,
    or, for frames without one, from rendering the models at the ground-truth poses.

    Args:
        root (str or Path): the ``YCB_Video_Dataset`` folder; with ``image_set=None``, a folder
            that holds ``*-color.png`` frames directly.
        image_set (str, optional): a list in ``<root>/image_sets`` (``"train"``, ``"keyframe"``,
            ``"val"``, ...), ``"syn"`` for every frame of ``<root>/data_syn``, or ``None`` for
            every frame in ``root`` itself.
        models (ObjectModelSet or path, optional): the object models (their diameters feed the
            units check, their meshes the rendering of missing vertmaps); a models folder is
            loaded with :func:`load_ycbv_models`. Default: ``<root>/models`` when it exists.
        class_names (Sequence[str], optional): class names in id order; default
            ``<root>/image_sets/classes.txt``, ``<root>/classes.txt`` or the 21 YCB-Video names.
        symmetric_ids (Sequence[int]): class ids evaluated with ADD-S when ``models`` is loaded
            from a folder; YCB-Video's (PoseCNN) set by default.
        transforms (callable, optional): ``transforms(frame, target) -> (frame, target)``.
        depth_fill (callable, optional): applied to the metric ``[H, W]`` depth before encoding,
            e.g. :class:`~uni6d_tv.datasets.DepthHoleFilling`; off by default.
        min_visible_pixels (int): instances with fewer label pixels are dropped.
        check_units (bool): compare the depth with the poses (see
            :func:`~uni6d_tv.datasets.targets.check_depth_units`).
        skip_bad_frames (bool): return ``None`` for a frame that cannot be loaded, with a
            warning naming it, instead of raising (see :class:`~uni6d_tv.datasets.BOPDataset`);
            :attr:`skipped_frames` lists them. Off by default.

    Raises:
        ValueError: an image-set line or a class name that leads outside the dataset folder
            (absolute, or with ``..``), naming the file and the line.
    """

    def __init__(
        self,
        root: Union[str, Path],
        image_set: Optional[str] = "train",
        *,
        models: Union[ObjectModelSet, str, Path, None] = None,
        class_names: Optional[Sequence[str]] = None,
        symmetric_ids: Sequence[int] = YCBV_SYMMETRIC_IDS,
        transforms: Optional[Callable[[Any, Dict[str, Any]], Tuple[Any, Dict[str, Any]]]] = None,
        depth_fill: Optional[Callable[[np.ndarray], np.ndarray]] = None,
        min_visible_pixels: int = 1,
        check_units: bool = True,
        skip_bad_frames: bool = False,
    ):
        self.root = Path(root)
        self.image_set = image_set
        self.transforms = transforms
        self.depth_fill = depth_fill
        self.min_visible_pixels = int(min_visible_pixels)
        self.check_units = check_units
        #: class names in id order (class id = position + 1)
        self.class_names: Tuple[str, ...] = tuple(class_names) if class_names is not None else self._find_classes()
        self.frames = self._list_frames()
        self._skipper = BadFrameSkipper(len(self.frames)) if skip_bad_frames else None
        if isinstance(models, (str, Path)):
            models = load_ycbv_models(Path(models), classes=self.class_names, symmetric_ids=symmetric_ids)
        elif models is None and (self.root / "models").is_dir():
            models = load_ycbv_models(self.root / "models", classes=self.class_names, symmetric_ids=symmetric_ids)
        self.models: Optional[ObjectModelSet] = models
        meshes = models.meshes() if models is not None else {}
        self._coords_renderer = ObjectCoordinateRenderer(meshes) if meshes else None

    # --- frame lists ------------------------------------------------------------------------
    def _find_classes(self) -> Tuple[str, ...]:
        for path in (self.root / "image_sets" / "classes.txt", self.root / "classes.txt"):
            if path.is_file():
                return _read_classes(path)
        return YCBV_CLASSES

    def _list_frames(self) -> List[Path]:
        return list_ycbv_frames(self.root, self.image_set)

    def __len__(self) -> int:
        return len(self.frames)

    def _file(self, index: int, suffix: str) -> Path:
        prefix = self.frames[index]
        return prefix.with_name(prefix.name + suffix)

    def get_height_and_width(self, index: int) -> Tuple[int, int]:
        """``(height, width)`` of frame ``index``, from the colour image's header."""
        return read_image_size(self._file(index, "-color.png"), "YCB-Video colour image")

    @property
    def label_map(self) -> Dict[int, int]:
        """Class id -> label: the identity over ``class_names`` (labels are YCB-Video class ids)."""
        return {i: i for i in range(1, len(self.class_names) + 1)}

    @property
    def classes(self) -> DatasetClasses:
        """The classes' ids, names, symmetric labels, points and diameters, by label.

        Raises:
            ValueError: the dataset has no object models (pass ``models=``).
        """
        if self.models is None:
            raise ValueError(
                f"{self!r} has no object models: pose training and evaluation need each object's points; "
                "pass models=<YCB-Video models folder>"
            )
        return DatasetClasses.from_models(self.models, self.label_map)

    # --- samples ----------------------------------------------------------------------------
    @property
    def skipped_frames(self) -> List[int]:
        """Indices of the frames skipped as bad so far (``skip_bad_frames=True``), in any process."""
        return self._skipper.skipped if self._skipper is not None else []

    def __getitem__(self, index: int):
        if self._skipper is not None:
            return self._skipper.load(index, self._load, lambda i: f"{i} ({self.frames[i]})")
        return self._load(index)

    def _load(self, index: int):
        meta_path = self._file(index, "-meta.mat")
        depth_path = self._file(index, "-depth.png")
        meta = _read_meta(meta_path)
        rgb = read_image(self._file(index, "-color.png"), "YCB-Video colour image", color=True)
        raw_depth = read_image(depth_path, "YCB-Video depth image", depth=True)
        label = read_image(self._file(index, "-label.png"), "YCB-Video label image")
        if raw_depth.shape != rgb.shape[:2] or label.shape != rgb.shape[:2]:
            raise ValueError(
                f"YCB-Video frame {self.frames[index]}: colour {rgb.shape[:2]}, depth {raw_depth.shape} and label "
                f"{label.shape} images must have the same size"
            )
        depth = raw_depth.astype(np.float32) / meta["factor_depth"]

        cls_indexes = meta["cls_indexes"]
        unknown = [int(c) for c in cls_indexes if not 1 <= c <= len(self.class_names)]
        if unknown:
            raise ValueError(f"YCB-Video meta file {meta_path} has class ids {unknown} outside 1..{len(self.class_names)}")
        rotations = meta["poses"][:, :3, :].transpose(2, 0, 1)
        translations = meta["poses"][:, 3, :].T
        masks = label[None] == cls_indexes[:, None, None]
        if self.check_units:
            diameters = [self.models[c].diameter if self.models is not None else _YCBV_MAX_DIAMETER for c in cls_indexes]
            check_depth_units(depth, masks, translations, diameters, depth_path=depth_path)

        if "vertmap" in meta:
            vertmap = meta["vertmap"]
            if vertmap.shape != label.shape + (3,):
                raise ValueError(f"YCB-Video meta file {meta_path}: vertmap must be {label.shape + (3,)}, got {vertmap.shape}")
            obj_coords = vertmap
        elif self._coords_renderer is not None:
            obj_coords = self._coords_renderer(cls_indexes, rotations, translations, meta["K"], masks)
        else:
            raise ValueError(
                f"YCB-Video meta file {meta_path} has no vertmap: object coordinates must be rendered, "
                "which needs models with meshes (pass models=<YCB-Video models folder>)"
            )

        return build_sample(
            rgb,
            depth,
            meta["K"],
            depth_fill=self.depth_fill,
            transforms=self.transforms,
            masks=masks,
            labels=cls_indexes,
            rotations=rotations,
            translations=translations,
            obj_coords=obj_coords,
            image_id=index,
            min_visible_pixels=self.min_visible_pixels,
        )

    def __repr__(self) -> str:
        source = "frames folder" if self.image_set is None else f"image_set={self.image_set!r}"
        return f"{type(self).__name__}(root={str(self.root)!r}, {source}, {len(self)} frames)"
