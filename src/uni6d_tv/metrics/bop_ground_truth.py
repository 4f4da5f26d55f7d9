"""The ground truth of the BOP score: test images, their targets, and symmetries.

As the BOP toolkit's ``inout.py`` and ``misc.get_symmetry_transformations``: what
:class:`~uni6d_tv.metrics.BopScorer` scores against, read from a BOP split (:class:`BopImage`,
:func:`load_bop_images`, :func:`open_bop_split`), the test-target lists
(``test_targets_bop19.json``) read and written, and the symmetry transformations of an object
(:func:`symmetry_transforms`) from its ``models_info.json`` entry.

Convention: metres and radians (BOP files are millimetres, converted at load);
``x_cam = R x_obj + t``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch import Tensor

from .._temporary_files import write_text_atomically

__all__ = [
    "BOP_MAX_SYM_DISC_STEP",
    "BOP_VISIB_GT_MIN",
    "BOP_TARGETS_NAME",
    "symmetry_transforms",
    "BopImage",
    "read_bop_target_counts",
    "write_bop_target_counts",
    "load_bop_images",
    "open_bop_split",
]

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


# --- test images and their targets ---------------------------------------------------------------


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
    visible: the targets :class:`~uni6d_tv.metrics.BopScorer` takes from these images without a
    list, so scoring with the file gives the same AR and leaves out every image it does not
    name. Written atomically.

    Args:
        path (str or Path): the ``.json`` file to write.
        images (Sequence[BopImage]): the scored images, e.g. from :func:`load_bop_images`.
        visib_gt_min (float): the smallest ``visib_fract`` of a target instance.

    Returns:
        Path: ``path``.
    """
    entries = []
    for image in images:
        visible = image.obj_ids[image.visib_fract >= visib_gt_min].tolist()
        for obj_id in sorted(set(visible)):
            entries.append({"im_id": int(image.im_id), "inst_count": visible.count(obj_id), "obj_id": int(obj_id),
                            "scene_id": int(image.scene_id)})  # fmt: skip
    return write_text_atomically(path, json.dumps(entries, indent=1) + "\n", what="BOP test-target list")


def load_bop_images(dataset: Any, *, targets_file: Union[str, Path, None] = None) -> List[BopImage]:
    """The ground truth of a :class:`~uni6d_tv.datasets.BOPDataset`'s images, for the scorer.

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
    """The ground truth and the evaluation models of a BOP split, for the scorer.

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
