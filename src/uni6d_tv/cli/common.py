"""What the ``uni6d`` commands share: sub-parsers, argument types, datasets, output folders, devices."""

from __future__ import annotations

import argparse
import inspect
import json
import math
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any, Dict, Mapping, Optional

if TYPE_CHECKING:
    import torch

__all__ = [
    "DATASET_FORMATS",
    "add_command_parser",
    "positive_int",
    "finite_float",
    "json_object",
    "docstring_args",
    "add_dataset_arguments",
    "open_dataset",
    "output_folder",
    "resolve_device",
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


def finite_float(text: str) -> float:
    """A finite number (not nan or inf); an argparse type."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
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


def docstring_args(obj: Any) -> Dict[str, str]:
    """The ``Args:`` section of ``obj``'s docstring as ``{name: description}``, in plain text.

    An entry is a line ``name (type): text`` with its more indented continuation lines; RST
    markup (````code````, ``:class:`X```) is reduced to its text, so that a class's docstring
    can be the help of the options made from its fields.
    """
    doc = inspect.getdoc(obj) or ""
    lines = doc.split("\n")
    try:
        start = lines.index("Args:") + 1
    except ValueError:
        return {}
    entries: Dict[str, str] = {}
    name = None
    for line in lines[start:]:
        if line and not line.startswith(" "):  # the next section
            break
        entry = re.match(r"^    (\w+) \([^)]*\):\s*(.*)$", line)
        if entry:
            name = entry.group(1)
            entries[name] = entry.group(2)
        elif name is not None and line.strip():
            entries[name] += " " + line.strip()
    return {key: _plain_text(text) for key, text in entries.items()}


def _plain_text(text: str) -> str:
    text = re.sub(r":\w+:`~?([^`]+)`", lambda m: m.group(1).rsplit(".", 1)[-1], text)
    return text.replace("``", "")


def pose_source(text: str) -> str:
    """argparse type of ``--pose-source``: one of :data:`uni6d_tv.models.POSE_SOURCES`.

    The list is read when a value is parsed, not when the parser is built, so that building
    the ``uni6d`` parser imports no torch.
    """
    from ..models.pose_sources import POSE_SOURCES

    if text not in POSE_SOURCES:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(POSE_SOURCES)}, got {text!r}")
    return text


class _PoseSourceList:
    """The pose sources with what each does, as ``--pose-source``'s help shows them.

    Read only when the help is shown: the descriptions live with the sources, whose module
    imports torch, and building the parser must not.
    """

    def __str__(self) -> str:
        from ..models.pose_sources import describe_pose_sources

        return describe_pose_sources()


def add_pose_source_argument(parser: argparse.ArgumentParser) -> None:
    """``--pose-source``: where the model's poses come from (default: the checkpoint model's)."""
    action = parser.add_argument(
        "--pose-source",
        type=pose_source,
        default=None,
        metavar="SOURCE",
        help="where the poses come from: %(sources)s; default the model's",
    )
    action.sources = _PoseSourceList()


def add_dataset_arguments(parser: argparse.ArgumentParser, *, split: Optional[str], required: bool = True) -> None:
    """``--data``, ``--split``, ``--dataset-format``, ``--models-dir`` and ``--skip-bad-frames``.

    ``split=None`` leaves ``--split`` to :func:`choose_split` when it is not given.
    """
    parser.add_argument("--data", metavar="DIR", required=required,
                        help="dataset root: a BOP folder (with models/ and split folders) or YCB_Video_Dataset")
    default = f"default {split}" if split is not None else "default: test if the dataset has it, else what it has"
    parser.add_argument("--split", default=split, help=f"BOP split folder, or YCB-Video image set ({default})")
    parser.add_argument("--dataset-format", choices=DATASET_FORMATS, default="bop",
                        help="bop (default; also what `uni6d synth` writes) or ycbv (YCB-Video's own layout)")
    parser.add_argument("--models-dir", default="models",
                        help="BOP models folder inside --data: models (default) or models_eval")  # fmt: skip
    parser.add_argument("--skip-bad-frames", action="store_true", default=False,
                        help="skip (with a warning, and count) frames that cannot be loaded instead of stopping")


def open_dataset(
    root: str,
    split: str,
    *,
    dataset_format: str = "bop",
    models_dir: str = "models",
    label_map: Optional[Mapping[int, int]] = None,
    targets_file: Optional[str] = None,
    skip_bad_frames: bool = False,
    what: str = "dataset",
):
    """A ``BOPDataset`` or ``YCBVideoDataset``, refusing a missing folder or an empty split.

    ``skip_bad_frames`` is the datasets' option of that name: bad frames become ``None``.

    Raises:
        FileNotFoundError: the folder (or a file the loader needs) is missing.
        ValueError: the split has no images, or its files are malformed.
    """
    from ..datasets import BOPDataset, YCBVideoDataset

    path = Path(root).expanduser()
    if not path.is_dir():
        state = "is a file, not a folder" if path.exists() else "does not exist"
        raise FileNotFoundError(f"{what} folder {path} {state}")
    if dataset_format == "bop":
        dataset = BOPDataset(
            path, split, models_dir=models_dir, label_map=label_map, targets_file=targets_file,
            skip_bad_frames=skip_bad_frames,
        )  # fmt: skip
    elif dataset_format == "ycbv":
        if targets_file is not None:
            raise ValueError("a BOP test-target list (--targets-file) needs --dataset-format bop")
        dataset = YCBVideoDataset(path, image_set=split, skip_bad_frames=skip_bad_frames)
    else:
        raise ValueError(f"dataset format must be one of {DATASET_FORMATS}, got {dataset_format!r}")
    if len(dataset) == 0:
        raise ValueError(f"{what} {path} split {split!r} is empty: expected at least one image")
    return dataset


# the splits an evaluation prefers, best first, when none is named
_EVALUATION_SPLITS = ("test", "keyframe", "val")


def choose_split(root: str, dataset_format: str, *, command: str, option: str = "--split") -> str:
    """The split to evaluate when ``--split`` is not given: ``test`` where the dataset has it.

    Otherwise the first of ``test*``, ``keyframe``, ``val*``, or the only split there is; the
    choice is printed, as the command's ``option``. Splits are BOP split folders (holding scene
    folders) or YCB-Video image sets (``image_sets/*.txt``).

    Raises:
        FileNotFoundError: no dataset folder, or one without any split.
        ValueError: several splits and none of them preferred: the message lists them.
    """
    path = Path(root).expanduser()
    if not path.is_dir():
        state = "is a file, not a folder" if path.exists() else "does not exist"
        raise FileNotFoundError(f"dataset folder {path} {state}")
    if dataset_format == "ycbv":
        splits = sorted(p.stem for p in (path / "image_sets").glob("*.txt") if p.stem != "classes")
    else:
        splits = sorted(
            p.name for p in path.iterdir() if p.is_dir() and any(s.is_dir() and s.name.isdigit() for s in p.iterdir())
        )
    if not splits:
        expected = "image_sets/*.txt" if dataset_format == "ycbv" else "folders of scene folders"
        raise FileNotFoundError(f"dataset folder {path} holds no split (expected {expected})")
    if "test" in splits:
        return "test"
    preferred = [s for name in _EVALUATION_SPLITS for s in splits if s.startswith(name)]
    if not preferred and len(splits) > 1:
        raise ValueError(f"{path} has no test split: choose one of {splits} with {option}")
    chosen = (preferred or splits)[0]
    print(f"uni6d {command}: {path} has no 'test' split; using {option} {chosen} (it has {splits})")
    return chosen


def output_folder(path: str, *, what: str = "output folder") -> Path:
    """Check (creating nothing) that ``path`` can be written; a user-facing ValueError if not."""
    from ..engine.checkpoint import check_writable_dir

    try:
        return check_writable_dir(path, what=what)
    except (PermissionError, NotADirectoryError) as exc:
        raise ValueError(str(exc)) from exc


def resolve_device(name: str) -> torch.device:
    """``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or ``"cuda:N"``."""
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {name} but CUDA is not available; use --device cpu or auto")
    return device
