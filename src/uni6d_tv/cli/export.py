"""``uni6d export``: a checkpoint as an ONNX file, checked against the eager model (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

from .common import add_command_parser, add_dataset_arguments, output_folder, positive_int

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d export --checkpoint runs/r18/last.pt --format onnx --out uni6d.onnx
  uni6d export --checkpoint runs/r18/last.pt --format onnx --out uni6d.onnx --data data/synth --split test

Traces the model on a synthetic --size frame and writes one graph for frames of any size:
input "frame" [8, H, W] (an encode_rgbd frame), outputs boxes, labels, scores, masks,
rotations, translations, quaternions (and obj_coords if the model returns them), each with a
dynamic number of detections. Thresholds and resize sizes are those of the checkpoint.
It then runs the file in onnxruntime and the model eagerly on one frame of another size (the
first image of --data, else a synthetic frame) and prints the largest difference per output.
A synthetic frame may give no detections with a trained model: use --data to compare poses.
Needs the export extra: pip install uni6d-tv[export].
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``export`` command to ``uni6d``'s sub-parsers."""
    parser = add_command_parser(
        subparsers,
        "export",
        help="export a checkpoint to ONNX and check it against the eager model",
        description="Export a Uni6D checkpoint's inference path to ONNX (dynamic frame size and detection count).",
        examples=_EXAMPLES,
    )
    parser.add_argument("--checkpoint", metavar="CKPT", required=True, help="a checkpoint written by `uni6d train`")
    parser.add_argument("--format", choices=("onnx",), default="onnx", help="the export format (onnx)")
    parser.add_argument("--out", metavar="FILE", required=True, help="the file to write, e.g. uni6d.onnx")
    parser.add_argument("--size", type=positive_int, nargs=2, metavar=("H", "W"), default=(480, 640),
                        help="height and width of the synthetic frame traced (default 480 640)")
    parser.add_argument("--opset", type=positive_int, default=17, help="ONNX opset version (default 17)")
    parser.add_argument("--atol", type=float, default=1e-2,
                        help="fail (status 1) when an output differs from eager by more (default 1e-2)")
    data = parser.add_argument_group("the frame compared: the first image of --data (default a synthetic frame)")
    add_dataset_arguments(data, split="test", required=False)
    parser.set_defaults(func=run)
    return parser


def _synthetic_frame(height: int, width: int, seed: int):
    """A textured plane about 1 m away, tilted, seen by a pinhole camera of focal length ``width``."""
    import torch

    from ..frame import encode_rgbd

    generator = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (3, height, width), dtype=torch.uint8, generator=generator)
    rows = torch.arange(height, dtype=torch.float32)[:, None].expand(height, width)
    depth = 0.8 + 0.4 * rows / height
    K = [[float(width), 0.0, (width - 1) / 2], [0.0, float(width), (height - 1) / 2], [0.0, 0.0, 1.0]]
    return encode_rgbd(rgb, depth, K)


def run(args: argparse.Namespace) -> int:
    """Export as the parsed arguments say; print the largest difference to eager."""
    from ..export import compare_onnx, export_onnx
    from ..engine.checkpoint import load_model
    from .common import open_dataset

    try:
        import onnx  # noqa: F401 - torch.onnx.export needs it
    except ImportError as exc:
        raise ImportError("uni6d export --format onnx needs onnx and onnxruntime: pip install uni6d-tv[export]") from exc
    out = Path(args.out).expanduser()
    output_folder(str(out.parent), what="folder of the export file (--out)")
    height, width = args.size
    if args.data is not None:
        dataset = open_dataset(args.data, args.split, dataset_format=args.dataset_format, models_dir=args.models_dir)
        check_frame, check_what = dataset[0][0], f"the first image of {args.data} {args.split}"
    else:
        check_frame = _synthetic_frame(height * 3 // 4, width * 3 // 4, seed=1)
        check_what = "a synthetic frame"
    model, spec, _ = load_model(args.checkpoint, arch_prefix="uni6d")
    with warnings.catch_warnings():
        # torch's and torchvision's notes on their own tracing paths (stock Mask R-CNN prints
        # them too); the comparison below is what checks the file
        warnings.filterwarnings("ignore", module=r"(torch|torchvision)(\.|$)")
        export_onnx(model, out, example_frame=_synthetic_frame(height, width, seed=0), opset_version=args.opset)
    differences = compare_onnx(out, model, check_frame)
    largest = max(differences, key=differences.get)
    frame_size = "x".join(str(s) for s in check_frame.shape[-2:])
    print(f"uni6d export: {spec.arch} traced at {height}x{width}, written to {out}")
    print(f"  onnxruntime vs eager on {check_what} ({frame_size}):")
    for name, difference in differences.items():
        print(f"    {name:<13} max |difference| {difference:.3g}")
    print(f"  largest difference: {differences[largest]:.3g} ({largest})")
    if differences[largest] > args.atol:
        print(f"uni6d export: error: {largest} differs from eager by {differences[largest]:.3g} > --atol {args.atol:g}")
        return 1
    return 0
