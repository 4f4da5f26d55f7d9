"""``uni6d check``: does a dataset's ground truth agree with its depth, masks and models (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import DATASET_FORMATS, add_command_parser, output_folder, positive_int

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d check data/my_captures --split test
  uni6d check YCB_Video_Dataset --dataset-format ycbv --split keyframe --max-images 50 --overlays check_overlays
  uni6d check ycbv/real_frames --dataset-format ycbv --models ycbv/models

For each annotated instance: the median distance of its back-projected masked depth to the
posed model surface (a few mm on real sensor data), the IoU of its mask with the silhouette
rendered from its pose, the masked depth over the pose's t_z (1 in consistent units) and the
model's diameter over the masked points' extent. It flags depth or model units off (mm
against m), poses more than 1 cm from the depth or with a silhouette IoU under 0.5, and
frames where every instance fails (a wrong K, or depth not registered to colour), and exits
with status 1 if anything is flagged. --overlays draws each frame's ground truth (masks,
boxes, posed 3D boxes).
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``check`` command to ``uni6d``'s sub-parsers."""
    parser = add_command_parser(
        subparsers,
        "check",
        help="check a dataset's poses, masks, K and units against its depth and models",
        description="Check a BOP or YCB-Video dataset's ground truth against its own depth, masks and models.",
        examples=_EXAMPLES,
    )
    parser.add_argument("data", metavar="DATA", help="a BOP dataset folder, a YCB-Video folder, or a folder of YCB-Video frames")
    parser.add_argument("--dataset-format", choices=DATASET_FORMATS, default="bop", help="bop (default) or ycbv")
    parser.add_argument("--split", default=None,
                        help="BOP split folder (default: test if there, else the only one) or YCB-Video image set "
                             "(default: the frames in DATA itself)")  # fmt: skip
    parser.add_argument("--models", metavar="DIR", default=None,
                        help="the models folder (default DATA/models)")
    parser.add_argument("--max-images", type=positive_int, metavar="N", help="only the first N images")
    parser.add_argument("--overlays", metavar="DIR", help="draw each checked frame's ground truth here")
    parser.set_defaults(func=run)
    return parser


def _open(args: argparse.Namespace):
    from ..datasets import BOPDataset, YCBVideoDataset, load_bop_models, load_ycbv_models
    from .common import choose_split

    root = Path(args.data).expanduser()
    if not root.is_dir():
        raise FileNotFoundError(f"dataset folder {root} does not exist")
    models = Path(args.models).expanduser() if args.models else root / "models"
    if not models.is_dir():
        raise FileNotFoundError(f"models folder {models} does not exist: pass --models DIR")
    if args.dataset_format == "ycbv":
        models = load_ycbv_models(models, meshes=True, num_points=64)
        return YCBVideoDataset(root, image_set=args.split, models=models, check_units=False)
    split = args.split if args.split is not None else choose_split(str(root), "bop", command="check")
    return BOPDataset(root, split, models=load_bop_models(models, num_points=64), check_units=False)


def run(args: argparse.Namespace) -> int:
    """Check as the parsed arguments say; status 1 if anything is flagged."""
    from ..datasets.checks import check_dataset

    overlays = output_folder(args.overlays, what="overlay folder (--overlays)") if args.overlays else None
    dataset = _open(args)
    if len(dataset) == 0:
        raise ValueError(f"{args.data} holds no frames to check")
    report = check_dataset(dataset, max_images=args.max_images)
    print(f"uni6d check: {args.data} ({args.dataset_format})")
    print(report.to_text(), end="")
    if overlays is not None:
        _draw_overlays(dataset, report, overlays)
        print(f"  overlays: {overlays}/")
    return 0 if report.passed else 1


def _draw_overlays(dataset, report, folder: Path) -> None:
    """Each checked frame's ground truth, titled with its flags."""
    import torch

    from ..overlay import draw_frame_poses, save_png, titled_panel

    folder.mkdir(parents=True, exist_ok=True)
    names = list(dict.fromkeys(i.image for i in report.instances))
    points = {label: dataset.models[obj_id].points for obj_id, label in dataset.label_map.items()}
    for index, name in zip(range(report.images), names):
        frame, target = dataset[index]
        truth = {**target, "scores": torch.ones(len(target["labels"])), "masks": target["masks"][:, None].float()}
        flagged = sum(bool(i.flags) for i in report.instances if i.image == name) + (name in report.frame_flags)
        picture = draw_frame_poses(frame, truth, object_points=points, class_names=dataset.classes.names, show_scores=False)
        title = f"{name}: ground truth, " + (f"{flagged} flagged" if flagged else "nothing flagged")
        save_png(titled_panel(picture, title), folder / f"{name.replace('/', '_')}.png")
