"""The training half of ``gpu_check.sh``: render scenes, train for a time budget, score ADD-S.

1. Renders ``--train-images`` + ``--test-images`` synthetic YCB-Video scenes with
   ``uni6d_tv.synth`` (the meshes of ``--models`` when given, else the built-in objects).
2. Times a few training steps, sizes the run to ``--train-minutes`` or to what is left of
   ``--budget-seconds`` (which also scales the scene counts down), allowing for steps 25 %
   slower once the RPN finds the objects (the learning-rate and λ0 schedules are stretched
   over exactly that many steps), and trains with
   ``uni6d_tv.engine.fit`` (AMP on CUDA).
3. Evaluates on the held-out scenes: ADD-S AUC, ADD(S) AUC, translation error, COCO AP.

``--dry-run`` does all of it on the CPU at toy size (ResNet-18, a few 96x72 images, seconds of
training), to check the script end to end on a machine without a GPU.

    python benchmarks/gpu_check.py --out /tmp/uni6d_gpu_check [--models ../shared/data/ycbv/models] [--budget-seconds S]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import load_average, print_header  # noqa: E402
from bench_inference import parse_size  # noqa: E402
from uni6d_tv.datasets import BOPDataset, YCBV_CLASSES, YCBV_SYMMETRIC_IDS  # noqa: E402
from uni6d_tv.engine import ModelArgs, Recipe, TrainConfig, train_recipe  # noqa: E402
from uni6d_tv.engine.config import scaled_paper_schedule  # noqa: E402
from uni6d_tv.engine.data import collate_fn, spread_frames  # noqa: E402
from uni6d_tv.engine.device import synchronize, to_device  # noqa: E402
from uni6d_tv.engine.evaluate import evaluate  # noqa: E402
from uni6d_tv.frame import ChannelConfig  # noqa: E402


def _stage(name: str, started: float) -> None:
    print(f"[{time.perf_counter() - started:6.0f} s] {name}", flush=True)


def load_objects(models, obj_ids, texture_size: int):
    from uni6d_tv.synth.objects import default_objects, load_models_dir

    if models:
        return load_models_dir(models, texture_size=texture_size, obj_ids=obj_ids)
    objects = default_objects()
    return [o for o in objects if o.obj_id in set(obj_ids)] if obj_ids else objects


def generate(out: Path, objects, num_images: int, size, seed: int, workers: int) -> Path:
    from uni6d_tv.synth.generate import generate_dataset

    generate_dataset(out, num_images=num_images, size=size, objects=objects, seed=seed, workers=workers,
                     overwrite=True, progress=False)
    return out


def symmetric_labels(dataset: BOPDataset):
    """The dataset's own symmetric labels, or YCB-Video's for YCB objects (meshes carry none)."""
    if dataset.classes.symmetric:
        return dataset.classes.symmetric
    ycbv = {YCBV_CLASSES[i - 1] for i in YCBV_SYMMETRIC_IDS}
    return tuple(label for label, name in dataset.classes.names.items() if name in ycbv)


# the dry run's toy model: torchvision's own knobs turned down, so a CPU step takes seconds
_DRY_RUN_MODEL = dict(
    rpn_pre_nms_top_n_train=100, rpn_post_nms_top_n_train=50, rpn_pre_nms_top_n_test=50, rpn_post_nms_top_n_test=50,
    box_batch_size_per_image=16, box_detections_per_img=10,
)


def recipe(args, config: TrainConfig) -> Recipe:
    """The model the options name, at the scenes' size, trained with ``config``."""
    arch = "uni6d_resnet18_fpn" if args.arch == "resnet18" else "uni6d_resnet50_fpn"
    kwargs = {**(_DRY_RUN_MODEL if args.dry_run else {}), "weights_backbone": args.weights_backbone,
              "min_size": args.size[1], "max_size": max(args.size)}  # fmt: skip
    return Recipe(ModelArgs(arch, kwargs=kwargs), config)


