"""``uni6d eval``: score a checkpoint on a dataset (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from dataclasses import replace
from pathlib import Path

from .common import (
    add_command_parser,
    add_dataset_arguments,
    choose_split,
    finite_float,
    add_pose_source_argument,
    open_dataset,
    output_folder,
    resolve_device,
)

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d eval --data data/synth --split test_synt --checkpoint runs/r18/last.pt --out runs/r18/eval
  uni6d eval --data bop/ycbv --split test --targets-file test_targets_bop19.json \\
      --checkpoint runs/ycbv/last.pt --out runs/ycbv/eval

Prints the per-object table (ADD-S AUC, ADD(S) AUC, ADD-S < 2 cm, ADD(S) < 0.1 d, 5 deg 5 cm,
mean translation and rotation errors), for a BOP dataset the BOP 2019 average recall
(AR_VSD, AR_MSSD, AR_MSPD, AR) and COCO box and mask mAP, and writes into --out:
pose_metrics.csv and .md, bop_scores.csv, coco_metrics.json, summary.json, the BOP results
CSV (METHOD_DATASET-SPLIT.csv, for the BOP toolkit; a split with a type such as train_pbr is
written train-pbr, as the toolkit reads it; no CSV when nothing is detected, since the
toolkit rejects one without estimates) and beside it the BOP COCO-style detection and
segmentation results (METHOD_DATASET-SPLIT.json). The metrics are computed on models_eval/
when the dataset has it (--eval-models).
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
    add_dataset_arguments(parser, split=None)
    parser.add_argument("--checkpoint", metavar="CKPT", required=True, help="a checkpoint written by `uni6d train`")
    parser.add_argument("--out", metavar="DIR", required=True, help="folder for the metrics files")
    parser.add_argument("--targets-file", metavar="JSON", help="BOP test-target list selecting the images")
    parser.add_argument("--max-images", type=int, metavar="N", help="evaluate only the first N images")
    parser.add_argument("--batch-size", type=int, default=1)
    parser.add_argument("--workers", type=int, default=0, help="data loader processes (default 0)")
    parser.add_argument("--score-threshold", type=finite_float, default=0.0, help="ignore detections below this score")
    parser.add_argument("--device", default="auto", help="auto (default), cpu, cuda or cuda:N")
    parser.add_argument("--method", default="uni6d",
                        help="method name of the BOP results file: letters, digits and '-' (default uni6d)")
    parser.add_argument("--bop-dataset", metavar="NAME",
                        help="dataset name of the BOP results file, e.g. ycbv (default: the --data folder's "
                             "name without the characters BOP's file names cannot hold)")  # fmt: skip
    parser.add_argument("--metrics", metavar="SETS",
                        help="comma-separated score sets of ycbv, linemod, bop (default: all; bop only for a BOP dataset)")
    parser.add_argument("--eval-models", metavar="DIR", default="auto",
                        help="BOP model folder the metrics use; default: models_eval when the dataset has it, "
                             "else the --models-dir models")  # fmt: skip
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

    from ..metrics import COCO_STAT_NAMES, bop_results_filename, write_bop_coco_results, write_bop_results
    from ..engine.checkpoint import load_model
    from ..datasets import DatasetClasses
    from ..engine.evaluate import evaluate, pose_source_table

    out = output_folder(args.out, what="evaluation output folder (--out)")
    metric_sets = _metric_sets(args.metrics, args.dataset_format)
    if args.max_images is not None and args.max_images < 1:
        raise ValueError(f"--max-images must be positive, got {args.max_images}")
    split = args.split if args.split is not None else choose_split(args.data, args.dataset_format, command="eval")
    # every output name is checked before any work: they stay inside --out
    dataset_name = args.bop_dataset or re.sub(r"[^A-Za-z0-9]", "", Path(args.data).resolve().name) or "dataset"
    bop_name = bop_results_filename(args.method, dataset_name, Path(split).name)
    device = resolve_device(args.device)
    model, spec, checkpoint = load_model(args.checkpoint, arch_prefix="uni6d")
    if args.pose_source is not None:
        model.pose_source = args.pose_source
    compare = not args.no_pose_source_table and model.roi_heads.object_points is not None
    obj_ids = (checkpoint.get("metadata") or {}).get("obj_ids")
    label_map = {int(obj_id): int(label) for label, obj_id in obj_ids.items()} if obj_ids else None
    dataset = open_dataset(
        args.data,
        split,
        dataset_format=args.dataset_format,
        models_dir=args.models_dir,
        label_map=label_map,
        targets_file=args.targets_file,
        skip_bad_frames=args.skip_bad_frames,
    )
    if obj_ids:
        unscored = sorted(set(_annotated_obj_ids(dataset)) - {int(i) for i in obj_ids.values()})
        if unscored:
            print(
                f"uni6d eval: warning: {args.checkpoint} was trained on objects {sorted(map(int, obj_ids.values()))} "
                f"only; the dataset's objects {unscored} are not scored",
                file=sys.stderr,
            )
    eval_models, eval_models_name = _evaluation_models(args, dataset)
    classes = DatasetClasses.from_models(eval_models, dataset.label_map) if eval_models is not None else dataset.classes
    evaluated = dataset
    if args.max_images is not None:
        evaluated = torch.utils.data.Subset(dataset, range(min(args.max_images, len(dataset))))
    bop_images = None
    if "bop" in metric_sets:  # read before the model runs: a dataset BOP cannot score fails now
        from ..metrics import load_bop_images

        bop_images = load_bop_images(dataset, targets_file=args.targets_file)[: len(evaluated)]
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

    bop_scores = None
    if bop_images is not None:
        from ..metrics import BopScorer

        scorer = BopScorer(eval_models or dataset.models, models_name=eval_models_name)
        bop_scores = scorer.score(bop_images, result.bop_results)

    out.mkdir(parents=True, exist_ok=True)
    written = {"pose table (CSV)": result.report.to_csv(out / "pose_metrics.csv")}
    if result.bop_results:
        written["BOP results"] = write_bop_results(out / bop_name, result.bop_results)
        written["BOP COCO results"] = write_bop_coco_results(
            written["BOP results"].with_suffix(".json"), result.bop_coco_results
        )
    if bop_scores is not None:
        written["BOP scores"] = bop_scores.to_csv(out / "bop_scores.csv")
    (out / "pose_metrics.md").write_text(result.report.to_markdown(metric_sets))
    written["pose table (Markdown)"] = out / "pose_metrics.md"
    (out / "coco_metrics.json").write_text(json.dumps(_json_ready(result.coco), indent=2) + "\n")
    written["COCO metrics"] = out / "coco_metrics.json"
    summary = {
        "checkpoint": str(args.checkpoint),
        "arch": spec.arch,
        "data": str(args.data),
        "split": split,
        "images": len(evaluated),
        "seconds_per_image": result.seconds_per_image,
        "eval_models": eval_models_name,
        **result.summary(),
        **(bop_scores.summary() if bop_scores is not None else {}),
        "per_class": result.report.as_dicts(),
    }
    if bop_scores is not None:
        summary["bop_per_object"] = bop_scores.as_dicts()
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

    print(f"metrics on {eval_models_name}/ of {args.data}")
    if {"ycbv", "linemod"} & set(metric_sets):
        print(result.report.to_text(metric_sets), end="")
    if bop_scores is not None:
        print(f"\n{bop_scores.to_text()}")
    for iou_type, stats in result.coco.items():
        print(f"COCO {iou_type:<4} " + "  ".join(f"{k} {100 * stats[k]:.1f}" for k in COCO_STAT_NAMES[:3]))
    print(f"{len(evaluated)} images, {1000 * result.seconds_per_image:.1f} ms per image on {device}, "
          f"pose source {model.pose_source}")
    if result.pose_sources:
        print("Every pose source on the same detections (pooled; +ms/image over the RT head, measured):")
        print(pose_source_table(result.pose_sources), end="")
    skipped = getattr(dataset, "skipped_frames", [])
    if skipped:
        print(f"skipped {len(skipped)} bad frames (--skip-bad-frames; named in the warnings above): not scored")
    if not result.bop_results:
        print(f"no detections: {out / bop_name} not written (the BOP toolkit rejects a results file without estimates)")
    for what, path in written.items():
        print(f"  {what + ':':<24}{path}")
    return 0


def _annotated_obj_ids(dataset) -> list:
    """The object ids a dataset annotates (a BOP split's ground truth; else its models)."""
    images = getattr(dataset, "images", None)
    if images is not None:
        return sorted({inst.obj_id for image in images for inst in image.instances})
    return sorted(getattr(dataset, "models", None) or [])


def _metric_sets(text, dataset_format: str):
    """The ``--metrics`` sets; by default all, BOP's only for a BOP dataset."""
    from ..metrics import METRIC_SETS

    if text is None:
        return ("ycbv", "linemod", "bop") if dataset_format == "bop" else ("ycbv", "linemod")
    sets = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = sorted(set(sets) - set(METRIC_SETS))
    if unknown or not sets:
        raise ValueError(f"--metrics takes a comma-separated list of {', '.join(METRIC_SETS)}, got {text!r}")
    if "bop" in sets and dataset_format != "bop":
        raise ValueError("--metrics bop needs a BOP dataset (--dataset-format bop): it reads depth and scene_gt_info")
    return sets


def _evaluation_models(args: argparse.Namespace, dataset):
    """The models the metrics use (``None``: the dataset's own) and their folder's name."""
    from ..datasets import load_bop_models

    if args.dataset_format != "bop":
        return None, "models"
    name = args.eval_models
    if name == "auto":
        name = "models_eval" if (Path(args.data) / "models_eval" / "models_info.json").is_file() else args.models_dir
    if name == args.models_dir:
        return None, name
    models = load_bop_models(Path(args.data) / name, obj_ids=sorted(dataset.models))
    # the dataset's names, so both tables name the objects alike
    return {obj_id: replace(models[obj_id], name=dataset.models[obj_id].name) for obj_id in models}, name
