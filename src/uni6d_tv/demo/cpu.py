"""How many cores the demo's torch threads can use: :func:`idle_cores`."""

from __future__ import annotations

import os
import time

import torch

__all__ = ["idle_cores"]


def _busy_cores(seconds: float) -> float:
    """Cores kept busy by other processes: Linux's CPU counters over ``seconds``, else the
    1-minute load average (which lags by about a minute)."""
    def counters():
        with open("/proc/stat") as f:
            values = [int(v) for v in f.readline().split()[1:]]
        return sum(values), values[3] + values[4]  # total, idle + iowait

    try:
        total, idle = counters()
        time.sleep(seconds)
        total_after, idle_after = counters()
    except (OSError, ValueError, IndexError):
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    elapsed = max(total_after - total, 1)
    return (1.0 - (idle_after - idle) / elapsed) * (os.cpu_count() or 1)


def idle_cores(seconds: float = 0.5) -> int:
    """The cores that other processes leave idle now, at least 1.

    Torch's threads wait for each other at every parallel region, so on cores that other
    processes keep busy more threads are slower, not faster: a training step beside another
    job took many times longer with two threads on two cores than with one.
    """
    cores = os.cpu_count() or 1
    return max(1, min(cores, torch.get_num_threads(), cores - round(_busy_cores(seconds))))
