"""``uni6d predict``: poses and overlay pictures from RGB-D images or a dataset (see :func:`add_parser`)."""

from __future__ import annotations

import argparse

from .common import DATASET_FORMATS, add_command_parser, add_pose_source_argument, finite_float, output_folder, resolve_device

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d predict --checkpoint runs/r18/last.pt --rgb color.png --depth depth.png --K 615.1,615.3,320.5,240.2 \\
      --depth-scale 0.001 --out preds
  uni6d predict --checkpoint runs/r18/last.pt --rgb a.png b.png --depth a_d.png b_d.png --K camera.json \\
      --depth-scale 0.001 --out preds --format csv
  uni6d predict --checkpoint runs/r18/last.pt --data data/synth --split test --max-images 10 --out preds

Writes <out>/predictions.json (or .csv): per detection the image, label, class, score, box
[x1, y1, x2, y2] (pixels), R (object to camera), t (metres) and quaternion (w, x, y, z); and
<out>/overlays/<image>.png with each detection's mask, box and projected 3D box (or points).
--K takes fx,fy,cx,cy or a JSON file (a 3x3 matrix, BOP's cam_K, or fx/fy/cx/cy keys).
--depth-scale is metres per depth unit: 0.001 for millimetre PNGs, 0.0001 for YCB-Video.
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``predict`` command to ``uni6d``'s sub-parsers."""
    parser = add_command_parser(
        subparsers,
        "predict",
        help="predict 6D poses on RGB-D images or a dataset; write JSON/CSV and overlays",
        description="Run a trained Uni6D checkpoint on RGB-D images.",
        examples=_EXAMPLES,
    )
    parser.add_argument("--checkpoint", metavar="CKPT", required=True, help="a checkpoint written by `uni6d train`")
    parser.add_argument("--out", metavar="DIR", required=True, help="folder for predictions and overlays")
    images = parser.add_argument_group("RGB-D images")
    images.add_argument("--rgb", nargs="+", metavar="PNG", help="colour images")
    images.add_argument("--depth", nargs="+", metavar="PNG", help="registered depth images, one per --rgb")
    images.add_argument("--K", metavar="fx,fy,cx,cy|JSON", help="intrinsics of the images")
    images.add_argument("--depth-scale", type=float, metavar="S",
                        help="metres per depth unit of integer depth images (0.001 for mm)")
    data = parser.add_argument_group("or a dataset")
    data.add_argument("--data", metavar="DIR", help="a BOP (or YCB-Video) dataset root")
    data.add_argument("--split", help="split / image set (default: test if the dataset has it, else what it has)")
    data.add_argument("--dataset-format", choices=DATASET_FORMATS, default="bop")
    data.add_argument("--models-dir", default="models", help="BOP models folder (default models)")
    data.add_argument("--max-images", type=int, metavar="N", help="only the first N images")
    parser.add_argument("--format", choices=("json", "csv"), default="json", help="predictions file format")
    parser.add_argument("--score-threshold", type=finite_float, default=0.5,
                        help="keep detections scoring at least this")
    parser.add_argument("--overlay", choices=("box", "points", "none"), default="box",
                        help="draw each pose as its 3D box (default), its projected model points, or no overlays")
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda or cuda:N")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_pose_source_argument(parser)
    parser.set_defaults(func=run)
    return parser


def _inputs(args: argparse.Namespace):
    """``(name, frame, K or None)`` triples, checked before anything runs."""
    from pathlib import Path

    from .common import choose_split, open_dataset
    from ..datasets.files import describe_missing
    from ..engine.predict import parse_intrinsics, read_rgbd

    if (args.rgb is None) == (args.data is None):
        raise ValueError("give either --rgb/--depth/--K images or --data, not both and not neither")
    if args.data is not None:
        split = args.split if args.split is not None else choose_split(args.data, args.dataset_format, command="predict")
        dataset = open_dataset(args.data, split, dataset_format=args.dataset_format, models_dir=args.models_dir)
        count = len(dataset) if args.max_images is None else min(args.max_images, len(dataset))
        keys = getattr(dataset, "image_keys", None)
        names = [f"{keys[n][0]:06d}_{keys[n][1]:06d}" if keys else f"{n:06d}" for n in range(count)]
        _refuse_writing_over_inputs(args, names)
        return ((names[n], dataset[n][0], None) for n in range(count)), count
    if args.depth is None or len(args.depth) != len(args.rgb):
        raise ValueError(f"--depth needs one image per --rgb image ({len(args.rgb)}), got {len(args.depth or [])}")
    if args.K is None:
        raise ValueError("--rgb images need their intrinsics: --K fx,fy,cx,cy or --K camera.json")
    K = parse_intrinsics(args.K)
    for rgb, depth in zip(args.rgb, args.depth):
        for path, what in ((rgb, "--rgb image"), (depth, "--depth image")):
            if not Path(path).is_file():
                raise FileNotFoundError(describe_missing(path, what))
    names = _image_names(args.rgb)
    _refuse_writing_over_inputs(args, names)
    # read (and so check) every image before anything is written
    frames = [
        (name, read_rgbd(rgb, depth, K, depth_scale=args.depth_scale), K)
        for name, rgb, depth in zip(names, args.rgb, args.depth)
    ]
    return frames, len(frames)


def _refuse_writing_over_inputs(args: argparse.Namespace, names) -> None:
    """Refuse a run whose predictions file or an overlay would be one of its input files."""
    import os
    from pathlib import Path

    out = Path(args.out)
    outputs = {"the predictions file": out / f"predictions.{args.format}"}
    if args.overlay != "none":
        outputs.update({f"the overlay of image {name}": out / "overlays" / f"{name}.png" for name in names})
    inputs = [("--checkpoint", args.checkpoint), ("--K", args.K)]
    inputs += [("--rgb", path) for path in args.rgb or ()] + [("--depth", path) for path in args.depth or ()]
    for option, path in inputs:
        if path is None or not Path(path).is_file():
            continue
        for what, output in outputs.items():
            if output.resolve() == Path(path).resolve() or (output.exists() and os.path.samefile(output, path)):
                raise ValueError(
                    f"{what} would be written over the input {option} {path}: choose another --out, or move the "
                    "input out of it"
                )


def _image_names(paths) -> list:
    """A distinct record and overlay name per image: its file stem, or, where stems repeat, its
    path below the images' common folder (``a/x.png``, ``b/x.png`` -> ``a_x``, ``b_x``)."""
    import os
    from pathlib import Path

    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    resolved = [Path(p).resolve() for p in paths]
    repeated = sorted({str(p) for p in resolved if resolved.count(p) > 1})
    if repeated:
        raise ValueError(f"--rgb lists {repeated} more than once")
    common = Path(os.path.commonpath(resolved))
    names = ["_".join(p.relative_to(common).with_suffix("").parts) for p in resolved]
    if len(set(names)) != len(names):
        raise ValueError(f"--rgb images {list(paths)} have no distinct names for their records and overlays")
    return names


def _count(number: int, noun: str) -> str:
    """``"1 detection"``, ``"3 detections"``."""
    return f"{number} {noun}{'' if number == 1 else 's'}"


def run(args: argparse.Namespace) -> int:
    """Predict as the parsed arguments say."""
    from tqdm.auto import tqdm

    from ..engine.checkpoint import load_model
    from ..overlay import caption_font_size, draw_frame_poses, legend_bar, save_png, title_font_size, titled_panel
    from ..engine.predict import detection_records, predict, write_predictions

    out = output_folder(args.out, what="prediction output folder (--out)")
    if args.max_images is not None and args.max_images < 1:
        raise ValueError(f"--max-images must be positive, got {args.max_images}")
    device = resolve_device(args.device)
    inputs, count = _inputs(args)
    model, spec, checkpoint = load_model(args.checkpoint, arch_prefix="uni6d")
    metadata = checkpoint.get("metadata") or {}
    class_names, obj_ids = metadata.get("class_names"), metadata.get("obj_ids")

    overlays = out / "overlays"
    records = []
    for name, frame, K in tqdm(inputs, total=count, desc="predict", disable=args.no_progress, dynamic_ncols=True):
        (prediction,) = predict(model, [frame], device=device, pose_source=args.pose_source)
        records += detection_records(
            prediction, image=name, class_names=class_names, obj_ids=obj_ids, score_threshold=args.score_threshold
        )
        if args.overlay != "none":
            picture = draw_frame_poses(
                frame,
                prediction,
                K=K,
                object_points=model.object_points,
                style=args.overlay,
                class_names=class_names,
                score_threshold=args.score_threshold,
            )
            shown = prediction["labels"][prediction["scores"] >= args.score_threshold].tolist()
            title = f"{name}: poses {model.pose_source}, score >= {args.score_threshold:g}"
            # the title shrinks to the picture's width (small frames), down to a legible size
            size = title_font_size(title, picture.shape[-1], largest=round(1.25 * caption_font_size(picture.shape[-2])))
            picture = titled_panel(picture, title, font_size=size)
            picture = legend_bar(picture, sorted(set(shown)), class_names=class_names)
            overlays.mkdir(parents=True, exist_ok=True)
            save_png(picture, overlays / f"{name}.png")
    out.mkdir(parents=True, exist_ok=True)
    path = write_predictions(records, out / f"predictions.{args.format}", format=args.format)
    print(f"uni6d predict: {_count(len(records), 'detection')} (score >= {args.score_threshold:g}) "
          f"in {_count(count, 'image')}")  # fmt: skip
    print(f"  predictions: {path}")
    if args.overlay != "none":
        print(f"  overlays:    {overlays}/")
    return 0
