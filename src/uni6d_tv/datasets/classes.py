"""What a dataset's classes are, by label: :class:`DatasetClasses`.

One object answers every per-class question the model, the training command, the metrics and
the checkpoints ask of a dataset: its object ids, names, symmetric labels, model points,
evaluation points and diameters. ``BOPDataset.classes`` and ``YCBVideoDataset.classes`` build
it from their object models and label map (:meth:`DatasetClasses.from_models`).

Convention: metres, in each object's frame; labels start at 1 (0 is the background), as
torchvision counts classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional, Tuple

import torch
from torch import Tensor

from ..models.object_points import resample_points

__all__ = ["DatasetClasses"]


@dataclass
class DatasetClasses:
    """A dataset's classes, indexed by label.

    Attributes:
        eval_points (dict[int, Tensor]): ``[Q, 3]`` evaluation points per label (metres).
        symmetric (tuple[int, ...]): labels scored (and trained) with ADD-S.
        diameters (dict[int, float]): object diameters per label (metres).
        names (dict[int, str]): class names per label.
        obj_ids (dict[int, int]): the dataset's object id of each label (BOP ``obj_id``).
        points (dict[int, Tensor]): ``[P, 3]`` model points (surface samples) per label, for
            the model's ``object_points`` (:meth:`object_points`).
    """

    eval_points: Dict[int, Tensor]
    symmetric: Tuple[int, ...]
    diameters: Dict[int, float]
    names: Dict[int, str]
    obj_ids: Dict[int, int]
    points: Dict[int, Tensor] = field(default_factory=dict, repr=False)

    @classmethod
    def from_models(cls, models: Mapping[int, Any], label_map: Mapping[int, int]) -> "DatasetClasses":
        """The classes of the objects of ``label_map`` that ``models`` holds.

        Args:
            models (Mapping[int, ObjectModel]): object id -> model (an ``ObjectModelSet``).
            label_map (Mapping[int, int]): object id -> class label (>= 1).
        """
        labelled = {int(label): int(obj_id) for obj_id, label in label_map.items() if obj_id in models}
        return cls(
            eval_points={label: models[obj_id].eval_points for label, obj_id in labelled.items()},
            symmetric=tuple(sorted(label for label, obj_id in labelled.items() if models[obj_id].symmetric)),
            diameters={label: float(models[obj_id].diameter) for label, obj_id in labelled.items()},
            names={label: models[obj_id].name for label, obj_id in labelled.items()},
            obj_ids=labelled,
            points={label: models[obj_id].points for label, obj_id in labelled.items()},
        )

    @property
    def num_classes(self) -> int:
        """Classes including the background: the largest label + 1 (torchvision's count)."""
        return max(self.obj_ids) + 1

    @property
    def label_map(self) -> Dict[int, int]:
        """Object id -> label."""
        return {obj_id: label for label, obj_id in self.obj_ids.items()}

    def checkpoint_metadata(self) -> Dict[str, Dict[int, Any]]:
        """``{"class_names": ..., "obj_ids": ...}`` by label, as checkpoints and outputs store them."""
        return {"class_names": dict(self.names), "obj_ids": dict(self.obj_ids)}

    def object_points(self, num_points: Optional[int] = None) -> Tensor:
        """Model points stacked by class label, for the model's ``object_points``.

        Args:
            num_points (int, optional): points per class; the models' own ``points`` count by
                default (all must then agree). A deterministic subset (seeded by the object id)
                is taken otherwise.

        Returns:
            Tensor: ``[num_classes, P, 3]`` float32, metres, indexed by label; row 0 is the
            background and stays zero.

        Raises:
            ValueError: no labelled object, a label below 1, or point counts that differ
                while ``num_points`` is not given.
        """
        if not self.obj_ids:
            raise ValueError("object_points needs at least one labelled object")
        counts = {p.shape[0] for p in self.points.values()}
        if num_points is None:
            if len(counts) != 1:
                raise ValueError(f"models have different point counts {sorted(counts)}: pass num_points")
            num_points = counts.pop()
        out = torch.zeros(self.num_classes, num_points, 3)
        for label, obj_id in self.obj_ids.items():
            if label < 1:
                raise ValueError(f"label_map maps object {obj_id} to label {label}; labels start at 1 (0 is background)")
            points = self.points[label]
            if points.shape[0] != num_points:
                points = resample_points(points, num_points, seed=obj_id)
            out[label] = points
        return out
