"""``uni6d eval``: score a checkpoint on a dataset (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from .cli_common import (
    add_command_parser,
    add_dataset_arguments,
    add_pose_source_argument,
    open_dataset,
    output_folder,
    resolve_device,
)

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d eval --data data/synth --split test --checkpoint runs/r18/last.pt --out runs/r18/eval
  uni6d eval --data bop/ycbv --split test --targets-file test_targets_bop19.json \\
      --checkpoint runs/ycbv/last.pt --out runs/ycbv/eval

Prints the per-object table (ADD-S AUC, ADD(S) AUC, ADD-S < 2 cm, ADD(S) < 0.1 d) and COCO
box and mask mAP, and writes into --out: pose_metrics.csv and .md, coco_metrics.json,
summary.json and the BOP results CSV (METHOD_DATASET-SPLIT.csv, for the BOP toolkit).
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``eval`` command to ``uni6d``'s sub-parsers."""
    parser = add_command_parser(
        subparsers,
        "eval",
        help="evaluate a checkpoint: pose table, COCO mAP, BOP results CSV",
        description="Evaluate a trained Uni6D checkpoint on a dataset.",
        examples=_EXAMPLES,
    )
    add_dataset_arguments(parser, split="test")
    parser.add_argument("--checkpoint", metavar="CKPT", required=True, help="a checkpoint written by `uni6d train`")
    parser.add_argument("--out", metavar="DIR", required=True, help="folder for the metrics files")
    parser.add_argument("--targets-file", metavar="JSON", help="BOP test-target list selecting the images")
    parser.add_argument("--max-images", type=int, metavar="N", help="evaluate only the first N images")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--workers", type=int, default=0, help="data loader processes (default 0)")
    parser.add_argument("--score-threshold", type=float, default=0.0, help="ignore detections below this score")
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda or cuda:N")
    parser.add_argument("--method", default="uni6d", help="method name of the BOP results file (default uni6d)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_pose_source_argument(parser)
    parser.add_argument(
        "--no-pose-source-table",
        action="store_true",
        help="skip the table that scores every pose source on the same detections (it costs a second pass)",
    )
    parser.set_defaults(func=run)
    return parser


def _json_ready(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {str(k): _json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_ready(v) for v in value]
    return value


def run(args: argparse.Namespace) -> int:
    """Evaluate as the parsed arguments say."""
    import torch.utils.data

    from ..metrics import COCO_STAT_NAMES, write_bop_results
    from .checkpoint import load_model
    from .evaluate import DatasetClasses, evaluate, pose_source_table

    out = output_folder(args.out, what="evaluation output folder (--out)")
    if args.max_images is not None and args.max_images < 1:
        raise ValueError(f"--max-images must be positive, got {args.max_images}")
    device = resolve_device(args.device)
    model, spec, checkpoint = load_model(args.checkpoint, arch_prefix="uni6d")
    if args.pose_source is not None:
        model.pose_source = args.pose_source
    compare = not args.no_pose_source_table and model.roi_heads.point_channels is not None
    obj_ids = (checkpoint.get("metadata") or {}).get("obj_ids")
    label_map = {int(obj_id): int(label) for label, obj_id in obj_ids.items()} if obj_ids else None
    dataset = open_dataset(
        args.data,
        args.split,
        dataset_format=args.dataset_format,
        models_dir=args.models_dir,
        label_map=label_map,
        targets_file=args.targets_file,
    )
    classes = DatasetClasses.of(dataset)
    evaluated = dataset
    if args.max_images is not None:
        evaluated = torch.utils.data.Subset(dataset, range(min(args.max_images, len(dataset))))
    result = evaluate(
        model,
        evaluated,
        device=device,
        classes=classes,
        batch_size=args.batch_size,
        workers=args.workers,
        score_threshold=args.score_threshold,
        image_keys=getattr(dataset, "image_keys", None),
        progress=not args.no_progress,
        compare_pose_sources=compare,
    )

    out.mkdir(parents=True, exist_ok=True)
    dataset_name = Path(args.data).resolve().name
    written = {
        "pose table (CSV)": result.report.to_csv(out / "pose_metrics.csv"),
        "BOP results": write_bop_results(out / f"{args.method}_{dataset_name}-{args.split}.csv", result.bop_results),
    }
    (out / "pose_metrics.md").write_text(result.report.to_markdown())
    written["pose table (Markdown)"] = out / "pose_metrics.md"
    (out / "coco_metrics.json").write_text(json.dumps(_json_ready(result.coco), indent=2) + "\n")
    written["COCO metrics"] = out / "coco_metrics.json"
    summary = {
        "checkpoint": str(args.checkpoint),
        "arch": spec.arch,
        "data": str(args.data),
        "split": args.split,
        "images": len(evaluated),
        "seconds_per_image": result.seconds_per_image,
        **result.summary(),
        "per_class": result.report.as_dicts(),
    }
    summary["pose_source"] = model.pose_source
    if result.pose_sources:
        summary["pose_sources"] = {
            row.source: {**row.report.summary(), "ms_added": row.ms_added, "fallbacks": row.fallbacks}
            for row in result.pose_sources
        }
        (out / "pose_sources.md").write_text(pose_source_table(result.pose_sources, markdown=True))
        written["pose sources (Markdown)"] = out / "pose_sources.md"
    (out / "summary.json").write_text(json.dumps(_json_ready(summary), indent=2) + "\n")
    written["summary"] = out / "summary.json"

    print(result.report.to_text(), end="")
    for iou_type, stats in result.coco.items():
        print(f"COCO {iou_type:<4} " + "  ".join(f"{k} {100 * stats[k]:.1f}" for k in COCO_STAT_NAMES[:3]))
    print(f"{len(evaluated)} images, {1000 * result.seconds_per_image:.1f} ms per image on {device}, "
          f"pose source {model.pose_source}")
    if result.pose_sources:
        print("Every pose source on the same detections (pooled; +ms/image over the RT head, measured):")
        print(pose_source_table(result.pose_sources), end="")
    for what, path in written.items():
        print(f"  {what + ':':<24}{path}")
    return 0
