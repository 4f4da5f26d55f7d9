"""Temporary files for atomic writes, created with the permissions ``open()`` would give."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Tuple, Union

__all__ = ["mkstemp_like_open", "write_text_atomically"]


def _umask() -> int:
    # os.umask can only be read by setting it; set it straight back
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def mkstemp_like_open(*, dir: os.PathLike, prefix: str, suffix: str) -> Tuple[int, str]:
    """``tempfile.mkstemp(dir=, prefix=, suffix=)``, but with mode ``0o666 & ~umask``.

    ``mkstemp`` creates its file ``0600``; a file renamed into place from it would keep that
    mode, unlike every file the same program writes with ``open()`` (``0644`` under the usual
    umask ``022``). This one follows the umask, as ``open()`` does.

    Returns:
        tuple[int, str]: the open descriptor and the file's path, as ``mkstemp`` returns them.
    """
    descriptor, name = tempfile.mkstemp(dir=dir, prefix=prefix, suffix=suffix)
    try:
        os.fchmod(descriptor, 0o666 & ~_umask())
    except BaseException:
        os.close(descriptor)
        os.unlink(name)
        raise
    return descriptor, name


def write_text_atomically(path: Union[str, os.PathLike], text: str, *, what: str = "file") -> Path:
    """Write ``text`` to ``path`` through a temporary file renamed into place.

    A reader never sees half a file, and an interrupted write leaves the old file as it was.

    Args:
        path (str or PathLike): the file to write.
        text (str): its whole content (written with ``newline=""``: line ends as given).
        what (str): what the file is, for the error message.

    Returns:
        Path: ``path``.

    Raises:
        FileNotFoundError: the parent folder does not exist.
    """
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"cannot write the {what} {path}: folder {path.parent} does not exist")
    descriptor, temporary = mkstemp_like_open(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w", newline="") as handle:
            handle.write(text)
        os.replace(temporary, path)
    except BaseException:
        if os.path.exists(temporary):
            os.unlink(temporary)
        raise
    return path
