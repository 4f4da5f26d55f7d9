"""Train Uni6D with torchvision's own detection reference script, ``references/detection/train.py``.

torchvision trains its detection models with the scripts in ``references/detection`` of its
source tree. They are not part of the torchvision package, so this example takes the path of
your checkout of that folder, imports its ``train`` module and calls ``train.main(args)``
with torchvision's own argument parser. Everything is the references' code (data loaders,
aspect-ratio grouping, warm-up, SGD, lr schedule, AMP, distributed mode, checkpoints,
evaluation with their ``CocoEvaluator``) except two functions:

* ``train.get_dataset``, replaced by :func:`get_dataset`: a :class:`BOPDataset` of RGB-D
  frames. With ``--use-v2`` it gets the references' own presets (``train.get_transform``),
  which run on an ``RGBDFrame`` through ``uni6d_tv``'s v2 kernels. Their v1 presets (no
  ``--use-v2``) take PIL images, so without the flag it gets ``uni6d_tv``'s presets instead.
* the model line: ``train.py`` calls ``torchvision.models.get_model(args.model, ...)``;
  :func:`register_builders` registers ``bop_uni6d_resnet18_fpn`` and
  ``bop_uni6d_resnet50_fpn``, which build the Uni6D model with the dataset's object points,
  symmetric classes and image size (:func:`build_model`).

Get the references from a checkout of https://github.com/pytorch/vision (its release tag
for your torchvision version), then::

    uni6d synth --out data/synth --num-images 200 --size 320x240
    uni6d synth --out data/synth --num-images 20 --size 320x240 --seed 1 --split test_synt
    python examples/torchvision_references.py --references vision/references/detection \\
        --data-path data/synth --model bop_uni6d_resnet18_fpn --device cpu -j 0 \\
        --epochs 1 --lr 0.005 --use-v2 --output-dir runs/references

``--references`` may also come from the ``TORCHVISION_REFERENCES`` environment variable.
``--train-split`` / ``--val-split`` (default ``train_synt`` / ``test_synt``) name the BOP
splits that stand in for COCO's ``train`` / ``val``. ``docs/torchvision_references.md`` lists the
flags that work.
"""

import argparse
import functools
import os
import sys
from pathlib import Path

import torch
import torchvision
from torchvision.models._api import register_model

import uni6d_tv  # registers the uni6d_* builders with torchvision.models
from uni6d_tv.datasets import BOPDataset
from uni6d_tv.engine.data import spread_frames
from uni6d_tv.transforms import Uni6DPresetEval, Uni6DPresetTrain

REFERENCES_ENV = "TORCHVISION_REFERENCES"
ARCHS = ("uni6d_resnet18_fpn", "uni6d_resnet50_fpn")


def import_references(path):
    """Import ``train`` from a checkout of torchvision's ``references/detection`` folder.

    Args:
        path (str or Path): the folder holding ``train.py``, ``engine.py``, ``presets.py``, ...

    Returns:
        module: the references' ``train`` module.
    """
    folder = Path(path).expanduser().resolve()
    if not (folder / "train.py").is_file() or not (folder / "engine.py").is_file():
        raise FileNotFoundError(
            f"{folder} is not torchvision's references/detection folder (expected train.py and engine.py in it); "
            "clone https://github.com/pytorch/vision and pass --references vision/references/detection"
        )
    # the references import each other as top-level modules (utils, transforms, presets, ...)
    sys.path.insert(0, str(folder))
    import train

    return train


def dataset_transforms(is_train, args, references):
    """The joint ``(frame, target)`` transforms of one split.

    The references' presets with ``--use-v2``; ``uni6d_tv``'s presets otherwise, because the
    references' v1 presets convert PIL images and fail on an ``RGBDFrame``.
    """
    if args.use_v2:
        return references.get_transform(is_train, args)
    # the model resizes each frame itself (min_size / max_size), so no multi-scale resize here
    return Uni6DPresetTrain(scales=None) if is_train else Uni6DPresetEval()


