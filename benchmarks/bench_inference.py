"""Inference time of Uni6D against stock torchvision Mask R-CNN, on the same input and device.

In one process, alternating runs of

* stock ``torchvision.models.detection.maskrcnn_resnet50_fpn`` on the 3-channel RGB image
  (its uint8 -> float conversion counted), and
* ``uni6d_tv.uni6d_resnet50_fpn`` with every channel (RGB-D + UV + XY + PE + normals) on the
  same image plus depth, ``encode_rgbd`` and the in-model ``network_input`` counted,

both with random weights, the same ``detections_per_img`` and a score threshold below any
softmax score, so that both keep exactly K detections per image (checked) and run their mask
and pose branches on the same number of boxes. Both RPNs keep every proposal through NMS
(``--rpn-nms-thresh 1.0``), so both box heads run on ``post_nms_top_n`` proposals, as with
trained RPNs; at torchvision's 0.7, random weights let the two RPNs keep different numbers
and the box heads do unequal work (the counts are printed). Both resize to the same
``min_size`` / ``max_size``. Reported: the median time of each, their ratio, the spread of the
per-round ratio (min / median / max), the ratio of the process CPU times (the steadier clock
on a shared machine), the 1-minute load average before and after, and the share of Uni6D's
time spent encoding the input (``encode_rgbd`` + ``network_input``). ``--pose-source abc+icp``
gives Uni6D random model points per class and times that pose source too (the abc head, the
fit and the refinement on all K detections), printed beside ``rt``.
Targets (issue 14): ratio <= 1.05 including encoding (issue 6: 1.10); encoding <= 3 % of the time.
Also printed: Uni6D's time against the paper's 39 ms a frame (meaningful on a GPU).

    python benchmarks/bench_inference.py [--size 640x480] [--repeats 7] [--threads N] [--pose-source abc+icp]
    python benchmarks/bench_inference.py --device cuda --amp --channels-last [--compile]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torchvision.models.detection import MaskRCNN, maskrcnn_resnet50_fpn
from torchvision.models.detection.backbone_utils import resnet_fpn_backbone

sys.path.insert(0, str(Path(__file__).resolve().parent))

import uni6d_tv.models.transform as uni6d_transform  # noqa: E402
from _common import alternate, load_average, median_ms, start_run, synchronize  # noqa: E402
from uni6d_tv import encode_rgbd  # noqa: E402
from uni6d_tv.models import POSE_SOURCES, uni6d_resnet50_fpn, uni6d_resnet18_fpn  # noqa: E402

# below every softmax score, so no detection is dropped for its score
_SCORE_THRESH = -1.0
# the paper's Uni6D inference time a frame (Jiang et al., CVPR 2022)
_PAPER_MS = 39.0


def parse_size(text: str):
    width, height = (int(x) for x in text.lower().split("x"))
    return width, height


def test_image(width: int, height: int, seed: int = 0):
    """A uint8 RGB image, a metric depth map with holes and pinhole intrinsics.

    Random weights make the content irrelevant to the network's cost; the depth is a tilted
    plane 0.5-1.5 m away with 2 % missing pixels, so ``encode_rgbd`` does its real work.
    """
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    rows = np.linspace(0.5, 1.5, height, dtype=np.float32)[:, None]
    depth = np.broadcast_to(rows, (height, width)).copy()
    depth[rng.random((height, width)) < 0.02] = 0.0
    focal = 0.9 * width
    K = np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return rgb, depth, K


class _TimedNetworkInput:
    """Wraps ``network_input`` in the model's transform module and accumulates its seconds."""

    def __init__(self, device: torch.device):
        self.device = device
        self.original = uni6d_transform.network_input
        self.seconds = 0.0

    def __call__(self, frames, config, **kwargs):
        synchronize(self.device)
        start = time.perf_counter()
        out = self.original(frames, config, **kwargs)
        synchronize(self.device)
        self.seconds += time.perf_counter() - start
        return out

    def __enter__(self):
        uni6d_transform.network_input = self
        return self

    def __exit__(self, *exc):
        uni6d_transform.network_input = self.original


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """The input and model options :func:`build_models` reads (shared with ``profile_inference.py``)."""
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="WIDTHxHEIGHT (default 640x480)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--detections", type=int, default=100, help="detections_per_img of both models (K)")
    parser.add_argument("--num-classes", type=int, default=22, help="classes incl. background (YCB-Video: 22)")
    parser.add_argument("--min-size", type=int, default=None, help="model min_size (default: the image height, no resize)")
    parser.add_argument("--max-size", type=int, default=None, help="model max_size (default: the image's longer side)")
    parser.add_argument("--channels", default="all", help="Uni6D channel spec (default all)")
    parser.add_argument("--rpn-nms-thresh", type=float, default=1.0,
                        help="both RPNs' NMS IoU threshold (default 1.0: no proposal suppressed, so both box heads "
                        "run on post_nms_top_n proposals, as trained RPNs give; torchvision's 0.7 lets random "
                        "weights keep different counts)")
    parser.add_argument("--arch", choices=("resnet50", "resnet18"), default="resnet50")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--channels-last", action="store_true", help="channels_last weights")
    parser.add_argument("--compile", action="store_true", help="torch.compile the backbones")


