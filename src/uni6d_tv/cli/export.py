"""``uni6d export``: a checkpoint as an ONNX file, checked against the eager model (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, List, Tuple

from .common import add_command_parser, add_dataset_arguments, finite_float, output_folder, positive_int

if TYPE_CHECKING:
    import torch

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d export --checkpoint runs/r18/last.pt --format onnx --out uni6d.onnx
  uni6d export --checkpoint runs/r18/last.pt --format onnx --out uni6d.onnx --data data/synth --split test
  uni6d export --checkpoint runs/r18/last.pt --out uni6d.onnx --size 720 1280 --overwrite

Traces the model on a synthetic --size frame and builds one graph for frames of any size:
input "frame" [8, H, W] (an encode_rgbd frame), outputs boxes, labels, scores, masks,
rotations, translations, quaternions (the RT head's pose), rotations_abc, translations_abc,
pose_fallback_abc (the abc fit's pose) and obj_coords if the model returns them, each with a
dynamic number of detections. Thresholds and resize sizes are those of the checkpoint.
It then runs the graph in onnxruntime and the model eagerly on a synthetic frame at --size
(your frames' size), on one of another size, and on the first image of --data when given,
and prints the largest difference per output. --out is written only when every output is
within its tolerance; an existing --out is replaced only with --overwrite. A synthetic frame
may give no detections with a trained model (a warning says so): use --data to compare poses.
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
    parser.add_argument("--atol", type=finite_float, default=None,
                        help="one tolerance for every output instead of the defaults (boxes 0.5 px, labels and "
                             "fallbacks 0, scores 1e-3, masks 1e-2, rotation and quaternion entries 1e-3, "
                             "translations 5e-4 m): an output differing from eager by more fails the export (status 1)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing --out file (never the checkpoint itself)")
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


def _check_frames(args: argparse.Namespace) -> List[Tuple[str, "torch.Tensor"]]:
    """The frames the export is checked on, each with what it is: a synthetic frame at --size,
    one at an inexact scale of it, and the first image of --data when given."""
    from .common import open_dataset

    height, width = args.size
    frames = [
        (f"a synthetic frame at --size ({height}x{width})", _synthetic_frame(height, width, seed=1)),
        # a size whose resize scale is no ratio of small integers: the case where a runtime's own
        # nearest-neighbour rounding would pick other pixels than eager
        ("a synthetic frame of another size", _synthetic_frame(height * 3 // 4 + 1, width * 3 // 4 + 1, seed=2)),
    ]
    if args.data is not None:
        dataset = open_dataset(args.data, args.split, dataset_format=args.dataset_format, models_dir=args.models_dir)
        frames.append((f"the first image of {args.data} {args.split}", dataset[0][0]))
    return frames


def _refuse_to_replace(out: Path, checkpoint: Path, *, overwrite: bool) -> None:
    """Refuse an ``--out`` that is the checkpoint, or any existing file without ``--overwrite``."""
    if out.exists() and checkpoint.exists() and os.path.samefile(out, checkpoint):
        raise ValueError(f"--out {out} is the checkpoint being exported: choose another file")
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder: expected the .onnx file to write")
    if out.exists() and not overwrite:
        raise FileExistsError(f"--out {out} exists: pass --overwrite to replace it, or choose another file")


def run(args: argparse.Namespace) -> int:
    """Export as the parsed arguments say; replace ``--out`` only when every check passes."""
    from .._temporary_files import mkstemp_like_open
    from ..engine.checkpoint import load_model
    from ..export import EXPORT_TOLERANCES, compare_onnx, export_onnx

    try:
        import onnx  # noqa: F401 - torch.onnx.export needs it
    except ImportError as exc:
        raise ImportError("uni6d export --format onnx needs onnx and onnxruntime: pip install uni6d-tv[export]") from exc
    if args.atol is not None and args.atol < 0:
        raise ValueError(f"--atol must be a tolerance >= 0, got {args.atol:g}")
    out = Path(args.out).expanduser()
    _refuse_to_replace(out, Path(args.checkpoint).expanduser(), overwrite=args.overwrite)
    output_folder(str(out.parent), what="folder of the export file (--out)")
    frames = _check_frames(args)
    model, spec, _ = load_model(args.checkpoint, arch_prefix="uni6d")
    height, width = args.size
    # written beside --out and renamed onto it only once the checks pass: a failed export
    # leaves no file and the old one as it was
    descriptor, temporary = mkstemp_like_open(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp")
    os.close(descriptor)
    try:
        with warnings.catch_warnings():
            # torch's and torchvision's notes on their own tracing paths (stock Mask R-CNN prints
            # them too); the comparison below is what checks the file
            warnings.filterwarnings("ignore", module=r"(torch|torchvision)(\.|$)")
            export_onnx(model, temporary, example_frame=_synthetic_frame(height, width, seed=0), opset_version=args.opset)
        print(f"uni6d export: {spec.arch} traced at {height}x{width}")
        failures = []
        for what, frame in frames:
            differences = compare_onnx(temporary, model, frame)
            frame_size = "x".join(str(s) for s in frame.shape[-2:])
            print(f"  onnxruntime vs eager on {what} ({frame_size}):")
            for name, difference in differences.items():
                tolerance = EXPORT_TOLERANCES[name] if args.atol is None else args.atol
                flag = "" if difference <= tolerance else "  > tolerance"
                print(f"    {name:<13} max |difference| {difference:.3g} (tolerance {tolerance:g}){flag}")
                if flag:
                    failures.append(f"{name} on {what} differs from eager by {difference:.3g} > {tolerance:g}")
        if failures:
            print(f"uni6d export: error: {'; '.join(failures)}; {out} was not written")
            return 1
        os.replace(temporary, out)
    finally:
        if os.path.exists(temporary):
            os.unlink(temporary)
    print(f"uni6d export: checked, written to {out}")
    return 0
