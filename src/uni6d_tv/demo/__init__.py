"""``uni6d demo``: the whole job on a fresh machine (see :mod:`.run`; the command is :mod:`uni6d_tv.cli.demo`)."""

from typing import TYPE_CHECKING

from .. import _lazy

if TYPE_CHECKING:
    from .run import (
        DEMO_OBJECTS,
        DemoResult,
        DemoSettings,
        InMemoryDataset,
        MeanPoseBaseline,
        chordal_mean_rotation,
        idle_cores,
        run_demo,
    )

__all__ = [
    "DEMO_OBJECTS",
    "DemoSettings",
    "DemoResult",
    "MeanPoseBaseline",
    "InMemoryDataset",
    "chordal_mean_rotation",
    "idle_cores",
    "run_demo",
]

_lazy.install(__name__)