def build_models(args, device, object_points=None):
    """Stock Mask R-CNN and Uni6D (random weights) in eval mode on ``device``, keeping exactly K detections.

    Args:
        args (Namespace): the options of :func:`add_model_arguments`.
        device (torch.device): where the models run.
        object_points (Tensor, optional): ``[num_classes, P, 3]`` Uni6D's model points, for the
            pose sources that fit and refine.

    Returns:
        dict[str, nn.Module]: ``"stock"`` and ``"uni6d"``.
    """
    common = dict(
        min_size=args.min_size or args.size[1],
        max_size=args.max_size or max(args.size),
        box_score_thresh=_SCORE_THRESH,
        box_detections_per_img=args.detections,
        num_classes=args.num_classes,
        rpn_nms_thresh=args.rpn_nms_thresh,
    )
    points = {} if object_points is None else dict(object_points=object_points, num_model_points=object_points.shape[1])
    if args.arch == "resnet18":
        stock = MaskRCNN(
            resnet_fpn_backbone(backbone_name="resnet18", weights=None, norm_layer=nn.BatchNorm2d, trainable_layers=5),
            **common,
        )
        uni6d = uni6d_resnet18_fpn(weights_backbone=None, channels=args.channels, **points, **common)
    else:
        stock = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, **common)
        uni6d = uni6d_resnet50_fpn(weights_backbone=None, channels=args.channels, **points, **common)
    models = {}
    for name, model in (("stock", stock), ("uni6d", uni6d)):
        model.eval().to(device)
        if args.channels_last:
            model.to(memory_format=torch.channels_last)
        if args.compile:
            # the detection heads' data-dependent shapes defeat whole-model compilation
            model.backbone = torch.compile(model.backbone, dynamic=False)
        models[name] = model
    return models


