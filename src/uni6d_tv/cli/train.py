"""``uni6d train``: train a Uni6D model on a BOP (or YCB-Video) dataset (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import os
from dataclasses import fields
from typing import Any, Dict

from .common import add_command_parser, add_dataset_arguments, json_object, open_dataset, output_folder

__all__ = ["add_parser", "run", "resume_hint"]

_EXAMPLES = """\
examples:
  uni6d synth --out data/synth --num-images 2000 --size 640x480
  uni6d train --data data/synth --split train_synt --out runs/r18 --arch uni6d_resnet18_fpn --epochs 40
  uni6d train --data data/synth --out runs/r18 --resume            # continue a stopped run
  torchrun --nproc_per_node 4 -m uni6d_tv.cli train --data data/ycbv --split train_real --out runs/ycbv

Writes <out>/last.pt (atomically, every epoch and every --checkpoint-every iterations),
<out>/log.jsonl (one JSON record per iteration, epoch and evaluation) and <out>/config.json.
The checkpoint holds the architecture and its settings: `uni6d eval` and `uni6d predict`
rebuild the model from it alone.
"""

# CLI option -> TrainConfig field, for the options given as plain values
# training frames whose depth statistics normalise the network input
_STATISTICS_FRAMES = 16
_CONFIG_OPTIONS = {
    "epochs": int, "batch_size": int, "workers": int, "optimizer": str, "lr": float, "momentum": float,
    "weight_decay": float, "warmup_epochs": float, "warmup_factor": float, "lr_gamma": float,
    "schedule_epochs": int, "aspect_ratio_group_factor": int, "grad_clip_norm": float, "seed": int,
    "device": str, "checkpoint_every_iters": int, "eval_every_epochs": int, "log_every_iters": int,
    "max_iters": int,
}  # fmt: skip
_CONFIG_LIST_OPTIONS = ("lr_milestones", "rt_weights", "rt_weight_milestones")
_MODEL_OPTIONS = (
    "arch", "channels", "pe_dim", "num_points", "weights_backbone", "trainable_backbone_layers",
    "min_size", "max_size", "model_kwargs", "symmetric_obj_ids",
)  # fmt: skip


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``train`` command to ``uni6d``'s sub-parsers."""
    from ..engine.config import OPTIMIZERS, TrainConfig

    defaults = TrainConfig()
    parser = add_command_parser(
        subparsers,
        "train",
        help="train a Uni6D model (resumable, multi-GPU with torchrun)",
        description="Train a Uni6D pose model with the paper's recipe (every part configurable).",
        examples=_EXAMPLES,
        argument_default=argparse.SUPPRESS,  # tells given options from defaults when resuming
    )
    add_dataset_arguments(parser, split="train_synt")
    parser.add_argument("--out", metavar="RUN_DIR", required=True, help="run folder for checkpoints and logs")
    parser.add_argument("--resume", action="store_true", default=False, help="continue the run in --out from last.pt")
    parser.add_argument("--val-split", metavar="SPLIT", default=None,
                        help="evaluate on this split of --data every --eval-every epochs")
    parser.add_argument("--config", metavar="JSON", default=None, help="a TrainConfig JSON file to start from")

    model = parser.add_argument_group("model (stored in the checkpoint)")
    model.add_argument("--arch", help="builder name (default uni6d_resnet50_fpn; uni6d_resnet18_fpn for CPUs)")
    model.add_argument("--channels", help="network input: 'all' (default) or rgbd[+uv][+xy][+pe][+nrm]; normalised with the "
                       f"depth statistics of {_STATISTICS_FRAMES} training frames")
    model.add_argument("--pe-dim", type=int, help="sinusoidal PE channels (multiple of 4, default 16)")
    model.add_argument("--num-points", type=int, help="model points per class for loss_rt (default 500)")
    model.add_argument("--weights-backbone", help="cached (default: ImageNet weights if torchvision's file is "
                       "in the torch hub cache), IMAGENET1K_V1, or none")
    model.add_argument("--trainable-backbone-layers", type=int,
                       help="0-5, as torchvision (default 3 with ImageNet weights)")
    model.add_argument("--min-size", type=int, help="resize so the short side is this (default: the data's own size)")
    model.add_argument("--max-size", type=int, help="cap on the long side (default: the data's own size)")
    model.add_argument("--model-kwargs", metavar="JSON", help="more builder arguments, e.g. "
                       "'{\"box_batch_size_per_image\": 128}'")
    model.add_argument("--symmetric-obj-ids", type=int, nargs="*", metavar="ID",
                       help="objects trained with ADD-S (default: the symmetric ones in models_info.json)")

    recipe = parser.add_argument_group(
        "training recipe (defaults: the paper's; schedule epochs are on a --schedule-epochs scale)"
    )
    recipe.add_argument("--epochs", type=int, help=f"default {defaults.epochs}")
    recipe.add_argument("--batch-size", type=int, help=f"images per batch and process (default {defaults.batch_size})")
    recipe.add_argument("--optimizer", choices=OPTIMIZERS, help=f"default {defaults.optimizer} (the paper's)")
    recipe.add_argument("--lr", type=float, help=f"default {defaults.lr}")
    recipe.add_argument("--momentum", type=float, help=f"default {defaults.momentum}")
    recipe.add_argument("--weight-decay", type=float, help=f"default {defaults.weight_decay}")
    recipe.add_argument("--warmup-epochs", type=float,
                        help=f"linear warm-up length (default {defaults.warmup_epochs:g})")
    recipe.add_argument("--warmup-factor", type=float, help=f"default {defaults.warmup_factor:g}")
    recipe.add_argument("--lr-milestones", type=float, nargs="*", help="default 15 25 35")
    recipe.add_argument("--lr-gamma", type=float, help=f"default {defaults.lr_gamma:g}")
    recipe.add_argument("--rt-weights", type=float, nargs="+", help="λ0 values (default 1 5 10 20)")
    recipe.add_argument("--rt-weight-milestones", type=float, nargs="+", help="epochs they start (default 0 15 25 35)")
    recipe.add_argument("--schedule-epochs", type=int,
                        help=f"the scale schedule epochs are given on (default {defaults.schedule_epochs})")
    recipe.add_argument("--aspect-ratio-group-factor", type=int, help="-1 (default) disables aspect-ratio grouping")
    recipe.add_argument("--grad-clip-norm", type=float, help="clip the gradient norm (default off)")
    recipe.add_argument("--seed", type=int, help=f"default {defaults.seed}")
    recipe.add_argument("--no-amp", action="store_true", help="disable mixed precision on CUDA")

    run_control = parser.add_argument_group("run control (may change on --resume)")
    run_control.add_argument("--workers", type=int, help=f"data loader processes (default {defaults.workers})")
    run_control.add_argument("--device", help="auto (default), cpu, cuda or cuda:N")
    run_control.add_argument("--checkpoint-every", type=int, metavar="N", dest="checkpoint_every_iters",
                             help="also checkpoint every N iterations")
    run_control.add_argument("--eval-every", type=int, metavar="K", dest="eval_every_epochs",
                             help="evaluate --val-split every K epochs")
    run_control.add_argument("--log-every", type=int, metavar="N", dest="log_every_iters",
                             help="log every N iterations (default 1)")
    run_control.add_argument("--max-iters", type=int, metavar="N", help="stop (resumably) after N iterations in total")
    run_control.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    parser.set_defaults(func=run, resume_hint=resume_hint)
    return parser