def seconds_per_step(model, dataset, config: TrainConfig, device: torch.device, steps: int) -> float:
    """Median wall time of a training step (data loading included), on a throwaway copy of the
    optimiser; the model's weights change, so a fresh model is trained afterwards."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=config.batch_size, shuffle=True, num_workers=config.workers,
                                         collate_fn=collate_fn, persistent_workers=False)
    model.train().to(device)
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-4, momentum=0.9)
    scaler = torch.amp.GradScaler(device.type, enabled=config.amp and device.type == "cuda")
    times, batches = [], iter(loader)
    for _ in range(steps):
        start = time.perf_counter()
        try:
            images, targets = next(batches)
        except StopIteration:
            batches = iter(loader)
            images, targets = next(batches)
        images, targets = list(to_device(images, device)), list(to_device(targets, device))
        with torch.autocast(device_type=device.type, enabled=scaler.is_enabled()):
            loss = sum(model(images, targets).values())
        optimizer.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        synchronize(device)
        times.append(time.perf_counter() - start)
    steady = sorted(times[len(times) // 3 :] or times)
    return steady[len(steady) // 2]


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="work folder (scenes, checkpoint, results.json)")
    parser.add_argument("--models", type=Path, default=None, help="mesh folder (default: the built-in objects)")
    parser.add_argument("--obj-ids", type=int, nargs="+", default=None, help="only these objects (default all)")
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="scene size WIDTHxHEIGHT")
    parser.add_argument("--train-images", type=int, default=2000)
    parser.add_argument("--test-images", type=int, default=200)
    parser.add_argument("--train-minutes", type=float, default=6.0, help="training budget (without --budget-seconds)")
    parser.add_argument("--budget-seconds", type=float, default=None,
                        help="the whole run's time (rendering, training, evaluation): sizes the scene counts "
                        "(at most --train-images / --test-images) and the training to fit in it")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=0.01)
    parser.add_argument("--arch", choices=("resnet50", "resnet18"), default="resnet50")
    parser.add_argument("--weights-backbone", default="cached",
                        help="'cached' (ImageNet from the torch hub cache when there, else from scratch) or 'none'")
    parser.add_argument("--workers", type=int, default=min(12, max((os.cpu_count() or 2) - 2, 1)))
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--dry-run", action="store_true",
                        help="CPU toy run (ResNet-18, 3 objects, 64x48, 4 + 2 images, one step) to test the script")
    args = parser.parse_args(argv)
    if args.weights_backbone.lower() == "none":
        args.weights_backbone = None
    if args.dry_run:
        args.device, args.arch, args.size, args.obj_ids = "cpu", "resnet18", (64, 48), args.obj_ids or [1, 2, 3]
        args.train_images, args.test_images, args.train_minutes, args.batch_size, args.workers = 4, 2, 0.0, 2, 0
        args.weights_backbone = None
        # one thread: on a CPU shared with other jobs, two threads can wait on each other for 10x longer
        torch.set_num_threads(1)
    if args.budget_seconds is not None and not args.dry_run:
        # a few scenes a second of budget: rendering takes a small part of it on a GPU machine's cores
        args.train_images = min(args.train_images, max(64, int(4 * args.budget_seconds)))
        args.test_images = min(args.test_images, max(16, int(args.budget_seconds / 4)))
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("no CUDA device: run on a GPU machine, or pass --dry-run to test the script on the CPU")
    started = time.perf_counter()
    print_header(device)
    args.out.mkdir(parents=True, exist_ok=True)

    gen_workers = max(os.cpu_count() or 1, 1) if not args.dry_run else 1
    objects = load_objects(args.models, args.obj_ids, 128 if args.dry_run else 1024)
    train_root = generate(args.out / "train", objects, args.train_images, args.size, 0, gen_workers)
    test_root = generate(args.out / "test", objects, args.test_images, args.size, 1_000_000, gen_workers)
    _stage(f"rendered {args.train_images} + {args.test_images} scenes at {args.size[0]}x{args.size[1]} "
           f"({'meshes of ' + str(args.models) if args.models else 'built-in objects'})", started)
    train = BOPDataset(train_root, "train_synt")
    test = BOPDataset(test_root, "train_synt", label_map=train.label_map)
    symmetric = symmetric_labels(train)
    channels = ChannelConfig.from_frames(spread_frames(train, 16), reference_size=tuple(args.size))

    probe = TrainConfig(batch_size=args.batch_size, workers=args.workers, amp=True)
    torch.manual_seed(probe.seed)
    probe_model = recipe(args, probe).model_spec(train, channels=channels, symmetric_classes=symmetric).build()
    per_step = seconds_per_step(probe_model, train, probe, device, steps=1 if args.dry_run else 12)
    if args.budget_seconds is not None:
        # what is left after rendering and the probe, less the evaluation (an image costs less
        # than a training step's share) and the model builds
        evaluation = len(test) * per_step / args.batch_size + 20.0
        left = args.budget_seconds - (time.perf_counter() - started) - evaluation - 10.0
        args.train_minutes = 0.0 if args.dry_run else max(left, 0.0) / 60
        _stage(f"budget {args.budget_seconds:.0f} s: {args.train_minutes:.2f} minutes of training, "
               f"{evaluation:.0f} s kept for the evaluation", started)
    # the probe's fresh RPN finds few objects; as it learns, the heads that run on positive RoIs
    # (mask, abc, RT) get more work, so the run is sized for steps up to 25 % slower
    steps = max(int(args.train_minutes * 60 / (1.25 * per_step)), 1)
    iters_per_epoch = math.ceil(len(train) / args.batch_size)
    epochs = max(math.ceil(steps / iters_per_epoch), 1)
    _stage(f"{per_step * 1e3:.0f} ms a training step (batch {args.batch_size}): {steps} steps, {epochs} epochs "
           f"in {args.train_minutes} minutes", started)

    config = TrainConfig(
        **scaled_paper_schedule(epochs),
        batch_size=args.batch_size,
        workers=args.workers,
        lr=args.lr,
        grad_clip_norm=10.0,
        device=str(device),
        amp=True,
        max_iters=steps,
        log_every_iters=20,
        progress=False,
    )
    train_started = time.perf_counter()
    model = train_recipe(recipe(args, config), train, out_dir=args.out / "run", channels=channels,
                         data_kwargs={"symmetric_classes": symmetric}).model  # fmt: skip
    train_seconds = time.perf_counter() - train_started
    _stage(f"trained {steps} steps in {train_seconds:.0f} s", started)

    classes = dataclasses.replace(test.classes, symmetric=tuple(symmetric))
    result = evaluate(model, test, device=device, classes=classes, batch_size=4, workers=args.workers)
    _stage(f"evaluated {len(test)} scenes", started)
    print(result.report.to_text())
    summary = result.summary()
    print(f"ADD-S AUC {100 * summary['add_s_auc']:.2f}  ADD(S) AUC {100 * summary['add_or_add_s_auc']:.2f}  "
          f"t err {100 * summary['translation_error']:.2f} cm  bbox AP {100 * summary['bbox_AP']:.1f}  "
          f"segm AP {100 * summary['segm_AP']:.1f}  model time {1e3 * result.seconds_per_image:.1f} ms/image "
          f"(trained model, batch 4, fp32)")
    record = {"steps": steps, "train_seconds": train_seconds, "seconds_per_step": per_step, "summary": summary,
              "device": str(device) if device.type != "cuda" else torch.cuda.get_device_name(device),
              "args": {k: str(v) for k, v in vars(args).items()}, "load_average_end": load_average()}
    (args.out / "results.json").write_text(json.dumps(record, indent=2, default=float) + "\n")


if __name__ == "__main__":
    main()
