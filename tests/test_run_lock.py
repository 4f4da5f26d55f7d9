"""The run folder's lock: one holder at a time, even when several runs take over a stale lock at once."""

import json
import multiprocessing
import os
import socket
import subprocess
import sys
import time
import warnings

import pytest

from uni6d_tv.engine.run_lock import LOCK_NAME, run_lock


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _take_over(folder, barrier, held):
    """Wait for the others, try the lock; record the time span it was held, if it was."""
    warnings.simplefilter("ignore")
    barrier.wait()
    try:
        with run_lock(folder):
            start = time.monotonic()
            time.sleep(0.05)
            held.put((os.getpid(), start, time.monotonic()))
    except FileExistsError:
        pass


@pytest.mark.skipif(sys.platform == "win32", reason="fork start method")
def test_runs_taking_over_one_stale_lock_at_once_never_hold_it_together(tmp_path):
    context = multiprocessing.get_context("fork")
    runners = 4
    for trial in range(12):
        folder = tmp_path / f"run{trial}"
        folder.mkdir()
        (folder / LOCK_NAME).write_text(json.dumps({"pid": _dead_pid(), "host": socket.gethostname(), "started": "x"}))
        barrier, held = context.Barrier(runners), context.Queue()
        processes = [context.Process(target=_take_over, args=(folder, barrier, held)) for _ in range(runners)]
        for process in processes:
            process.start()
        for process in processes:
            process.join(30)
            assert process.exitcode == 0
        spans = sorted(held.get(timeout=5) for _ in range(held.qsize()))
        assert spans, "no run took the stale lock"
        spans.sort(key=lambda span: span[1])
        for (_, _, end), (_, start, _) in zip(spans, spans[1:]):
            assert start >= end, f"trial {trial}: two runs held {folder / LOCK_NAME} at once: {spans}"
        assert not (folder / LOCK_NAME).exists()
