"""A lock file in a run folder, so that two training runs never write into one folder."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
import warnings
from pathlib import Path
from typing import Any, Dict, Iterator, Optional

from .._temporary_files import mkstemp_like_open

__all__ = ["LOCK_NAME", "run_lock"]

LOCK_NAME = "train.lock"


def _read_lock(path: Path) -> Optional[Dict[str, Any]]:
    try:
        holder = json.loads(path.read_text())
    except FileNotFoundError:
        raise
    except (OSError, ValueError):
        return None
    return holder if isinstance(holder, dict) else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # a process of another user holds the id
        return True
    return True


def _is_stale(holder: Optional[Dict[str, Any]]) -> bool:
    """A lock of this host whose process has ended (killed, or the machine rebooted)."""
    if holder is None or holder.get("host") != socket.gethostname():
        return False
    pid = holder.get("pid")
    return isinstance(pid, int) and pid > 0 and pid != os.getpid() and not _alive(pid)


@contextlib.contextmanager
def _folder_guard(folder: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``folder`` itself: taking over a stale lock reads, removes and
    replaces it in three steps, and two runs doing so at once could each remove the other's."""
    descriptor = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX)
        yield
    finally:
        os.close(descriptor)  # closing releases the flock


@contextlib.contextmanager
def run_lock(folder: Path) -> Iterator[Path]:
    """Hold ``folder/train.lock`` for the body; refuse a folder another live run holds.

    The lock file records the process id, the host name and the start time. It is created
    atomically (a complete file is hard-linked into place, which fails if one exists), so two
    runs started at once cannot both take it. A lock left by a process of this host that no
    longer runs (killed with SIGKILL, or a crash of the machine) is stale: it is replaced, with
    a warning, under an exclusive ``flock`` of the folder, so that of several runs replacing
    one stale lock at once exactly one gets it. A lock of another host is never taken over,
    since its process cannot be seen from here. The lock is removed when the body ends, however it ends.

    Args:
        folder (Path): the run folder; created if needed.

    Yields:
        Path: the lock file.

    Raises:
        FileExistsError: another run (alive, or on another host) holds the folder; the message
            names it and says how to remove a lock known to be left over.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK_NAME
    me = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    descriptor, temporary = mkstemp_like_open(dir=folder, prefix=f".{LOCK_NAME}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "w") as f:
            f.write(json.dumps(me) + "\n")
        with _folder_guard(folder):
            _take(path, temporary, folder)
    finally:
        os.unlink(temporary)
    try:
        yield path
    finally:
        with contextlib.suppress(FileNotFoundError, ValueError):
            if _read_lock(path) == me:  # never remove a lock another run has taken over
                os.unlink(path)


def _take(path: Path, temporary: str, folder: Path) -> None:
    """Link the complete lock file ``temporary`` to ``path``, replacing a stale lock there."""
    while True:
        try:
            os.link(temporary, path)
            break
        except FileExistsError:
            try:
                holder = _read_lock(path)
            except FileNotFoundError:  # released meanwhile: try again
                continue
            if not _is_stale(holder):
                who = (
                    f"process {holder.get('pid')} on host {holder.get('host')}, started {holder.get('started')}"
                    if holder is not None
                    else "a process whose lock file cannot be read"
                )
                raise FileExistsError(
                    f"another training run is writing into {folder} ({who}; lock file {path}). Wait for it to "
                    f"end or choose another --out; if no such run exists, delete {path}"
                ) from None
            warnings.warn(
                f"replacing the stale lock {path} of process {holder['pid']} on this host, which no longer "
                f"runs (started {holder.get('started')})",
                stacklevel=4,  # past _take, run_lock and contextlib: the caller
            )
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
