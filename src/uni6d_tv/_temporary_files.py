"""Temporary files for atomic writes, created with the permissions ``open()`` would give."""

from __future__ import annotations

import os
import tempfile
from typing import Tuple

__all__ = ["mkstemp_like_open"]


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
