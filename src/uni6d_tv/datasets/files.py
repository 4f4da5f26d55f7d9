"""Reading dataset files with errors that name the file.

Every reader raises ``FileNotFoundError`` for a missing file and ``ValueError`` for an
unreadable or malformed one, with the path in the message, so a broken dataset says where
it is broken.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import cv2
import numpy as np

__all__ = [
    "MAX_IMAGE_PIXELS",
    "read_json",
    "int_keyed",
    "json_int",
    "read_image",
    "read_image_size",
    "require_file",
    "describe_missing",
    "path_inside",
]


def require_file(path: Path, what: str) -> Path:
    """Return ``path`` if it is a regular file, else raise ``FileNotFoundError`` naming ``what``
    it is and what ``path`` is instead (:func:`describe_missing`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(describe_missing(path, what))
    return path


def describe_missing(path: Path, what: str) -> str:
    """Why ``path`` is not the ``what`` file it should be: missing, a folder, or not a regular
    file (a device such as ``/dev/null``, a pipe, a socket)."""
    path = Path(path)
    if path.is_dir():
        return f"{what} {path} is a folder, not a file"
    if path.exists():
        return f"{what} {path} is not a regular file (a device, pipe or socket)"
    return f"missing {what}: {path} does not exist"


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
        ValueError: if it is not valid JSON (the message gives the line and column), holds
            ``NaN`` or ``Infinity`` (which JSON has no numbers for), is nested too deeply to
            parse, or is not UTF-8 text.
    """
    path = require_file(path, what)

    def refuse(constant: str):
        raise ValueError(f"malformed {what} {path}: {constant} is not a JSON number (expected a finite number)")

    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f, parse_constant=refuse)
    except json.JSONDecodeError as exc:
        raise ValueError(f"malformed {what} {path}: {exc}") from exc
    except RecursionError:
        raise ValueError(f"malformed {what} {path}: nested too deeply to parse") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"malformed {what} {path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from None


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


#: Most pixels (width x height) an image may have: the readers check the file's header and
#: refuse a larger image before decoding it (a small compressed file can claim billions of
#: pixels). Forty megapixels is several times the frame of any depth camera.
MAX_IMAGE_PIXELS = 40_000_000


def read_image(path: Path, what: str, *, color: bool = False, depth: bool = False) -> np.ndarray:
    """Read an image file unchanged (uint8/uint16 as stored), after checking its header's size.

    Args:
        path (Path): the file.
        what (str): what the file is, for error messages ("depth image", ...).
        color (bool): return ``[H, W, 3]`` RGB (OpenCV reads BGR) instead of the stored
            channels; the file must hold 8-bit pixels (grey or colour).
        depth (bool): the file is a depth image: one channel of 16-bit (or wider) integers, or
            floats; an 8-bit image (256 levels, e.g. a picture of the depth) is refused.

    Returns:
        ndarray: ``[H, W]`` or ``[H, W, 3]`` (RGB when ``color``).

    Raises:
        FileNotFoundError: if the file is missing (or is a folder or a device, said so).
        ValueError: naming the file: an undecodable image, one of more than
            ``MAX_IMAGE_PIXELS`` pixels, or pixels of the wrong depth or channel count.
    """
    path = require_file(path, what)
    _header_size(path, what)
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH if color else cv2.IMREAD_UNCHANGED
    image = cv2.imread(str(path), flags)
    if image is None:
        raise ValueError(f"unreadable {what} {path}: OpenCV could not decode it")
    if color:
        if image.dtype != np.uint8:
            raise ValueError(
                f"{what} {path} has {8 * image.dtype.itemsize}-bit pixels ({image.dtype}): expected an 8-bit colour "
                "image (convert it first, e.g. a 16-bit image divided by 257)"
            )
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if depth:
        if image.ndim != 2:
            raise ValueError(
                f"{what} {path} has {image.shape[2]} channels: expected a single-channel depth image (e.g. a 16-bit "
                "PNG), not a colour image"
            )
        if image.dtype in (np.uint8, np.int8):
            raise ValueError(
                f"{what} {path} has 8-bit pixels: 256 levels cannot hold depth (a picture of the depth?); expected "
                "16-bit integer depth (e.g. millimetres) or float metres"
            )
    return image


def _header_size(path: Path, what: str) -> Optional[Tuple[int, int]]:
    """``(height, width)`` from the image's header, None for a format PIL cannot read (e.g.
    EXR, left to OpenCV, which has a limit of its own).

    Raises:
        ValueError: the header claims more than ``MAX_IMAGE_PIXELS`` pixels.
    """
    from PIL import Image

    try:
        with Image.open(path) as image:
            width, height = image.size
    except Image.DecompressionBombError as exc:
        claims = f"an image over PIL's limit ({exc})"
    except OSError:
        return None
    else:
        if width * height <= MAX_IMAGE_PIXELS:
            return int(height), int(width)
        claims = f"{width}x{height} pixels"
    raise ValueError(
        f"refused {what} {path}: its header claims {claims}, more than the {MAX_IMAGE_PIXELS:,} pixels "
        "(uni6d_tv.datasets.files.MAX_IMAGE_PIXELS) an image may have"
    )


def read_image_size(path: Path, what: str) -> Tuple[int, int]:
    """``(height, width)`` of an image from its header, without decoding the pixels.

    Raises:
        FileNotFoundError: if the file is missing.
        ValueError: if it is not an image, or its header claims more than ``MAX_IMAGE_PIXELS``
            pixels, naming the file.
    """
    size = _header_size(require_file(path, what), what)
    if size is None:
        raise ValueError(f"unreadable {what} {path}: not an image file (its header cannot be read)")
    return size
