"""The BOP scorer: the class users call to score estimates against a split's ground truth.

:class:`BopScorer` joins the other roles, as the BOP toolkit's ``eval_calc_errors.py`` and
``eval_calc_scores.py`` do: per image it picks the targets and the estimates evaluated
(:mod:`~uni6d_tv.metrics.bop_ground_truth`), computes their errors
(:mod:`~uni6d_tv.metrics.bop_errors`) and hands them to the matching and the recalls
(:mod:`~uni6d_tv.metrics.bop_scores`). :mod:`uni6d_tv.metrics.bop` describes the score.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

from .bop_errors import (
    BOP_ERROR_TYPES,
    BOP_VSD_DELTA,
    BOP_VSD_TAUS,
    _CropRenderer,
    _DistanceCrop,
    _ray_lengths,
    _sphere_projections_overlap,
    _vsd_from_crops,
    mspd_error,
    mssd_error,
)
from .bop_ground_truth import BOP_MAX_SYM_DISC_STEP, BOP_VISIB_GT_MIN, BopImage, symmetry_transforms
from .bop_results import BopResult
from .bop_scores import (
    BOP_MSPD_REFERENCE_WIDTH,
    BOP_MSPD_THRESHOLDS,
    BOP_MSSD_THRESHOLDS,
    BOP_VSD_THRESHOLDS,
    BopScores,
    _average_recalls,
    _ImageObjectErrors,
)
from .pose_errors import DEFAULT_CHUNK_SIZE, _check_chunk_size

__all__ = ["BopScorer"]


class BopScorer:
    """Scores pose estimates with the BOP 2019-2020 Average Recall (see :mod:`uni6d_tv.metrics.bop`).

    Args:
        models (Mapping[int, ObjectModel]): the objects by BOP id (an ``ObjectModelSet``);
            BOP computes the errors on ``models_eval/``: its ``eval_points`` (the vertices)
            for MSSD and MSPD and its ``mesh`` for VSD, its ``diameter`` and symmetries.
        errors (Sequence[str]): which of ``"vsd"``, ``"mssd"``, ``"mspd"`` to compute.
        models_name (str): the model folder's name, printed with the scores.
        vsd_delta (float): VSD's visibility tolerance, **metres**.
        vsd_taus (Sequence[float]): VSD's misalignment tolerances, fractions of the diameter.
        vsd_thresholds, mssd_thresholds (Sequence[float]): fractions (of the diameter, MSSD).
        mspd_thresholds (Sequence[float]): pixels of a 640 px wide image.
        visib_gt_min (float): the smallest ``visib_fract`` of a target instance.
        max_sym_disc_step (float): see :func:`~uni6d_tv.metrics.symmetry_transforms`.
        chunk_size (int): the most point distances held at once by MSSD and MSPD.

    Choices the definitions leave open, taken as the BOP toolkit takes them: the toolkit's
    shortcuts, VSD = 1 without computing it when the images of the two bounding spheres do not
    overlap, and MSSD = inf when the two poses' origins are a diameter or more apart; ties of
    score keep the results file's order; of equal errors, the first ground-truth instance
    (``scene_gt.json`` order) is matched.
    """

    def __init__(
        self,
        models: Mapping[int, Any],
        *,
        errors: Sequence[str] = BOP_ERROR_TYPES,
        models_name: str = "",
        vsd_delta: float = BOP_VSD_DELTA,
        vsd_taus: Sequence[float] = BOP_VSD_TAUS,
        vsd_thresholds: Sequence[float] = BOP_VSD_THRESHOLDS,
        mssd_thresholds: Sequence[float] = BOP_MSSD_THRESHOLDS,
        mspd_thresholds: Sequence[float] = BOP_MSPD_THRESHOLDS,
        visib_gt_min: float = BOP_VISIB_GT_MIN,
        max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
    ) -> None:
        self._settings = {k: v for k, v in locals().items() if k not in ("self", "__class__")}
        unknown = sorted(set(errors) - set(BOP_ERROR_TYPES))
        if unknown or not errors:
            raise ValueError(f"errors must be a non-empty subset of {BOP_ERROR_TYPES}, got {list(errors)}")
        if not models:
            raise ValueError("models must hold at least one object model")
        _check_chunk_size(chunk_size)
        self.errors = tuple(e for e in BOP_ERROR_TYPES if e in errors)
        self.models_name = models_name
        self.vsd_delta = float(vsd_delta)
        self.vsd_taus = np.asarray(vsd_taus, dtype=np.float64)
        self.thresholds = {
            "vsd": np.asarray(vsd_thresholds, dtype=np.float64),
            "mssd": np.asarray(mssd_thresholds, dtype=np.float64),
            "mspd": np.asarray(mspd_thresholds, dtype=np.float64),
        }
        self.visib_gt_min = float(visib_gt_min)
        self.chunk_size = chunk_size
        self.models = dict(models)
        self.names = {obj_id: model.name for obj_id, model in self.models.items()}
        self.diameters = {obj_id: float(model.diameter) for obj_id, model in self.models.items()}
        self.points = {obj_id: model.eval_points.to(torch.float64) for obj_id, model in self.models.items()}
        self.symmetries = {
            obj_id: symmetry_transforms(
                model.symmetries_discrete, model.symmetries_continuous, max_sym_disc_step=max_sym_disc_step
            )
            for obj_id, model in self.models.items()
        }
        self._view = None
        self._ray_lengths_cache: Tuple[Any, Optional[np.ndarray]] = (None, None)
        if "vsd" in self.errors:
            from ..renderer import RaycastRenderer

            meshless = sorted(obj_id for obj_id, model in self.models.items() if model.mesh is None)
            if meshless:
                raise ValueError(f"VSD renders the object models, but objects {meshless} have no mesh")
            meshes = {obj_id: model.mesh for obj_id, model in self.models.items()}
            vertices = {obj_id: np.asarray(mesh.vertices, dtype=np.float64) for obj_id, mesh in meshes.items()}
            self._view = _CropRenderer(RaycastRenderer(meshes), vertices)

    # --- errors of one image ----------------------------------------------------------------
    def _ray_lengths_of(self, image: BopImage) -> np.ndarray:
        """:func:`_ray_lengths` of the image's camera, kept while the camera stays the same."""
        key = (image.width, image.height, image.K.tobytes())
        if self._ray_lengths_cache[0] != key:
            self._ray_lengths_cache = (key, _ray_lengths(image.K, image.width, image.height))
        return self._ray_lengths_cache[1]

    def _targets(self, image: BopImage) -> Tuple[Dict[int, int], np.ndarray]:
        """``obj_id -> estimates evaluated`` and the ``[M]`` mask of target instances."""
        visible = image.visib_fract >= self.visib_gt_min
        if image.targets is None:
            valid = visible
            counts: Dict[int, int] = {}
            for obj_id in image.obj_ids[valid].tolist():
                counts[obj_id] = counts.get(obj_id, 0) + 1
        else:
            counts = {int(k): int(v) for k, v in image.targets.items() if int(v) > 0}
            valid = visible & np.isin(image.obj_ids, list(counts))
        return counts, valid

    def image_groups(self, image: BopImage, estimates: Sequence[BopResult]) -> List[_ImageObjectErrors]:
        """The errors of one image's evaluated estimates to its instances, by object."""
        counts, valid = self._targets(image)
        unknown = sorted(set(image.obj_ids.tolist()) - set(self.models))
        if unknown:
            raise ValueError(f"scene {image.scene_id} image {image.im_id} annotates objects {unknown} without a model")
        by_object: Dict[int, List[BopResult]] = {}
        for estimate in estimates:
            by_object.setdefault(estimate.obj_id, []).append(estimate)
        test_distance, ray_lengths, gt_crops = None, None, {}
        groups = []
        for obj_id, count in sorted(counts.items()):
            rows = np.flatnonzero(image.obj_ids == obj_id)
            # the inst_count best-scoring estimates; sorted() is stable, so ties keep file order
            chosen = sorted(by_object.get(obj_id, []), key=lambda e: e.score, reverse=True)[:count]
            group = _ImageObjectErrors(obj_id, valid[rows], {})
            groups.append(group)
            if not chosen or not len(rows):
                continue
            R_pred = torch.stack([e.R for e in chosen])
            t_pred = torch.stack([e.t for e in chosen])
            E, G = len(chosen), len(rows)
            R_gt = torch.from_numpy(image.rotations[rows])
            t_gt = torch.from_numpy(image.translations[rows])
            pairs_e = torch.arange(E).repeat_interleave(G)
            pairs_g = torch.arange(G).repeat(E)
            diameter = self.diameters[obj_id]
            sym_R, sym_t = self.symmetries[obj_id]
            if "mssd" in self.errors:
                far = (t_pred[pairs_e] - t_gt[pairs_g]).norm(dim=-1) >= diameter
                mssd = torch.full((E * G,), math.inf, dtype=torch.float64)
                near = (~far).nonzero().squeeze(1)
                if near.numel():
                    mssd[near] = mssd_error(
                        R_pred[pairs_e[near]], t_pred[pairs_e[near]], R_gt[pairs_g[near]], t_gt[pairs_g[near]],
                        self.points[obj_id], sym_R, sym_t, chunk_size=self.chunk_size,
                    )  # fmt: skip
                group.errors["mssd"] = (mssd / diameter).reshape(E, G, 1).numpy()
            if "mspd" in self.errors:
                mspd = mspd_error(
                    R_pred[pairs_e], t_pred[pairs_e], R_gt[pairs_g], t_gt[pairs_g], torch.from_numpy(image.K),
                    self.points[obj_id], sym_R, sym_t, chunk_size=self.chunk_size,
                )  # fmt: skip
                group.errors["mspd"] = (mspd * (BOP_MSPD_REFERENCE_WIDTH / image.width)).reshape(E, G, 1).numpy()
            if "vsd" in self.errors:
                if test_distance is None:
                    ray_lengths = self._ray_lengths_of(image)
                    test_distance = image.load_depth() * ray_lengths
                vsd = np.ones((E, G, len(self.vsd_taus)))
                estimate_crops: Dict[int, Optional[_DistanceCrop]] = {}
                for e, g in zip(pairs_e.tolist(), pairs_g.tolist()):
                    t_e, t_g = t_pred[e].numpy(), image.translations[rows[g]]
                    if not _sphere_projections_overlap(diameter / 2, t_e, t_g):
                        continue
                    if e not in estimate_crops:
                        estimate_crops[e] = self._view.render(obj_id, R_pred[e].numpy(), t_e, image.K, ray_lengths)
                    gt = int(rows[g])
                    if gt not in gt_crops:
                        gt_crops[gt] = self._view.render(obj_id, image.rotations[gt], t_g, image.K, ray_lengths)
                    vsd[e, g] = _vsd_from_crops(
                        test_distance, estimate_crops[e], gt_crops[gt], self.vsd_delta, self.vsd_taus * diameter
                    )
                group.errors["vsd"] = vsd
        return groups

    # --- the score ------------------------------------------------------------------------------
    def score(self, images: Sequence[BopImage], estimates: Iterable[BopResult], *, workers: int = 1) -> BopScores:
        """The BOP recalls and average recalls of ``estimates`` on ``images``.

        Estimates of images that are not in ``images`` are ignored, as the BOP toolkit
        ignores estimates outside the test targets.

        Args:
            images (Sequence[BopImage]): the ground truth.
            estimates (Iterable[BopResult]): the estimates (any order).
            workers (int): processes computing the errors, each on a share of the images with
                its own ray caster (``spawn``-started: a script calling this with
                ``workers > 1`` needs an ``if __name__ == "__main__":`` guard); 1 computes
                them here.

        Raises:
            ValueError: if no image has a target, or an image annotates an object without a model.
        """
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be a positive int, got {workers!r}")
        by_image: Dict[Tuple[int, int], List[BopResult]] = {}
        for estimate in estimates:
            if not isinstance(estimate, BopResult):
                raise TypeError(f"estimates must be BopResult entries, got {type(estimate).__name__}")
            by_image.setdefault((estimate.scene_id, estimate.im_id), []).append(estimate)
        work = [(image, by_image.get((image.scene_id, image.im_id), [])) for image in images]
        groups: List[_ImageObjectErrors] = []
        if workers > 1 and len(work) > 1:
            import multiprocessing

            # small batches in order: the processes share the images as they finish them
            batches = [work[i : i + _IMAGES_PER_TASK] for i in range(0, len(work), _IMAGES_PER_TASK)]
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(workers, len(batches)), _start_worker, (self._settings,)) as pool:
                for part in pool.imap(_worker_groups, batches):
                    groups += part
                pool.close()
                pool.join()
        else:
            for image, image_estimates in work:
                groups += self.image_groups(image, image_estimates)
        return self.scores_of(groups)

    def scores_of(self, groups: Sequence[_ImageObjectErrors]) -> BopScores:
        """Match and count: the recalls of groups from :meth:`image_groups`."""
        if not any(group.valid.any() for group in groups):
            raise ValueError(
                f"no ground-truth instance is a target (at least {self.visib_gt_min:g} visible, and listed in the "
                "test targets when they are given): nothing to score"
            )
        thresholds = {error: self.thresholds[error] for error in self.errors}
        return _average_recalls(
            groups, thresholds, vsd_taus=len(self.vsd_taus), names=self.names, models_name=self.models_name
        )


_IMAGES_PER_TASK = 4
_worker_scorer: Optional[BopScorer] = None  # the BopScorer of a worker process


def _start_worker(settings: Dict[str, Any]) -> None:
    global _worker_scorer
    torch.set_num_threads(1)  # the processes already share the cores
    _worker_scorer = BopScorer(**settings)


def _worker_groups(batch: Sequence[Tuple[BopImage, List[BopResult]]]) -> List[_ImageObjectErrors]:
    return [group for image, estimates in batch for group in _worker_scorer.image_groups(image, estimates)]
