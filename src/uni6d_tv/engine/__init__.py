"""Training, evaluation and prediction for torchvision-style detection models.

``fit(model, train_dataset, config, out_dir=...)`` trains any model that follows torchvision's
detection API (``model(images, targets) -> loss dict`` in train mode) with the Uni6D recipe,
on one process or under ``torchrun``; checkpoints hold the model's builder spec so
:func:`load_model` rebuilds it from the file alone. :func:`evaluate` scores a pose model on a
dataset with :mod:`uni6d_tv.metrics`; :func:`predict` and
:func:`write_predictions` serve ``uni6d predict`` (its pictures are :mod:`uni6d_tv.overlay`'s).
A :class:`Recipe` (the model's arguments and a :class:`TrainConfig`) and :func:`train_recipe`
do the steps from the measured channels to the trained model in one call, as ``uni6d train``
and ``uni6d demo`` do.

Example::

    from uni6d_tv import ChannelConfig
    from uni6d_tv.datasets import BOPDataset
    from uni6d_tv.engine import ModelArgs, Recipe, TrainConfig, evaluate, train_recipe

    data = BOPDataset("data/synth", "train_synt")
    recipe = Recipe(ModelArgs("uni6d_resnet18_fpn", num_model_points=500), TrainConfig(epochs=40))
    run = train_recipe(recipe, data, channels=ChannelConfig(), out_dir="runs/r18")
    print(evaluate(run.model, BOPDataset("data/synth", "test")).report)

Each name below loads its module on first use (:mod:`uni6d_tv._lazy`), so the ``uni6d``
command modules (:mod:`uni6d_tv.cli`) import their parts without loading torch first.
"""

from typing import TYPE_CHECKING

from .._lazy import install

if TYPE_CHECKING:
    from .checkpoint import CHECKPOINT_FORMAT, check_writable_dir, load_checkpoint, load_model, save_checkpoint
    from .config import TrainConfig
    from .data import GroupedBatchSampler, SeededDataset, collate_fn
    from .evaluate import EvaluationResult, PredictedBatch, evaluate, fit_evaluator, predictions
    from .model_spec import ModelSpec, build_model, model_spec_for
    from .predict import detection_records, parse_intrinsics, predict, read_rgbd, write_predictions
    from .recipe import ModelArgs, Recipe, RecipeRun, train_recipe
    from .schedule import build_lr_scheduler, build_optimizer, rt_weight_at
    from .train import CHECKPOINT_NAME, LOG_NAME, FitResult, fit, train_one_epoch

__all__ = [
    "TrainConfig",
    "Recipe",
    "ModelArgs",
    "RecipeRun",
    "train_recipe",
    "fit",
    "train_one_epoch",
    "FitResult",
    "CHECKPOINT_NAME",
    "LOG_NAME",
    "ModelSpec",
    "model_spec_for",
    "CHECKPOINT_FORMAT",
    "build_model",
    "load_model",
    "load_checkpoint",
    "save_checkpoint",
    "check_writable_dir",
    "collate_fn",
    "SeededDataset",
    "GroupedBatchSampler",
    "build_lr_scheduler",
    "build_optimizer",
    "rt_weight_at",
    "evaluate",
    "fit_evaluator",
    "EvaluationResult",
    "predictions",
    "PredictedBatch",
    "predict",
    "read_rgbd",
    "parse_intrinsics",
    "detection_records",
    "write_predictions",
]

install(__name__)
