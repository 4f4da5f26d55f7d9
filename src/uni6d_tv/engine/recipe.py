"""One training recipe: the model's arguments, a :class:`TrainConfig` and the data part.

``uni6d train``, ``uni6d demo`` and the benchmark scripts all train the same way: measure the
input channels on the training frames, turn the model's arguments into a :class:`ModelSpec`
for the dataset's classes, seed torch, build the model and :func:`fit` it. :class:`Recipe`
holds what they choose, :func:`train_recipe` does the steps, so there is one place for them.

Its data part is what the recipe's user makes the training data from: the demo's
:class:`~uni6d_tv.demo.DemoData` (:class:`~uni6d_tv.demo.DemoSettings` is the demo's recipe);
``uni6d train`` reads a dataset from disk and leaves it None. The package docstring
(:mod:`uni6d_tv.engine`) has an example.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Union

import torch
from torch import nn
from torch.utils.data import Dataset

from .config import TrainConfig
from .model_spec import ModelSpec, model_spec_for
from .train import Evaluator, FitResult, fit

__all__ = ["ModelArgs", "Recipe", "RecipeRun", "train_recipe"]

# builder arguments that the dataset and the measured channels decide, never the recipe
_DATA_KWARGS = ("num_classes", "channels", "object_points", "num_model_points", "symmetric_classes")


@dataclass(frozen=True)
class ModelArgs:
    """The model builder and the arguments that do not depend on the data.

    Args:
        arch (str): a builder registered with ``torchvision.models``, e.g. ``"uni6d_resnet18_fpn"``.
        num_model_points (int, optional): model points per class in ``loss_rt`` (None: the
            builder's default).
        kwargs (dict): more builder arguments (``fpn_channels``, ``min_size``, ...); not the
            classes, channels, object points or symmetric classes, which come from the data.
    """

    arch: str = "uni6d_resnet50_fpn"
    num_model_points: Optional[int] = None
    kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.arch, str) or not self.arch:
            raise TypeError(f"ModelArgs.arch must be a builder name, got {self.arch!r}")
        if not isinstance(self.kwargs, Mapping):
            raise TypeError(
                f"ModelArgs.kwargs must be a mapping of builder arguments, got {type(self.kwargs).__name__}"
            )
        clashes = sorted(set(self.kwargs) & set(_DATA_KWARGS))
        if clashes:
            raise ValueError(f"ModelArgs.kwargs sets {clashes}, which the dataset and its channels decide")
        object.__setattr__(self, "kwargs", dict(self.kwargs))

    def replace_kwargs(self, **kwargs: Any) -> "ModelArgs":
        """These arguments with ``kwargs`` set (added or replaced)."""
        return ModelArgs(self.arch, self.num_model_points, {**self.kwargs, **kwargs})


@dataclass(frozen=True)
class Recipe:
    """What is trained and how: the model's arguments, the training config and the data part.

    Args:
        model (ModelArgs): the builder and its data-independent arguments.
        train (TrainConfig): the optimiser, schedule, seed and run controls.
        data (object, optional): what the recipe's user makes its data from (the demo's
            :class:`~uni6d_tv.demo.DemoData`); None for a dataset on disk.
    """

    model: ModelArgs = field(default_factory=ModelArgs)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: Any = None

    def __post_init__(self):
        if not isinstance(self.model, ModelArgs):
            raise TypeError(f"Recipe.model must be a ModelArgs, got {type(self.model).__name__}")
        if not isinstance(self.train, TrainConfig):
            raise TypeError(f"Recipe.train must be a TrainConfig, got {type(self.train).__name__}")

    def model_spec(self, dataset: Any, *, channels: Any, **data_kwargs: Any) -> ModelSpec:
        """The spec of this recipe's model for ``dataset``'s classes and the measured ``channels``.

        Args:
            dataset: has ``classes`` (a ``DatasetClasses``), as :func:`model_spec_for` reads.
            channels (ChannelConfig): the network input, measured on the training frames.
            **data_kwargs: builder arguments the data decides (``symmetric_classes``,
                ``min_size`` from the image size, ...); they win over :attr:`ModelArgs.kwargs`.
        """
        kwargs = {**self.model.kwargs, **data_kwargs}
        return model_spec_for(
            dataset, self.model.arch, channels=channels, num_model_points=self.model.num_model_points, **kwargs
        )


@dataclass
class RecipeRun:
    """What :func:`train_recipe` built and trained.

    Attributes:
        spec (ModelSpec): the model's spec, as stored in the checkpoint.
        model (nn.Module): the trained model (train mode, on the config's device).
        fit (FitResult): the checkpoint, the progress counters and the history.
    """

    spec: ModelSpec
    model: nn.Module
    fit: FitResult


def train_recipe(
    recipe: Recipe,
    train_dataset: Dataset,
    *,
    out_dir: Union[str, os.PathLike],
    channels: Any = None,
    spec: Optional[ModelSpec] = None,
    data_kwargs: Optional[Mapping[str, Any]] = None,
    val_dataset: Optional[Dataset] = None,
    evaluator: Optional[Evaluator] = None,
    metadata: Optional[Mapping[str, Any]] = None,
    resume: Union[bool, str, os.PathLike] = False,
) -> RecipeRun:
    """Turn ``recipe`` into a model spec and a train config, build the model and :func:`fit` it.

    The weights are drawn right after ``torch.manual_seed(recipe.train.seed)``, so the same
    recipe and data give the same model.

    Args:
        recipe (Recipe): what to train and how.
        train_dataset (Dataset): map-style, yielding ``(frame, target)``; also the source of
            the classes and object points of the spec.
        out_dir (str or PathLike): the run folder (:func:`fit`'s).
        channels (ChannelConfig, optional): the network input, measured on the training
            frames; required unless ``spec`` is given.
        spec (ModelSpec, optional): the model to build instead of the recipe's (a resumed
            run's, read from its checkpoint).
        data_kwargs (dict, optional): builder arguments the data decides
            (:meth:`Recipe.model_spec`).
        val_dataset, evaluator, metadata, resume: passed to :func:`fit`.

    Returns:
        RecipeRun: the spec, the trained model and the fit's result.

    Raises:
        ValueError: neither ``channels`` nor ``spec``; what :func:`fit` raises.
    """
    if spec is None:
        if channels is None:
            raise ValueError("train_recipe needs the measured channels (a ChannelConfig) or a ModelSpec to build")
        spec = recipe.model_spec(train_dataset, channels=channels, **dict(data_kwargs or {}))
    torch.manual_seed(recipe.train.seed)
    model = spec.build()
    result = fit(
        model,
        train_dataset,
        recipe.train,
        out_dir=out_dir,
        val_dataset=val_dataset,
        evaluator=evaluator,
        model_spec=spec,
        metadata=metadata,
        resume=resume,
    )
    return RecipeRun(spec=spec, model=model, fit=result)

