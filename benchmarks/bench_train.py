"""Training-step time of Uni6D against stock torchvision Mask R-CNN, on the same batch.

One batch of synthetic scenes (rendered by ``uni6d_tv.synth`` and read back through
``BOPDataset``) is trained on, in one process, with alternating steps of

* stock Mask R-CNN on the images' RGB channels as 3-channel tensors, with torchvision's
  targets (boxes, labels, masks), and
* Uni6D (all channels by default) on the ``encode_rgbd`` frames, with the full targets
  (plus rotations, translations and ``obj_coords``) and every loss on (λ1 > 0, so the abc
  head runs),

each step being forward, ``sum(losses).backward()`` and an SGD step, both models at the same
``min_size`` / ``max_size`` and thread count. Reported: the median step time of each and their
ratio. Target (issue 14): ratio <= 1.15 (issue 6: 1.25).

    python benchmarks/bench_train.py [--size 640x480] [--batch 2] [--repeats 5] [--arch resnet50]
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch
from torch import nn
from torchvision.models.detection import MaskRCNN, maskrcnn_resnet50_fpn
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import (  # noqa: E402
    SHARED_YCBV_MODELS,
    alternate,
    load_average,
    median_ms,
    start_run,
    stock_inputs,
    synthetic_samples,
)
from bench_inference import parse_size  # noqa: E402
from uni6d_tv.models import uni6d_resnet18_fpn, uni6d_resnet50_fpn  # noqa: E402

_STOCK_KEYS = ("boxes", "labels", "masks")


def build_models(args, num_classes, object_points, symmetric):
    common = dict(min_size=args.min_size or args.size[1], max_size=args.max_size or max(args.size), num_classes=num_classes)
    if args.fg_iou_thresh is not None:
        common.update(box_fg_iou_thresh=args.fg_iou_thresh, box_bg_iou_thresh=args.fg_iou_thresh)
    uni6d_kwargs = dict(channels=args.channels, object_points=object_points, symmetric_classes=symmetric, **common)
    if args.arch == "resnet18":
        stock = MaskRCNN(
            resnet_fpn_backbone(backbone_name="resnet18", weights=None, norm_layer=nn.BatchNorm2d, trainable_layers=5),
            **common,
        )
        uni6d = uni6d_resnet18_fpn(weights_backbone=None, **uni6d_kwargs)
    else:
        stock = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, **common)
        uni6d = uni6d_resnet50_fpn(weights_backbone=None, **uni6d_kwargs)
    return {"stock": stock, "uni6d": uni6d}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="WIDTHxHEIGHT of the rendered batch")
    parser.add_argument("--batch", type=int, default=2, help="images per step")
    parser.add_argument("--repeats", type=int, default=5, help="timed steps of each model")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--min-size", type=int, default=None, help="model min_size (default: the image height)")
    parser.add_argument("--max-size", type=int, default=None, help="model max_size (default: the image's longer side)")
    parser.add_argument("--channels", default="all", help="Uni6D channel spec (default all)")
    parser.add_argument("--arch", choices=("resnet50", "resnet18"), default="resnet50")
    parser.add_argument("--models", type=Path, default=None,
                        help=f"mesh folder for the scenes (default {SHARED_YCBV_MODELS} when present, else the built-in objects)")
    parser.add_argument("--fg-iou-thresh", type=float, default=None,
                        help="RoI foreground IoU (default torchvision's 0.5). Random RPNs find few positives; "
                        "a low value (e.g. 0.05) fills the sampler's positive quota as a trained RPN does, "
                        "so the heads that run on positives (mask, abc, RT) cost what they cost in real training")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--amp", action="store_true", help="autocast: float16 with a GradScaler on CUDA, bfloat16 on the CPU")
    args, device = start_run(parser, argv)
    models_dir = args.models or (SHARED_YCBV_MODELS if SHARED_YCBV_MODELS.is_dir() else None)
    samples, dataset = synthetic_samples(args.batch, args.size, models_dir=models_dir, seed=0)
    frames = [f.to(device) for f, _ in samples]
    targets = [{k: v.to(device) for k, v in t.items() if isinstance(v, torch.Tensor)} for _, t in samples]
    stock_images = stock_inputs(frames)
    stock_targets = [{k: t[k] for k in _STOCK_KEYS} for t in targets]

    torch.manual_seed(0)
    models = build_models(args, dataset.classes.num_classes, dataset.classes.object_points(), dataset.classes.symmetric)
    optimizers, scalers = {}, {}
    for name, model in models.items():
        model.train().to(device)
        params = [p for p in model.parameters() if p.requires_grad]
        # a small rate keeps randomly initialised models finite over the timed steps
        optimizers[name] = torch.optim.SGD(params, lr=1e-4, momentum=0.9, weight_decay=1e-4)
        scalers[name] = torch.amp.GradScaler(device.type, enabled=args.amp and device.type == "cuda")
    inputs = {"stock": (stock_images, stock_targets), "uni6d": (frames, targets)}
    losses_seen = {}
    positives = {name: [] for name in models}
    for name, model in models.items():
        # the mask head (and Uni6D's abc and RT heads) run on the positive RoIs only, so their
        # cost grows with this number as the RPN learns to find the objects
        original = model.roi_heads.select_training_samples

        def counted(proposals, batch_targets, original=original, name=name):
            out = original(proposals, batch_targets)
            positives[name].append(sum(int((labels > 0).sum()) for labels in out[2]) / len(out[2]))
            return out

        model.roi_heads.select_training_samples = counted

    def step(name):
        def run():
            images, batch_targets = inputs[name]
            with torch.autocast(device_type=device.type, enabled=args.amp):  # float16 on CUDA, bfloat16 on the CPU
                loss_dict = models[name](list(images), [dict(t) for t in batch_targets])
                loss = sum(loss_dict.values())
            optimizers[name].zero_grad(set_to_none=True)
            scalers[name].scale(loss).backward()
            scalers[name].step(optimizers[name])
            scalers[name].update()
            losses_seen[name] = sorted(loss_dict)

        return run

    times = alternate({"stock": step("stock"), "uni6d": step("uni6d")}, args.repeats, args.warmup, device)

    instances = [len(t["labels"]) for t in targets]
    print(
        f"batch of {args.batch} synthetic {args.size[0]}x{args.size[1]} scenes ({instances} instances, "
        f"{'YCB-Video meshes' if models_dir else 'built-in objects'}), network at min_size="
        f"{models['stock'].transform.min_size[0]} max_size={models['stock'].transform.max_size}, {args.arch}-FPN, "
        f"{dataset.classes.num_classes} classes, device {device}, amp={args.amp}, {args.repeats} alternating steps each after "
        f"{args.warmup} warm-up round(s); step = forward + backward + SGD step"
    )
    print(f"Uni6D channels: {models['uni6d'].channels.describe()}")
    print(f"losses: stock {losses_seen['stock']}; uni6d {losses_seen['uni6d']}")
    print(f"positive RoIs per image (median over steps; at most {models['stock'].roi_heads.fg_bg_sampler.batch_size_per_image} "
          f"x {models['stock'].roi_heads.fg_bg_sampler.positive_fraction}): stock {statistics.median(positives['stock']):.0f}, "
          f"uni6d {statistics.median(positives['uni6d']):.0f}")
    print(f"{'':26}{'median ms':>10}{'min ms':>9}{'max ms':>9}")
    for label, key in (("stock Mask R-CNN (3 ch)", "stock"), ("Uni6D", "uni6d")):
        values = times[key]
        print(f"{label:26}{median_ms(values):>10.1f}{1e3 * min(values):>9.1f}{1e3 * max(values):>9.1f}")
    ratios = [u / s for s, u in zip(times["stock"], times["uni6d"])]
    print(f"ratio Uni6D / stock (medians): {median_ms(times['uni6d']) / median_ms(times['stock']):.3f}   "
          f"(median of per-round ratios {statistics.median(ratios):.3f}; target <= 1.15)")
    print(f"load average at end: {load_average()}")


if __name__ == "__main__":
    main()
