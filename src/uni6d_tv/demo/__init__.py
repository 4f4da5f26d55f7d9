"""``uni6d demo``: the whole job on a fresh machine, from synthetic data to a results table.

:func:`run_demo` synthesises a small RGB-D dataset, trains a light Uni6D on the CPU, scores it
on held-out scenes next to :class:`MeanPoseBaseline` and writes the tables and pictures. The
package is split by role:

- :mod:`.settings`: :class:`DemoSettings`, the sizes of the data, the model and the run;
- :mod:`.baseline`: :class:`MeanPoseBaseline` and :func:`chordal_mean_rotation`;
- :mod:`.dataset`: :class:`InMemoryDataset`, the samples decoded once;
- :mod:`.evaluation`: the scores, through :func:`uni6d_tv.engine.evaluate` as ``uni6d eval``;
- :mod:`.reports` and :mod:`.overlays`: the tables, ``summary.json`` and the pictures;
- :mod:`.real_frames`: a YCB-Video or BOP root's real frames, checked and written as a BOP
  test split for ``--real-frames``;
- :mod:`.cpu`: :func:`idle_cores`, the torch threads the machine leaves room for;
- :mod:`.run`: :func:`run_demo`.

The command line is :mod:`uni6d_tv.cli.demo`. Each name below loads its module on first use
(:mod:`uni6d_tv._lazy`).
"""

from typing import TYPE_CHECKING

from .. import _lazy

if TYPE_CHECKING:
    from .baseline import MeanPoseBaseline, chordal_mean_rotation
    from .cpu import idle_cores
    from .dataset import InMemoryDataset
    from .evaluation import DemoScores, score_demo
    from .run import DemoResult, run_demo
    from .settings import DEMO_OBJECTS, DemoSettings

__all__ = [
    "DEMO_OBJECTS",
    "DemoSettings",
    "DemoResult",
    "DemoScores",
    "MeanPoseBaseline",
    "InMemoryDataset",
    "chordal_mean_rotation",
    "idle_cores",
    "run_demo",
    "score_demo",
]

_lazy.install(__name__)
