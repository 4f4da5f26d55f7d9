"""What the ``uni6d`` commands share: sub-parsers, argument types, datasets, output folders, devices."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import torch

from .checkpoint import check_writable_dir

__all__ = [
    "DATASET_FORMATS",
    "add_command_parser",
    "positive_int",
    "json_object",
    "add_dataset_arguments",
    "open_dataset",
    "output_folder",
    "resolve_device",
    "labels_of",
]

DATASET_FORMATS = ("bop", "ycbv")


def add_command_parser(subparsers, name: str, *, help: str, description: str, examples: str, **kwargs):
    """Add the ``uni6d <name>`` sub-parser, with ``examples`` as its epilog, printed as written.

    Args:
        subparsers: what ``ArgumentParser.add_subparsers`` returned.
        name (str): the command.
        help (str): its line in ``uni6d --help``.
        description (str): the first paragraph of ``uni6d <name> --help``.
        examples (str): the text after the options: example command lines and what they write.
        **kwargs: more ``add_parser`` arguments.

    Returns:
        ArgumentParser: the command's parser.
    """
    return subparsers.add_parser(
        name,
        help=help,
        description=description,
        epilog=examples,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        **kwargs,
    )


def positive_int(text: str) -> int:
    """An integer >= 1; an argparse type."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def json_object(text: str, option: str, *, expected: str = "a JSON object") -> Dict[str, Any]:
    """The JSON object that the value ``text`` of ``option`` holds.

    Raises:
        ValueError: naming ``option``, when ``text`` is not JSON or not ``expected``.
    """
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{option} is not valid JSON: {exc}") from exc
    if not isinstance(value, dict):
        raise ValueError(f"{option} must be {expected}, got {text!r}")
    return value


def add_pose_source_argument(parser: argparse.ArgumentParser) -> None:
    """``--pose-source``: where the model's poses come from (default: the checkpoint model's)."""
    from ..pose import POSE_SOURCES

    parser.add_argument(
        "--pose-source",
        choices=POSE_SOURCES,
        default=None,
        help="where the poses come from: rt (the RT head, no post-processing), abc (rigid fit to the abc head's "
        "object coordinates), rt+icp / abc+icp (refined by ICP against the depth), auto (per detection the one "
        "that agrees best with the depth); default the model's",
    )


def add_dataset_arguments(parser: argparse.ArgumentParser, *, split: str, required: bool = True) -> None:
    """``--data``, ``--split``, ``--dataset-format`` and ``--models-dir``."""
    parser.add_argument("--data", metavar="DIR", required=required,
                        help="dataset root: a BOP folder (with models/ and split folders) or YCB_Video_Dataset")
    parser.add_argument("--split", default=split,
                        help=f"BOP split folder, or YCB-Video image set (default {split})")
    parser.add_argument("--dataset-format", choices=DATASET_FORMATS, default="bop",
                        help="bop (default; also what `uni6d synth` writes) or ycbv (YCB-Video's own layout)")
    parser.add_argument("--models-dir", default="models",
                        help="BOP models folder inside --data: models (default) or models_eval")  # fmt: skip


def open_dataset(
    root: str,
    split: str,
    *,
    dataset_format: str = "bop",
    models_dir: str = "models",
    label_map: Optional[Mapping[int, int]] = None,
    targets_file: Optional[str] = None,
    what: str = "dataset",
):
    """A ``BOPDataset`` or ``YCBVideoDataset``, refusing a missing folder or an empty split.

    Raises:
        FileNotFoundError: the folder (or a file the loader needs) is missing.
        ValueError: the split has no images, or its files are malformed.
    """
    from ..datasets import BOPDataset, YCBVideoDataset

    path = Path(root).expanduser()
    if not path.is_dir():
        raise FileNotFoundError(f"{what} folder {path} does not exist")
    if dataset_format == "bop":
        dataset = BOPDataset(path, split, models_dir=models_dir, label_map=label_map, targets_file=targets_file)
    elif dataset_format == "ycbv":
        if targets_file is not None:
            raise ValueError("a BOP test-target list (--targets-file) needs --dataset-format bop")
        dataset = YCBVideoDataset(path, image_set=split)
    else:
        raise ValueError(f"dataset format must be one of {DATASET_FORMATS}, got {dataset_format!r}")
    if len(dataset) == 0:
        raise ValueError(f"{what} {path} split {split!r} is empty: expected at least one image")
    return dataset


def labels_of(dataset) -> Dict[str, Any]:
    """Class names and object ids by label, for checkpoints and outputs."""
    models = getattr(dataset, "models", None)
    if models is None:
        raise ValueError(f"{type(dataset).__name__} has no object models; pose training and evaluation need them")
    label_map = {int(k): int(v) for k, v in dataset.label_map.items() if k in models}
    return {
        "class_names": {label: models[obj_id].name for obj_id, label in label_map.items()},
        "obj_ids": {label: obj_id for obj_id, label in label_map.items()},
    }


def output_folder(path: str, *, what: str = "output folder") -> Path:
    """Check (creating nothing) that ``path`` can be written; a user-facing ValueError if not."""
    try:
        return check_writable_dir(path, what=what)
    except (PermissionError, NotADirectoryError) as exc:
        raise ValueError(str(exc)) from exc


def resolve_device(name: str) -> torch.device:
    """``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name} but CUDA is not available; use --device cpu or auto")
    return device
