"""The BOP Challenge pose score: MSSD, MSPD, VSD and their Average Recall ``AR``.

Every method compares with this score on YCB-V, LM-O, T-LESS and the other BOP datasets since
2019: ``AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3`` (Hodaň et al., "BOP Challenge 2020 on 6D
Object Localization", ECCV Workshops 2020; the BOP 2019 challenge page). Each ``AR_e`` is the
recall of the estimates averaged over a range of thresholds of correctness of the pose error
``e``:

* **MSSD**, the maximum symmetry-aware surface distance (:func:`mssd_error`), thresholds
  ``0.05, 0.10, ..., 0.50`` times the object diameter;
* **MSPD**, the maximum symmetry-aware projection distance in pixels (:func:`mspd_error`),
  thresholds ``5, 10, ..., 50`` px for a 640 px wide image (the error is multiplied by
  ``640 / image width``);
* **VSD**, the visible surface discrepancy (:func:`vsd_error`, Hodaň et al., "BOP: Benchmark
  for 6D Object Pose Estimation", ECCV 2018), with ``delta = 15 mm`` and the misalignment
  tolerance ``tau = 0.05, ..., 0.50`` times the diameter, thresholds ``0.05, ..., 0.50``:
  ``AR_VSD`` averages the recall over the 10 x 10 pairs.

MSSD and MSPD take the minimum over the object's symmetry transformations
(:func:`symmetry_transforms`), read from ``models_info.json``, with each continuous symmetry
discretised so that no vertex moves more than 1 % of the diameter between steps. The errors are
computed on the vertices and meshes of ``models_eval/`` when the dataset has it, as BOP does.

:class:`BopScorer` scores estimates (:class:`~uni6d_tv.metrics.BopResult`, as read from any
method's BOP results CSV) against the ground truth of a split (:class:`BopImage`, loaded by
:func:`load_bop_images`):

* the **targets**: ``test_targets_bop19.json`` when given (``inst_count`` instances of each
  listed object per image); a ground-truth instance is a target only if it is at least
  ``visib_gt_min = 0.1`` visible (``visib_fract`` of ``scene_gt_info.json``, the BOP 2019
  rule, the toolkit's ``visib_gt_min = 0.1``); without a targets file every instance at
  least that visible is one. (Since 2024 the toolkit's default instead takes the
  ``inst_count`` most visible instances of each listed object; for the official target lists,
  made with the 10 % rule, both give the same instances.)
* per image and object, only the ``inst_count`` best-scoring estimates are evaluated (BOP's
  ``n_top = -1``); estimates of objects that are not targets of the image are ignored;
* the **matching**, for every threshold: estimates in decreasing score each take the
  still-unmatched target instance of their object with the smallest error strictly below the
  threshold; the recall is the number of matched targets over the number of targets.

Where the definitions leave a choice open, the BOP toolkit's (github.com/thodan/bop_toolkit,
``scripts/eval_bop19_pose.py``) is taken and said so where it is made. One difference
remains by construction: VSD's depth images come from this package's ray caster (a ray
through each pixel centre), not the toolkit's OpenGL rasteriser, so a silhouette's edge pixels
can differ; given the same rendered depth, the errors agree with the toolkit's.

The roles live in their own modules, as ``bop_toolkit_lib`` splits them; every name is
importable from here and from :mod:`uni6d_tv.metrics`:

* :mod:`~uni6d_tv.metrics.bop_errors` - the errors, :func:`mssd_error`, :func:`mspd_error`,
  :func:`vsd_error`;
* :mod:`~uni6d_tv.metrics.bop_ground_truth` - :class:`BopImage`, the test-target lists,
  :func:`load_bop_images`, :func:`open_bop_split` and :func:`symmetry_transforms`;
* :mod:`~uni6d_tv.metrics.bop_scores` - the matching, the recalls and :class:`BopScores`;
* :mod:`~uni6d_tv.metrics.bop_scorer` - :class:`BopScorer`.

Convention: metres and radians inside, as everywhere in uni6d_tv (BOP files are millimetres,
converted at load); ``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with integer
centres. MSSD is returned in metres, MSPD in pixels, VSD is a fraction in ``[0, 1]``; the
thresholds above are the only places where the diameter or the image width enter.
"""

from . import bop_errors, bop_ground_truth, bop_scorer, bop_scores
from .bop_errors import *  # noqa: F401,F403
from .bop_ground_truth import *  # noqa: F401,F403
from .bop_scorer import *  # noqa: F401,F403
from .bop_scores import *  # noqa: F401,F403

__all__ = [*bop_errors.__all__, *bop_ground_truth.__all__, *bop_scores.__all__, *bop_scorer.__all__]
