"""A target camera for synthetic images: intrinsics and resolution read from a real dataset's files.

:func:`read_camera` reads a BOP ``scene_camera.json`` or a YCB-Video ``-meta.mat``; the
resolution comes from the image beside it (BOP ``rgb/`` or ``gray/``, YCB-Video ``-color.png``)
or a BOP ``camera*.json``. :meth:`TargetCamera.resized` scales it to another image size.

Convention: ``K`` is the OpenCV intrinsics matrix, pixel ``(u, v) = (column, row)`` with
integer pixel centres, so resizing by ``s`` maps ``u`` to ``(u + 0.5) s - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

import numpy as np

from ..datasets.files import int_keyed, read_image_size, read_json, require_file

__all__ = ["TargetCamera", "read_camera"]


@dataclass(frozen=True)
class TargetCamera:
    """A pinhole camera: intrinsics and image size.

    Attributes:
        K (tuple): the ``[3, 3]`` intrinsics, row-major, 9 floats.
        width (int): image width in pixels.
        height (int): image height in pixels.
    """

    K: Tuple[float, ...]
    width: int
    height: int

    @property
    def matrix(self) -> np.ndarray:
        """``[3, 3]`` float64 intrinsics."""
        return np.asarray(self.K, dtype=np.float64).reshape(3, 3)

    def resized(self, width: int, height: int) -> "TargetCamera":
        """The same camera with its images resampled to ``width x height`` pixels."""
        if width <= 0 or height <= 0:
            raise ValueError(f"width and height must be positive, got {width}x{height}")
        sx, sy = width / self.width, height / self.height
        K = self.matrix.copy()
        K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
        return TargetCamera(tuple(float(x) for x in K.ravel()), int(width), int(height))


def _checked_K(K, where: str) -> Tuple[float, ...]:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0 or K[2].tolist() != [0, 0, 1]:
        raise ValueError(f"{where}: expected a 3x3 intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with "
                         f"positive focal lengths, got {K.tolist()}")  # fmt: skip
    return tuple(float(x) for x in K.ravel())


def _bop_size(scene_dir: Path, im_id: int) -> Optional[Tuple[int, int]]:
    """``(width, height)`` from the image of ``im_id`` in a BOP scene, else a ``camera*.json`` above it."""
    for folder in ("rgb", "gray"):
        for suffix in (".png", ".jpg", ".tif"):
            image = scene_dir / folder / f"{im_id:06d}{suffix}"
            if image.is_file():
                height, width = read_image_size(image, "BOP image")
                return width, height
    for parent in (scene_dir.parent, scene_dir.parent.parent):
        for camera_file in sorted(parent.glob("camera*.json")):
            info = read_json(camera_file, "BOP camera file")
            if isinstance(info, dict) and "width" in info and "height" in info:
                return int(info["width"]), int(info["height"])
    return None


def read_camera(path: str | Path, *, image_id: Optional[int] = None) -> TargetCamera:
    """Read a real camera's intrinsics and resolution.

    Args:
        path (str or Path): a BOP ``scene_camera.json`` or a YCB-Video ``<frame>-meta.mat``.
        image_id (int, optional): for ``scene_camera.json``, the image whose ``cam_K`` is
            read; default the first.

    Returns:
        TargetCamera: ``K`` and the image size.

    Raises:
        FileNotFoundError: the file is missing.
        ValueError: an unknown file type, a malformed file or intrinsics, or no image (nor BOP
            ``camera*.json``) beside it to tell the resolution, naming the file.
    """
    path = require_file(Path(path), "camera file")
    if path.name.endswith("-meta.mat"):
        from ..datasets.ycbv import _read_meta

        K = _checked_K(_read_meta(path)["K"], str(path))
        color = path.with_name(path.name[: -len("-meta.mat")] + "-color.png")
        if not color.is_file():
            raise ValueError(f"{path}: no {color.name} beside it to tell the image size")
        height, width = read_image_size(color, "YCB-Video colour image")
        return TargetCamera(K, width, height)
    if path.suffix == ".json":
        entries = int_keyed(read_json(path, "BOP scene_camera.json"), str(path), "image id")
        if not entries:
            raise ValueError(f"{path}: no images in it (expected {{image id: {{'cam_K': [...], ...}}}})")
        im_id = min(entries) if image_id is None else int(image_id)
        if im_id not in entries:
            raise ValueError(f"{path}: no image {im_id} (it has {sorted(entries)[:10]} ...)")
        entry = entries[im_id]
        if not isinstance(entry, dict) or "cam_K" not in entry:
            raise ValueError(f"{path} image {im_id}: expected an object with 'cam_K' (9 numbers, row-major)")
        try:
            numbers = np.asarray(entry["cam_K"], dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{path} image {im_id}: 'cam_K' must be 9 numbers, row-major: {exc}") from exc
        K = _checked_K(numbers, f"{path} image {im_id}")
        size = _bop_size(path.parent, im_id)
        if size is None:
            raise ValueError(f"{path}: no rgb/ or gray/ image {im_id:06d} beside it, nor a camera*.json with "
                             "width and height above it, to tell the image size")  # fmt: skip
        return TargetCamera(K, *size)
    raise ValueError(f"camera file {path}: expected a BOP scene_camera.json or a YCB-Video <frame>-meta.mat")
