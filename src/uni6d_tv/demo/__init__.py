"""``uni6d demo``: the whole job on a fresh machine, from synthetic data to a results table.

:func:`run_demo` synthesises a small RGB-D dataset, trains a light Uni6D on the CPU, scores it
on held-out scenes next to :class:`MeanPoseBaseline` and writes the tables and pictures. The
package is split by role:

- :mod:`.settings`: :class:`DemoSettings`, the demo's recipe (:class:`~uni6d_tv.engine.Recipe`)
  with :class:`DemoData`, its scenes;
- :mod:`.scenes`: the demo's objects and where its training and test scenes lie;
- :mod:`.baseline`: :class:`MeanPoseBaseline` and :func:`chordal_mean_rotation`;
- :mod:`.dataset`: :class:`InMemoryDataset`, the samples decoded once;
- :mod:`.evaluation`: the scores, through :func:`uni6d_tv.engine.evaluate` as ``uni6d eval``;
- :mod:`.reports` and :mod:`.overlays`: the tables, ``summary.json`` and the pictures;
- :mod:`.real_frames`: a YCB-Video or BOP root's real frames, checked and written as a BOP
  test split for ``--real-frames``;
- :mod:`.cpu`: :func:`idle_cores`, the torch threads the machine leaves room for;
- :mod:`.run`: :func:`run_demo`, and :mod:`.result` its :class:`DemoResult`.

The command line is :mod:`uni6d_tv.cli.demo`. Each name below loads its module on first use
(:mod:`uni6d_tv._lazy`).
"""

from typing import TYPE_CHECKING

from .._lazy import install

if TYPE_CHECKING:
    from .baseline import MeanPoseBaseline, chordal_mean_rotation
    from .cpu import idle_cores
    from .dataset import InMemoryDataset
    from .evaluation import DemoScores, score_demo
    from .result import DemoResult
    from .run import run_demo
    from .scenes import DEMO_SPLIT, TEST_SCENE, TRAIN_SCENE, demo_objects, demo_splits
    from .settings import DEMO_OBJECTS, DemoData, DemoSettings

__all__ = [
    "DEMO_OBJECTS",
    "DemoSettings",
    "DemoData",
    "DEMO_SPLIT",
    "TRAIN_SCENE",
    "TEST_SCENE",
    "demo_objects",
    "demo_splits",
    "DemoResult",
    "DemoScores",
    "MeanPoseBaseline",
    "InMemoryDataset",
    "chordal_mean_rotation",
    "idle_cores",
    "run_demo",
    "score_demo",
]

install(__name__)
