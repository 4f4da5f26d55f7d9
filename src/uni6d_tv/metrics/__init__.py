"""Evaluation of 6D pose estimates: pose errors, the YCB-Video and LineMOD scores, COCO mAP, BOP export.

* :mod:`~uni6d_tv.metrics.pose_errors` - ADD, ADD-S (exact nearest neighbours, chunked torch),
  ADD(S), translation and rotation errors; batched and device-agnostic.
* :mod:`~uni6d_tv.metrics.auc` - the YCB-Video toolbox's AUC (``VOCap``) and accuracies below a
  threshold (ADD-S < 2 cm, ADD(-S) < 0.1 d).
* :class:`PoseEvaluator` - accumulates model outputs against targets and computes the
  per-object table (:class:`PoseReport`), pooled and averaged over classes.
* :class:`CocoEvaluator` - COCO box and mask mAP through pycocotools.
* :mod:`~uni6d_tv.metrics.bop_results` - the BOP challenge results CSV, written and read.
* :mod:`~uni6d_tv.metrics.bop` - the BOP 2019-2020 score: MSSD, MSPD, VSD, symmetry
  transformations and the Average Recall (:class:`BopScorer`), in modules by role.

Every public name of these modules is importable from here.

Convention: metres; ``x_cam = R x_obj + t`` (see :mod:`uni6d_tv.geometry`).
"""

from . import auc, bop, bop_results, coco, evaluator, pose_errors, report
from .auc import *  # noqa: F401,F403
from .bop import *  # noqa: F401,F403
from .bop_results import *  # noqa: F401,F403
from .coco import *  # noqa: F401,F403
from .evaluator import *  # noqa: F401,F403
from .pose_errors import *  # noqa: F401,F403
from .report import *  # noqa: F401,F403

__all__ = [
    *pose_errors.__all__,
    *auc.__all__,
    *evaluator.__all__,
    *report.__all__,
    *coco.__all__,
    *bop_results.__all__,
    *bop.__all__,
]
