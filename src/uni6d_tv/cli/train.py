"""``uni6d train``: train a Uni6D model on a BOP (or YCB-Video) dataset (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import os
import typing
from dataclasses import fields
from typing import Any, Dict

from .common import add_command_parser, add_dataset_arguments, docstring_args, json_object, open_dataset, output_folder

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

# training frames whose depth statistics normalise the network input
_STATISTICS_FRAMES = 16
# TrainConfig fields whose option has a shorter name than the field (and its metavar)
_SHORT_OPTIONS = {
    "checkpoint_every_iters": ("--checkpoint-every", "N"),
    "eval_every_epochs": ("--eval-every", "K"),
    "log_every_iters": ("--log-every", "N"),
}
_METAVARS = {int: "N", float: "X"}
_MODEL_OPTIONS = (
    "arch", "channels", "pe_dim", "num_points", "weights_backbone", "trainable_backbone_layers",
    "min_size", "max_size", "model_kwargs", "symmetric_obj_ids",
)  # fmt: skip


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``train`` command to ``uni6d``'s sub-parsers."""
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
    run_control = parser.add_argument_group("run control (may change on --resume)")
    _add_config_options(recipe, run_control)
    parser.set_defaults(func=run, resume_hint=resume_hint)
    return parser


def _add_config_options(recipe: argparse._ArgumentGroup, run_control: argparse._ArgumentGroup) -> None:
    """One option per :class:`~uni6d_tv.engine.TrainConfig` field, its help and default read
    from the class: ``--name`` (``--no-name`` for a field that defaults to true), the run
    controls (:attr:`~uni6d_tv.engine.TrainConfig.RUN_CONTROL_FIELDS`) in their own group."""
    from ..engine.config import TrainConfig

    helps = docstring_args(TrainConfig)
    defaults = TrainConfig()
    hints = typing.get_type_hints(TrainConfig)
    for config_field in fields(TrainConfig):
        name = config_field.name
        group = run_control if name in TrainConfig.RUN_CONTROL_FIELDS else recipe
        default = getattr(defaults, name)
        text = helps[name].rstrip(".").replace("%", "%%")
        option, metavar = _SHORT_OPTIONS.get(name, ("--" + name.replace("_", "-"), None))
        kind = hints[name]
        if kind is bool:
            if default:
                group.add_argument("--no-" + option[2:], dest=name, action="store_false", help=f"turn off ({text})")
            else:
                group.add_argument(option, dest=name, action="store_true", help=text)
            continue
        arguments: Dict[str, Any] = {"dest": name}
        if typing.get_origin(kind) is tuple:  # Tuple[float, ...]
            arguments.update(type=typing.get_args(kind)[0], nargs="*")
            shown = " ".join(f"{value:g}" for value in default)
        else:  # a type or Optional[type]
            arguments["type"] = next(t for t in typing.get_args(kind) or (kind,) if t is not type(None))
            shown = "off" if default is None else f"{default:g}" if isinstance(default, float) else default
        if "choices" in config_field.metadata:  # shown as {a,b}
            arguments["choices"] = config_field.metadata["choices"]
        else:
            arguments["metavar"] = metavar or _METAVARS.get(arguments["type"], name.upper())
        group.add_argument(option, help=f"{text} (default {shown})", **arguments)


def _config_from_args(args: argparse.Namespace, base: Dict[str, Any]):
    """``base`` with the :class:`~uni6d_tv.engine.TrainConfig` fields the options set."""
    from ..engine.config import TrainConfig

    known = [f.name for f in fields(TrainConfig)]
    given = {name: getattr(args, name) for name in known if hasattr(args, name)}
    # a checkpoint of an older release may hold fields that TrainConfig no longer has
    return TrainConfig.from_dict({**{k: v for k, v in base.items() if k in known}, **given})


def _model_args(args: argparse.Namespace, dataset):
    """The model part of the recipe the options ask for, and the builder arguments the
    dataset decides (``min_size`` / ``max_size`` from its images, the symmetric classes)."""
    from ..engine.recipe import ModelArgs

    height, width = dataset.get_height_and_width(0)
    data_kwargs: Dict[str, Any] = {}
    if hasattr(args, "symmetric_obj_ids"):
        label_map = dataset.classes.label_map
        unknown = sorted(set(args.symmetric_obj_ids) - set(label_map))
        if unknown:
            raise ValueError(
                f"--symmetric-obj-ids {unknown} are not objects of the dataset (it has {sorted(label_map)})"
            )
        data_kwargs["symmetric_classes"] = [label_map[i] for i in args.symmetric_obj_ids]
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
    model = ModelArgs(getattr(args, "arch", "uni6d_resnet50_fpn"), getattr(args, "num_points", 500), kwargs)
    return model, data_kwargs


def _channels(args: argparse.Namespace, dataset):
    """The network input ``--channels`` names, normalised with the data's own depths (which
    also set the RT head's translation scale)."""
    from ..engine.data import spread_frames
    from ..frame import ChannelConfig

    height, width = dataset.get_height_and_width(0)
    channel_kwargs = {"reference_size": (width, height)}
    if hasattr(args, "pe_dim"):
        channel_kwargs["pe_dim"] = args.pe_dim
    frames = spread_frames(dataset, _STATISTICS_FRAMES)
    return ChannelConfig.from_frames(frames, getattr(args, "channels", "all"), **channel_kwargs)


def run(args: argparse.Namespace) -> int:
    """Train (or resume) as the parsed arguments say."""
    from ..engine.checkpoint import load_checkpoint
    from ..engine.config import TrainConfig
    from ..engine.evaluate import fit_evaluator
    from ..engine.model_spec import ModelSpec
    from ..engine.recipe import Recipe, train_recipe
    from ..engine.train import CHECKPOINT_NAME, LOG_NAME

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

    model_args, data_kwargs = _model_args(args, dataset)
    recipe = Recipe(model_args, config)
    if saved is not None:
        spec = ModelSpec.from_dict(saved["model_spec"])
        if any(hasattr(args, name) for name in _MODEL_OPTIONS):
            asked = recipe.model_spec(dataset, channels=_channels(args, dataset), **data_kwargs)
            diff = spec.differences(asked)
            if diff:
                raise ValueError(f"{checkpoint_path} holds another model than the options ask for: " + "; ".join(diff))
    else:
        spec = recipe.model_spec(dataset, channels=_channels(args, dataset), **data_kwargs)
    result = train_recipe(
        recipe,
        dataset,
        out_dir=out,
        spec=spec,
        val_dataset=val_dataset,
        evaluator=fit_evaluator(batch_size=config.batch_size) if val_dataset is not None else None,
        metadata={
            **dataset.classes.checkpoint_metadata(),
            "dataset": {"root": str(args.data), "split": args.split, "format": args.dataset_format},
        },
        resume=saved is not None,
    ).fit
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
