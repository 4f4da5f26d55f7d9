"""Real RGB-D frames for ``uni6d demo --real-frames``: a YCB-Video or BOP root, checked and
written as a BOP test split at the demo's image size.

:func:`open_real_frames` checks a root (naming what is missing and what was expected) and
picks its frames; :meth:`RealFrames.objects` loads the meshes of the objects the frames show,
with their own textures; :func:`write_real_split` writes the frames into the demo's dataset
folder, so that the demo scores, draws and reports them as any BOP test split.

Layouts read:

- YCB-Video: ``data/<video>/<frame>-{color,depth,label}.png`` and ``-meta.mat``,
  ``image_sets/<set>.txt``, ``classes.txt`` (or ``image_sets/classes.txt``) and
  ``models/<class name>/`` with a mesh (``textured.obj``, ...) and ``points.xyz``; video
  ``0048`` becomes scene 48, frame ``000001`` image 1.
- BOP: a split of scene folders (``scene_gt.json``, ``scene_camera.json``, ``rgb/``,
  ``depth/``, ``mask_visib/``) and ``models/`` with ``models_info.json``; scene and image
  ids are kept.

Convention: metres; ``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with integer
pixel centres, so resampling by ``s`` maps ``u`` to ``(u + 0.5) s - 0.5``
(:meth:`~uni6d_tv.synth.camera.TargetCamera.resized`).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..datasets.files import read_image
from ..renderer import RaycastRenderer
from ..synth.bop_writer import make_scene_folders, write_annotated_image, write_scene_json
from ..synth.camera import TargetCamera, read_camera
from ..synth.objects import MESH_SUFFIXES, SynthObject, load_models_dir

__all__ = ["REAL_SPLIT", "RealFrames", "check_aspect", "open_real_frames", "write_real_split"]

#: The split of the demo's dataset the real frames are written to.
REAL_SPLIT = "test_real"

# the demo's images are a few hundred pixels wide and an object covers at most about half of
# one: textures at 512 texels a side still oversample it, and decode faster than larger ones
_TEXTURE_SIZE = 512

_YCBV_FILES = ("-color.png", "-depth.png", "-label.png", "-meta.mat")


@dataclass(frozen=True)
class RealFrames:
    """A checked real dataset root and the frames the demo evaluates on.

    Attributes:
        root (Path): the dataset root.
        layout (str): ``"ycbv"`` or ``"bop"``.
        image_set (str): the YCB-Video image set or BOP split the frames come from.
        frames (tuple): ``(scene_id, im_id, source)`` per frame, in order: ``source`` is the
            YCB-Video frame prefix (``data/0048/000001``) or the BOP scene folder.
        names (dict[int, str]): object id -> name of every object the frames show.
        camera (TargetCamera): the first frame's intrinsics and image size.
        class_names (tuple[str, ...]): YCB-Video's classes in id order (empty for BOP).
    """

    root: Path
    layout: str
    image_set: str
    frames: Tuple[Tuple[int, int, Path], ...]
    names: Dict[int, str]
    camera: TargetCamera
    class_names: Tuple[str, ...] = ()

    @property
    def models_dir(self) -> Path:
        return self.root / "models"

    def describe(self) -> str:
        """``"12 frames of 0048, 0049 of <root> (YCB-Video keyframe)"``."""
        kind = "YCB-Video image set" if self.layout == "ycbv" else "BOP split"
        scenes = sorted({scene for scene, _, _ in self.frames})
        return f"{len(self.frames)} real frames of {len(scenes)} scenes of {self.root} ({kind} {self.image_set})"

    def objects(self, *, texture: str = "gradient", own_appearance: bool = True) -> List[SynthObject]:
        """The meshes of the objects the frames show, with their own texture or vertex colours,
        under their dataset ids (YCB-Video class ids, BOP object ids).

        Args:
            texture (str): what meshes without their own appearance are painted with
                (:data:`~uni6d_tv.synth.objects.TEXTURES`).
            own_appearance (bool): False paints every mesh with ``texture``.
        """
        return load_models_dir(
            self.models_dir, texture_size=_TEXTURE_SIZE, obj_ids=sorted(self.names), texture=texture,
            class_names=self.class_names or None, own_appearance=own_appearance,
        )  # fmt: skip


def _spread(items: Sequence, count: int) -> list:
    """At most ``count`` of ``items``, evenly spread over them, first and last included."""
    if len(items) <= count:
        return list(items)
    return [items[int(i)] for i in np.unique(np.round(np.linspace(0, len(items) - 1, count)))]


def _is_bop_split(folder: Path) -> bool:
    return folder.is_dir() and any((s / "scene_gt.json").is_file() for s in folder.iterdir() if s.is_dir())


def open_real_frames(root: str | Path, *, image_set: Optional[str] = None, max_frames: int) -> RealFrames:
    """Check a YCB-Video or BOP root and pick at most ``max_frames`` frames of one image set.

    Args:
        root (str or Path): the dataset root (see the module docstring for the layouts).
        image_set (str, optional): the YCB-Video image set or BOP split; default ``test``,
            ``keyframe`` or ``val`` where the root has one, else its only one.
        max_frames (int): frames kept, evenly spread over the image set.

    Raises:
        FileNotFoundError: the root, or a folder or file it needs (``data/``, ``classes.txt``,
            the image set, a frame's files, the model of an object the frames show), is
            missing: named, with what was expected.
        ValueError: an empty image set, a malformed file or line, or YCB-Video's synthetic set.
    """
    from ..cli.common import choose_split

    root = Path(root).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"real frames folder {root} does not exist (expected a YCB-Video or BOP dataset root)")
    if (root / "data").is_dir() or (root / "image_sets").is_dir():
        layout = "ycbv"
    elif any(_is_bop_split(child) for child in root.iterdir()):
        layout = "bop"
    else:
        raise FileNotFoundError(
            f"{root} is neither a YCB-Video root (data/<video>/<frame>-color.png, image_sets/, classes.txt, models/) "
            "nor a BOP dataset (a split of scene folders with scene_gt.json and scene_camera.json, and models/)"
        )
    if layout == "ycbv" and not (root / "data").is_dir():
        raise FileNotFoundError(f"YCB-Video root {root} has no data/ folder (expected data/<video>/<frame>-color.png ...)")
    if not (root / "models").is_dir():
        expected = "models/<class name>/textured.obj and points.xyz" if layout == "ycbv" else "models/models_info.json"
        raise FileNotFoundError(f"{root} has no models/ folder (expected {expected})")
    if image_set is None:
        image_set = choose_split(str(root), layout, command="demo", option="--real-set")
    if layout == "ycbv":
        return _open_ycbv(root, image_set, max_frames)
    return _open_bop(root, image_set, max_frames)


def _open_ycbv(root: Path, image_set: str, max_frames: int) -> RealFrames:
    from ..datasets.ycbv import _SYNTHETIC_SETS, _read_classes, _read_meta, list_ycbv_frames

    classes_file = next((p for p in (root / "classes.txt", root / "image_sets" / "classes.txt") if p.is_file()), None)
    if classes_file is None:
        raise FileNotFoundError(f"YCB-Video root {root} has no classes.txt (expected the class names, one a line, "
                                "in classes.txt or image_sets/classes.txt)")  # fmt: skip
    class_names = _read_classes(classes_file)
    if image_set in _SYNTHETIC_SETS:
        raise ValueError(f"--real-set {image_set} is YCB-Video's synthetic frames (data_syn/): name a set of real "
                         "frames, such as keyframe")  # fmt: skip
    prefixes = _spread(list_ycbv_frames(root, image_set), max_frames)
    for prefix in prefixes:  # the scene and image ids come from the names
        if not (prefix.parent.name.isdigit() and prefix.name.isdigit()):
            raise ValueError(f"YCB-Video image set {image_set!r} lists {prefix.relative_to(root / 'data')}: expected "
                             "<video>/<frame> numbers such as 0048/000001")  # fmt: skip
    names: Dict[int, str] = {}
    for prefix in prefixes:
        for suffix in _YCBV_FILES:
            if not prefix.with_name(prefix.name + suffix).is_file():
                raise FileNotFoundError(f"YCB-Video frame {prefix} of image set {image_set!r} has no {prefix.name}{suffix}")
        for class_id in _read_meta(prefix.with_name(prefix.name + "-meta.mat"))["cls_indexes"]:
            if not 1 <= class_id <= len(class_names):
                raise ValueError(f"{prefix}-meta.mat has class id {class_id}, outside 1..{len(class_names)} of {classes_file}")
            names[int(class_id)] = class_names[class_id - 1]
    for name in sorted(names.values()):
        folder = root / "models" / name
        meshes = [p for p in folder.glob("*") if p.suffix.lower() in MESH_SUFFIXES] if folder.is_dir() else []
        if not meshes or not (folder / "points.xyz").is_file():
            raise FileNotFoundError(f"the real frames show {name} but {folder} lacks a mesh or points.xyz (expected "
                                    f"{folder}/textured.obj, or another {'/'.join(MESH_SUFFIXES)} mesh, and points.xyz)")  # fmt: skip
    frames = tuple((int(p.parent.name), int(p.name), p) for p in prefixes)
    camera = read_camera(prefixes[0].with_name(prefixes[0].name + "-meta.mat"))
    return RealFrames(root, "ycbv", image_set, frames, dict(sorted(names.items())), camera, class_names)


def _open_bop(root: Path, split: str, max_frames: int) -> RealFrames:
    from ..datasets import BOPDataset

    if not (root / "models" / "models_info.json").is_file():
        raise FileNotFoundError(f"BOP root {root} has no models/models_info.json (expected the models' diameters and symmetries)")
    dataset = BOPDataset(root, split, check_units=False, num_points=16)
    images = _spread(dataset.images, max_frames)
    names = {inst.obj_id: dataset.models[inst.obj_id].name for image in images for inst in image.instances}
    frames = tuple((image.scene_id, image.im_id, image.scene_dir) for image in images)
    camera = read_camera(images[0].scene_dir / "scene_camera.json", image_id=images[0].im_id)
    return RealFrames(root, "bop", split, frames, dict(sorted(names.items())), camera)


@dataclass
class _Frame:
    rgb: np.ndarray  # [H, W, 3] uint8
    depth: np.ndarray  # [H, W] metres
    K: np.ndarray  # [3, 3]
    obj_ids: List[int]
    rotations: np.ndarray  # [N, 3, 3]
    translations: np.ndarray  # [N, 3] metres
    visible: np.ndarray  # [N, H, W] bool


def _read_ycbv_frame(prefix: Path) -> _Frame:
    from ..datasets.ycbv import _read_meta

    meta = _read_meta(prefix.with_name(prefix.name + "-meta.mat"))
    label = read_image(prefix.with_name(prefix.name + "-label.png"), "YCB-Video label image")
    depth = read_image(prefix.with_name(prefix.name + "-depth.png"), "YCB-Video depth image")
    ids = meta["cls_indexes"]
    return _Frame(
        rgb=read_image(prefix.with_name(prefix.name + "-color.png"), "YCB-Video colour image", color=True),
        depth=depth.astype(np.float32) / np.float32(meta["factor_depth"]),
        K=meta["K"],
        obj_ids=[int(i) for i in ids],
        rotations=meta["poses"][:, :3, :].transpose(2, 0, 1),
        translations=meta["poses"][:, 3, :].T,
        visible=label[None] == ids[:, None, None],
    )


def _read_bop_frame(dataset, scene_dir: Path, im_id: int) -> _Frame:
    image = next(i for i in dataset.images if i.scene_dir == scene_dir and i.im_id == im_id)
    rgb = read_image(dataset._rgb_path(image), "BOP colour image", color=True)
    depth_path = scene_dir / "depth" / f"{im_id:06d}.png"
    depth = read_image(depth_path, "BOP depth image").astype(np.float32) * np.float32(image.depth_scale * 0.001)
    visible = np.zeros((len(image.instances),) + depth.shape, dtype=bool)
    for n, inst in enumerate(image.instances):
        visible[n] = read_image(scene_dir / "mask_visib" / f"{im_id:06d}_{inst.gt_index:06d}.png", "BOP mask_visib image") > 0
    return _Frame(
        rgb=rgb,
        depth=depth,
        K=image.K,
        obj_ids=[inst.obj_id for inst in image.instances],
        rotations=np.array([inst.rotation for inst in image.instances]).reshape(-1, 3, 3),
        translations=np.array([inst.translation for inst in image.instances]).reshape(-1, 3),
        visible=visible,
    )


def _nearest(image: np.ndarray, size: Tuple[int, int]) -> np.ndarray:
    """``image`` (``[..., H, W]``) resampled to ``size = (width, height)`` at the nearest source
    pixel of each pixel centre (for depth and masks, which must not blend); halves round up."""
    height, width = image.shape[-2:]
    columns = np.clip(np.floor((np.arange(size[0]) + 0.5) * width / size[0]), 0, width - 1).astype(np.intp)
    rows = np.clip(np.floor((np.arange(size[1]) + 0.5) * height / size[1]), 0, height - 1).astype(np.intp)
    return image[..., rows[:, None], columns[None, :]]


def check_aspect(camera: TargetCamera, size: Tuple[int, int]) -> None:
    """Refuse a demo image size whose aspect ratio differs from the real frames' by over 1 %.

    Raises:
        ValueError: naming both sizes and a size that fits.
    """
    width, height = size
    if abs(width / height - camera.width / camera.height) > 0.01 * camera.width / camera.height:
        fitting = (width, round(width * camera.height / camera.width))
        raise ValueError(
            f"the demo's image size {width}x{height} does not have the real frames' aspect ratio "
            f"({camera.width}x{camera.height}): choose one that does, e.g. {fitting[0]}x{fitting[1]}"
        )


def write_real_split(
    real: RealFrames, dataset_dir: Path, size: Tuple[int, int], objects: Sequence[SynthObject]
) -> Path:
    """Write the real frames into ``<dataset_dir>/<REAL_SPLIT>`` at ``size`` pixels, as BOP test scenes.

    Colour is area-averaged, depth and visible masks take the nearest source pixel, the
    intrinsics are resized with them; full silhouettes are rendered from ``objects`` at the
    ground-truth poses. Depth is written in the BOP writer's units (``depth_scale`` 0.1 mm).

    Args:
        real (RealFrames): the frames.
        dataset_dir (Path): the demo's dataset root (holding the ``models/`` of ``objects``).
        size (tuple[int, int]): ``(width, height)``, with the real frames' aspect ratio.
        objects (Sequence[SynthObject]): the objects of ``real.names``.

    Returns:
        Path: the split folder.
    """
    check_aspect(real.camera, size)
    renderer = RaycastRenderer({obj.obj_id: obj.mesh for obj in objects})
    bop = None
    if real.layout == "bop":
        from ..datasets import BOPDataset

        bop = BOPDataset(real.root, real.image_set, check_units=False, num_points=16)
    split_dir = Path(dataset_dir) / REAL_SPLIT
    entries: Dict[int, list] = defaultdict(list)
    for scene_id, im_id, source in real.frames:
        frame = _read_ycbv_frame(source) if bop is None else _read_bop_frame(bop, source, im_id)
        height, width = frame.depth.shape
        K = TargetCamera(tuple(np.asarray(frame.K, dtype=np.float64).ravel()), width, height).resized(*size).matrix
        silhouettes = renderer.render(frame.obj_ids, frame.rotations, frame.translations, K, *size).silhouettes
        scene_dir = split_dir / f"{scene_id:06d}"
        make_scene_folders(scene_dir)
        entries[scene_id].append(
            write_annotated_image(
                scene_dir, im_id, rgb=cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA),
                depth=_nearest(frame.depth, size), K=K, obj_ids=frame.obj_ids, rotations=frame.rotations,
                translations=frame.translations, silhouettes=silhouettes, visible=_nearest(frame.visible, size),
            )  # fmt: skip
        )
    for scene_id, scene_entries in entries.items():
        write_scene_json(split_dir / f"{scene_id:06d}", scene_entries)
    return split_dir