def _config_from_args(args: argparse.Namespace, base: Dict[str, Any]):
    from ..engine.config import TrainConfig

    values = dict(base)
    for name in (*_CONFIG_OPTIONS, *_CONFIG_LIST_OPTIONS):
        if hasattr(args, name):
            values[name] = getattr(args, name)
    if getattr(args, "no_amp", False):
        values["amp"] = False
    if getattr(args, "no_progress", False):
        values["progress"] = False
    known = {f.name for f in fields(TrainConfig)}
    return TrainConfig.from_dict({k: v for k, v in values.items() if k in known})


def _model_spec(args: argparse.Namespace, dataset):
    from ..engine.model_spec import model_spec_for
    from ..engine.data import spread_frames
    from ..frame import ChannelConfig

    height, width = dataset.get_height_and_width(0)
    channel_kwargs = {"reference_size": (width, height)}
    if hasattr(args, "pe_dim"):
        channel_kwargs["pe_dim"] = args.pe_dim
    # the input normalisation, and the RT head's translation scale, from the data's own depths
    frames = spread_frames(dataset, _STATISTICS_FRAMES)
    channels = ChannelConfig.from_frames(frames, getattr(args, "channels", "all"), **channel_kwargs)
    symmetric = None
    if hasattr(args, "symmetric_obj_ids"):
        label_map = dataset.classes.label_map
        unknown = sorted(set(args.symmetric_obj_ids) - set(label_map))
        if unknown:
            raise ValueError(
                f"--symmetric-obj-ids {unknown} are not objects of the dataset (it has {sorted(label_map)})"
            )
        symmetric = [label_map[i] for i in args.symmetric_obj_ids]
    weights_backbone = getattr(args, "weights_backbone", "cached")
    kwargs: Dict[str, Any] = {
        "weights_backbone": None if str(weights_backbone).lower() == "none" else weights_backbone,
        "min_size": getattr(args, "min_size", min(height, width)),
        "max_size": getattr(args, "max_size", max(height, width)),
    }
    if hasattr(args, "trainable_backbone_layers"):
        kwargs["trainable_backbone_layers"] = args.trainable_backbone_layers
    if hasattr(args, "model_kwargs"):
        extra = json_object(args.model_kwargs, "--model-kwargs")
        clashes = sorted(set(extra) & {"num_classes", "channels", "object_points", "num_model_points",
                                       "symmetric_classes", *kwargs})  # fmt: skip
        if clashes:
            raise ValueError(f"--model-kwargs sets {clashes}, which have their own options")
        kwargs.update(extra)
    return model_spec_for(
        dataset, getattr(args, "arch", "uni6d_resnet50_fpn"), channels=channels,
        num_model_points=getattr(args, "num_points", 500), symmetric_classes=symmetric, **kwargs,
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    """Train (or resume) as the parsed arguments say."""
    import torch

    from ..engine.checkpoint import load_checkpoint
    from ..engine.model_spec import ModelSpec
    from ..engine.config import TrainConfig
    from ..engine.evaluate import fit_evaluator
    from ..engine.train import CHECKPOINT_NAME, LOG_NAME, fit

    out = output_folder(args.out, what="training output folder (--out)")
    checkpoint_path = out / CHECKPOINT_NAME
    saved = None
    if args.resume:
        if not checkpoint_path.is_file():
            raise FileNotFoundError(
                f"--resume: no checkpoint {checkpoint_path} to resume (drop --resume to start afresh)"
            )
        saved = load_checkpoint(checkpoint_path)
        if saved.get("model_spec") is None or "config" not in saved:
            raise ValueError(
                f"{checkpoint_path} has no model spec or training config: it was not written by `uni6d train`"
            )
    elif checkpoint_path.exists():
        raise FileExistsError(
            f"{out} already holds a training run ({CHECKPOINT_NAME}); pass --resume to continue it, "
            "or choose another --out"
        )
    if args.config is not None:
        base = TrainConfig.load(args.config).to_dict()
    elif saved is not None:  # the run's recipe; run controls (e.g. --max-iters) are not carried over
        base = {k: v for k, v in saved["config"].items() if k not in TrainConfig.RUN_CONTROL_FIELDS}
    else:
        base = {}
    config = _config_from_args(args, base)

    dataset = open_dataset(
        args.data, args.split, dataset_format=args.dataset_format, models_dir=args.models_dir,
        skip_bad_frames=args.skip_bad_frames,
    )  # fmt: skip
    val_dataset = None
    if args.val_split is not None:
        val_dataset = open_dataset(
            args.data, args.val_split, dataset_format=args.dataset_format, models_dir=args.models_dir,
            label_map=dataset.label_map if args.dataset_format == "bop" else None, what="validation dataset",
            skip_bad_frames=args.skip_bad_frames,
        )  # fmt: skip
        if config.eval_every_epochs == 0:
            config = TrainConfig.from_dict({**config.to_dict(), "eval_every_epochs": 1})

    if saved is not None:
        spec = ModelSpec.from_dict(saved["model_spec"])
        if any(hasattr(args, name) for name in _MODEL_OPTIONS):
            diff = spec.differences(_model_spec(args, dataset))
            if diff:
                raise ValueError(f"{checkpoint_path} holds another model than the options ask for: " + "; ".join(diff))
    else:
        spec = _model_spec(args, dataset)
    torch.manual_seed(config.seed)
    model = spec.build()

    result = fit(
        model,
        dataset,
        config,
        out_dir=out,
        val_dataset=val_dataset,
        evaluator=fit_evaluator(batch_size=config.batch_size) if val_dataset is not None else None,
        model_spec=spec,
        metadata={
            **dataset.classes.checkpoint_metadata(),
            "dataset": {"root": str(args.data), "split": args.split, "format": args.dataset_format},
        },
        resume=saved is not None,
    )
    if int(os.environ.get("RANK", 0)) != 0:  # under torchrun, rank 0 reports
        return 0
    state = "stopped early (resume with --resume)" if result.stopped_early else "finished"
    print(f"uni6d train: {state} after {result.epochs_done}/{config.epochs} epochs, {result.global_step} steps")
    print(f"  checkpoint: {result.checkpoint}")
    print(f"  log:        {out / LOG_NAME}")
    for what, data in (("training", dataset), ("validation", val_dataset)):
        skipped = getattr(data, "skipped_frames", [])
        if skipped:
            print(f"  skipped {len(skipped)} bad {what} frames (--skip-bad-frames; named in the warnings above)")
    return 0


def resume_hint(args: argparse.Namespace, argv) -> str:
    """How to continue a run that Ctrl-C or an ``OSError`` (e.g. a full disk) stopped."""
    import shlex
    from pathlib import Path

    from ..engine.train import CHECKPOINT_NAME

    checkpoint = Path(args.out).expanduser() / CHECKPOINT_NAME
    if not checkpoint.is_file():
        return f"no checkpoint was written yet ({checkpoint}): run the command again to start afresh"
    command = shlex.join(["uni6d", *argv, *([] if args.resume else ["--resume"])])
    return f"{checkpoint} holds the last completed state; continue with: {command}"
