"""Reading dataset files with errors that name the file.

Every reader raises ``FileNotFoundError`` for a missing file and ``ValueError`` for an
unreadable or malformed one, with the path in the message, so a broken dataset says where
it is broken.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Tuple

import cv2
import numpy as np

__all__ = ["read_json", "int_keyed", "json_int", "read_image", "read_image_size", "require_file", "path_inside"]


def require_file(path: Path, what: str) -> Path:
    """Return ``path`` if it is a file, else raise ``FileNotFoundError`` naming ``what`` it is."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"missing {what}: {path} does not exist")
    return path


def path_inside(entry: str, where: str, what: str) -> str:
    """``entry``, a path read from a file, if it stays below the folder it is relative to.

    Args:
        entry (str): the path as written (an image-set line, a class name, an OBJ ``mtllib``).
        where (str): the file (and line) it comes from, for the error.
        what (str): what the path names ("frame", "material library", ...).

    Raises:
        ValueError: ``entry`` is absolute or has a ``..`` part, so it could lead outside the
            dataset folder; the message names ``where``.
    """
    if Path(entry).is_absolute() or ".." in Path(entry).parts:
        raise ValueError(
            f"malformed {where}: {what} {entry!r} leads outside the dataset folder (expected a relative path "
            "without '..')"
        )
    return entry


def read_json(path: Path, what: str = "JSON file") -> Any:
    """Parse a JSON file.

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: if it is not valid JSON (the message gives the line and column).
    """
    path = require_file(path, what)
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise ValueError(f"malformed {what} {path}: {exc}") from exc


def int_keyed(data: Any, where: str, key: str) -> Dict[int, Any]:
    """A JSON object keyed by integers (BOP's obj_ids, image ids), with int keys.

    Raises:
        ValueError: naming ``where``, when ``data`` is not an object or a key is not an integer ``key``.
    """
    if not isinstance(data, dict):
        raise ValueError(f"malformed {where}: expected an object keyed by {key}")
    keyed: Dict[int, Any] = {}
    spelled: Dict[int, str] = {}
    for k, v in data.items():
        try:
            number = int(k)
        except ValueError as exc:
            raise ValueError(f"malformed {where}: keys must be integer {key}s ({exc})") from exc
        if number in keyed:
            raise ValueError(f"malformed {where}: the keys {spelled[number]!r} and {k!r} are both {key} {number}")
        keyed[number], spelled[number] = v, k
    return keyed


def json_int(value: Any, where: str, what: str) -> int:
    """``value``, a number read from JSON, as an int: an integer, or a float with no fraction.

    Raises:
        ValueError: naming ``where`` and ``what``, for a bool (JSON ``true`` is not 1), a
            fractional or non-finite number, a string or anything else.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise ValueError(f"malformed {where}: {what} must be an integer, got {value!r}")
    return int(value)


def read_image(path: Path, what: str, *, color: bool = False) -> np.ndarray:
    """Read an image file unchanged (uint8/uint16 as stored).

    Args:
        path (Path): the file.
        what (str): what the file is, for error messages ("depth image", ...).
        color (bool): return ``[H, W, 3]`` RGB (OpenCV reads BGR) instead of the stored channels.

    Returns:
        ndarray: ``[H, W]`` or ``[H, W, 3]`` (RGB when ``color``).
    """
    path = require_file(path, what)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR if color else cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"unreadable {what} {path}: OpenCV could not decode it")
    if color:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image


def read_image_size(path: Path, what: str) -> Tuple[int, int]:
    """``(height, width)`` of an image from its header, without decoding the pixels.

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: if it is not an image, or its header claims more pixels than PIL's
            decompression-bomb limit (``PIL.Image.MAX_IMAGE_PIXELS``), naming the file.
    """
    from PIL import Image

    path = require_file(path, what)
    try:
        with Image.open(path) as image:
            width, height = image.size
    except Image.DecompressionBombError as exc:  # a header claiming an enormous image
        raise ValueError(f"refused {what} {path}: {exc}") from exc
    except OSError as exc:
        raise ValueError(f"unreadable {what} {path}: {exc}") from exc
    return int(height), int(width)