def _spread(ratios) -> str:
    return f"min {min(ratios):.3f} / median {statistics.median(ratios):.3f} / max {max(ratios):.3f}"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(parser)
    parser.add_argument("--repeats", type=int, default=7, help="timed runs of each model")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    parser.add_argument("--amp", action="store_true", help="autocast: float16 on CUDA, bfloat16 on the CPU")
    parser.add_argument("--plain-conv1", action="store_true",
                        help="also time Uni6D with a plain nn.Conv2d as conv1 (the same weights, no cached "
                        "response to the position channels), alternating with the others")
    parser.add_argument("--pose-source", choices=[s for s in POSE_SOURCES if s != "rt"], default=None,
                        help="also time Uni6D with this pose source (e.g. abc+icp, the default one), given random "
                        "model points per class so that its fit and refinement run on all K detections, "
                        "alternating with the others and printed beside rt")
    parser.add_argument("--model-points", type=int, default=500, help="model points per class with --pose-source")
    args, device = start_run(parser, argv)
    load_start = load_average().split()[0]
    torch.manual_seed(0)
    width, height = args.size
    object_points = None
    if args.pose_source is not None:
        # random points: every fit and refinement runs a fixed number of iterations on every
        # detection, so their cost is that of real objects. Their own generator leaves the
        # models' random weights as they are without --pose-source
        points_generator = torch.Generator().manual_seed(1)
        object_points = 0.05 * torch.randn(args.num_classes, args.model_points, 3, generator=points_generator)
    models = build_models(args, device, object_points)
    rgb, depth, K = test_image(width, height)
    rgb_host = torch.from_numpy(rgb)
    depth_host = torch.from_numpy(depth)
    autocast = torch.autocast(device_type=device.type, enabled=args.amp)  # the device's dtype: float16 / bfloat16
    timed_input = _TimedNetworkInput(device)
    counts = {}
    proposals = {}
    for name, model in models.items():
        model.rpn.register_forward_hook(
            lambda module, inputs, output, name=name: proposals.setdefault(name, set()).update(len(b) for b in output[0])
        )

    def run_stock():
        started = time.process_time()
        with torch.inference_mode(), autocast:
            image = rgb_host.to(device).permute(2, 0, 1).float().div_(255.0)
            out = models["stock"]([image])
        counts.setdefault("stock", set()).add(len(out[0]["boxes"]))
        return {"cpu": time.process_time() - started}

    def uni6d_runner(pose_source, name):
        def run_uni6d():
            models["uni6d"].pose_source = pose_source
            started = time.process_time()
            with torch.inference_mode(), autocast:
                start = time.perf_counter()
                # on a GPU the frame is encoded there, from the uploaded images
                frame = encode_rgbd(rgb_host.to(device), depth_host.to(device), K)
                synchronize(device)
                encode = time.perf_counter() - start
                timed_input.seconds = 0.0
                out = models["uni6d"]([frame])
            counts.setdefault(name, set()).add(len(out[0]["boxes"]))
            return {"encode_rgbd": encode, "network_input": timed_input.seconds, "cpu": time.process_time() - started}

        return run_uni6d

    runs = {"stock": run_stock, "uni6d": uni6d_runner("rt", "uni6d")}
    if args.pose_source is not None:
        runs[args.pose_source] = uni6d_runner(args.pose_source, args.pose_source)
    if args.plain_conv1:
        body = models["uni6d"].backbone.body
        cached = body.conv1
        plain = nn.Conv2d(cached.in_channels, cached.out_channels, cached.kernel_size, cached.stride, cached.padding,
                          bias=False)
        plain.weight = cached.weight
        run_cached = runs["uni6d"]

        def run_uni6d_plain_conv1():
            body.conv1 = plain
            try:
                return run_cached()
            finally:
                body.conv1 = cached

        runs["uni6d_plain_conv1"] = run_uni6d_plain_conv1
    with timed_input:
        times = alternate(runs, args.repeats, args.warmup, device)

    print(
        f"input {width}x{height}, network at min_size={models['stock'].transform.min_size[0]} "
        f"max_size={models['stock'].transform.max_size}, {args.arch}-FPN, {args.num_classes} classes, "
        f"device {device}, amp={args.amp}, channels_last={args.channels_last}, compile={args.compile}, "
        f"{args.repeats} alternating runs each after {args.warmup} warm-up round(s)"
    )
    print(f"Uni6D channels: {models['uni6d'].channels.describe()}")
    for name in counts:
        if len(counts[name]) != 1:
            raise RuntimeError(f"{name} returned varying detection counts {sorted(counts[name])}")
    kept = {name: next(iter(c)) for name, c in counts.items()}
    print(f"detections per image: stock {kept['stock']}, uni6d {kept['uni6d']} (detections_per_img={args.detections})")
    if len(set(kept.values())) != 1:
        raise RuntimeError(f"the models kept different numbers of detections ({kept}); the ratio would be unfair")
    print(f"RPN proposals per image: stock {sorted(proposals['stock'])}, uni6d {sorted(proposals['uni6d'])} "
          f"(rpn_nms_thresh={args.rpn_nms_thresh})"
          + ("" if proposals["stock"] == proposals["uni6d"] else ": unequal, so the box heads do unequal work"))

    stock_ms, uni6d_ms = median_ms(times["stock"]), median_ms(times["uni6d"])
    encode_ms = median_ms(times["uni6d/encode_rgbd"])
    input_ms = median_ms(times["uni6d/network_input"])
    ratios = [u / s for s, u in zip(times["stock"], times["uni6d"])]
    rows = [("stock Mask R-CNN (3 ch)", "stock"), (f"Uni6D ({args.channels}, rt, incl. enc.)", "uni6d")]
    if args.pose_source is not None:
        rows.append((f"Uni6D ({args.channels}, {args.pose_source})", args.pose_source))
    print(f"{'':32}{'median ms':>10}{'min ms':>9}{'max ms':>9}{'FPS':>7}{'CPU ms':>9}")
    for label, key in rows:
        values = times[key]
        print(f"{label:32}{median_ms(values):>10.1f}{1e3 * min(values):>9.1f}{1e3 * max(values):>9.1f}"
              f"{1e3 / median_ms(values):>7.2f}{median_ms(times[key + '/cpu']):>9.1f}")
    print(f"{'  of which encode_rgbd':32}{encode_ms:>10.1f}")
    print(f"{'  of which network_input':32}{input_ms:>10.1f}")
    print(f"ratio Uni6D / stock (medians): {uni6d_ms / stock_ms:.3f}   "
          f"(median of per-round ratios {statistics.median(ratios):.3f}; target <= 1.05)")
    print(f"per-round ratio Uni6D / stock: {_spread(ratios)} over {len(ratios)} rounds")
    # on a shared CPU the process's own CPU time is the steadier clock: it leaves out the time
    # other processes hold the cores (a single-threaded run's CPU time is its busy time)
    cpu_ratios = [u / s for s, u in zip(times["stock/cpu"], times["uni6d/cpu"])]
    print(f"process CPU time ratio Uni6D / stock: {median_ms(times['uni6d/cpu']) / median_ms(times['stock/cpu']):.3f} "
          f"(per round {_spread(cpu_ratios)})")
    if args.pose_source is not None:
        source_ms = median_ms(times[args.pose_source])
        source_ratios = [p / s for s, p in zip(times["stock"], times[args.pose_source])]
        print(f"ratio Uni6D {args.pose_source} / stock (medians): {source_ms / stock_ms:.3f}   beside rt's "
              f"{uni6d_ms / stock_ms:.3f}; {args.pose_source} / rt: {source_ms / uni6d_ms:.3f}; "
              f"per round {_spread(source_ratios)}")
    if args.plain_conv1:
        plain_ms = median_ms(times["uni6d_plain_conv1"])
        plain_ratios = [c / p for c, p in zip(times["uni6d"], times["uni6d_plain_conv1"])]
        print(f"Uni6D with a plain conv1: median {plain_ms:.1f} ms, ratio to stock {plain_ms / stock_ms:.3f}; "
              f"cached / plain conv1: {uni6d_ms / plain_ms:.3f} (median of per-round ratios "
              f"{statistics.median(plain_ratios):.3f})")
    print(f"paper (Uni6D, CVPR 2022, its GPU): 39 ms a frame; here Uni6D {uni6d_ms:.1f} ms ({uni6d_ms / _PAPER_MS:.2f}x), "
          f"stock {stock_ms:.1f} ms")
    print(f"encoding share of Uni6D time: {100 * (encode_ms + input_ms) / uni6d_ms:.2f} % "
          f"(encode_rgbd {100 * encode_ms / uni6d_ms:.2f} % + network_input {100 * input_ms / uni6d_ms:.2f} %; target <= 3 %)")
    # the ratio moves with the load (other processes share the caches and memory bandwidth)
    print(f"load average (1 minute): before {load_start}, after {load_average().split()[0]}")


if __name__ == "__main__":
    main()