def get_dataset(is_train, args, references):
    """The references' ``get_dataset(is_train, args)`` for a BOP folder.

    Args:
        is_train (bool): ``--train-split`` if true, else ``--val-split``.
        args (Namespace): the references' arguments; ``--data-path`` is the BOP root.
        references (module): the references' ``train`` module (for its presets).

    Returns:
        tuple[BOPDataset, int]: the dataset and its number of classes, background included.
    """
    split = args.train_split if is_train else args.val_split
    dataset = BOPDataset(args.data_path, split, transforms=dataset_transforms(is_train, args, references))
    return dataset, dataset.classes.num_classes


def build_model(arch, dataset, **kwargs):
    """The references' model line for a Uni6D model on ``dataset``.

    ``train.py`` passes ``weights``, ``weights_backbone`` (``--weights-backbone``: None trains
    from scratch; ``cached`` or ``ResNet18_Weights.IMAGENET1K_V1`` reads torchvision's file from
    the torch hub cache, never downloading), ``num_classes``, ``trainable_backbone_layers``
    and, for its ``multiscale`` / ``lsj`` policies, ``_skip_resize``. Added here: the objects'
    model points (for ``loss_rt``), their symmetries (ADD-S), the channel normalisation
    measured on 16 of its frames (as ``uni6d train`` measures it), and the image size as the
    model's resize target, so that frames keep their size.

    Args:
        arch (str): ``uni6d_resnet18_fpn`` or ``uni6d_resnet50_fpn``.
        dataset (BOPDataset): the training dataset.
        **kwargs: what ``train.py`` passes to ``torchvision.models.get_model``.

    Returns:
        Uni6D: the model.
    """
    height, width = dataset.get_height_and_width(0)
    # the input normalisation (and the RT head's translation scale) from the data's own depths
    channels = uni6d_tv.ChannelConfig.from_frames(spread_frames(dataset, 16), "all", reference_size=(width, height))
    return torchvision.models.get_model(
        arch,
        object_points=dataset.classes.object_points(),
        symmetric_classes=dataset.classes.symmetric,
        channels=channels,
        min_size=min(height, width),
        max_size=max(height, width),
        **kwargs,
    )


def register_builders(dataset):
    """Register ``bop_<arch>`` with ``torchvision.models.get_model`` for each Uni6D builder.

    Args:
        dataset (BOPDataset): the training dataset whose objects the models are built for.
    """
    for arch in ARCHS:
        register_model(f"bop_{arch}")(functools.partial(build_model, arch, dataset))


def get_args_parser(references):
    """The references' parser, plus this example's ``--references`` and BOP split names."""
    parser = references.get_args_parser()
    parser.add_argument("--references", default=os.environ.get(REFERENCES_ENV),
                        help=f"torchvision's references/detection folder (default: ${REFERENCES_ENV})")  # fmt: skip
    parser.add_argument("--train-split", default="train_synt", help="the BOP split trained on (COCO's train)")
    parser.add_argument("--val-split", default="test_synt", help="the BOP split evaluated on (COCO's val)")
    return parser


def main(argv=None):
    locate = argparse.ArgumentParser(add_help=False)
    locate.add_argument("--references", default=os.environ.get(REFERENCES_ENV))
    known, _ = locate.parse_known_args(argv)
    if known.references is None:
        sys.exit(f"error: pass --references (or set ${REFERENCES_ENV}) to torchvision's references/detection folder")
    references = import_references(known.references)
    parser = get_args_parser(references)
    args = parser.parse_args(argv)
    models = [f"bop_{arch}" for arch in ARCHS]
    if args.model not in models:
        parser.error(f"--model must be one of {models} (Uni6D for the BOP dataset's objects), got {args.model!r}")

    register_builders(BOPDataset(args.data_path, args.train_split))
    references.get_dataset = functools.partial(get_dataset, references=references)
    if not args.use_v2:
        print("the references' v1 presets take PIL images: using uni6d_tv.transforms.Uni6DPresetTrain / "
              "Uni6DPresetEval, not --data-augmentation (pass --use-v2 for the references' own presets)")  # fmt: skip
    # the references save their argparse.Namespace in each checkpoint and read it back with
    # torch.load(..., weights_only=True) on --resume, which refuses that class unless allowed
    with torch.serialization.safe_globals([argparse.Namespace]):
        references.main(args)


if __name__ == "__main__":
    main()
