"""Time each pose source of Uni6D adds to the RT head's path, in one process.

One ``uni6d_resnet50_fpn`` (random weights, every channel) on one RGB-D image, with a score
threshold below any softmax score so that it keeps exactly ``--detections`` detections
(checked). The same model is run with each ``pose_source`` in turn, interleaved: ``rt`` (the
RT head alone, the paper's path), ``abc`` (the abc head plus the robust rigid fit),
``rt+icp``, ``abc+icp`` and ``auto`` (every candidate, the ICP search from 24 quarter
turns and the pose scores). Random
weights give random poses and masks, but every fit runs a fixed number of iterations on
every detection, so the cost is the trained model's. Reported: the median time of each
source, the time it adds over ``rt`` and the ratio.
Target (issue 10): fit plus refinement add <= 10 % at 640x480 with 20 detections (CPU), and
<= 3 ms a frame on a GPU.

    python benchmarks/bench_pose.py [--size 640x480] [--detections 20] [--repeats 5] [--threads N]
    python benchmarks/bench_pose.py --device cuda
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import alternate, load_average, median_ms, start_run  # noqa: E402
from bench_inference import parse_size, test_image  # noqa: E402
from uni6d_tv import encode_rgbd  # noqa: E402
from uni6d_tv.models import POSE_SOURCES, uni6d_resnet18_fpn, uni6d_resnet50_fpn  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="WIDTHxHEIGHT (default 640x480)")
    parser.add_argument("--detections", type=int, default=20, help="detections per image (default 20)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each source")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--num-classes", type=int, default=22, help="classes incl. background (YCB-Video: 22)")
    parser.add_argument("--model-points", type=int, default=500, help="model points per class (default 500)")
    parser.add_argument("--arch", choices=("resnet50", "resnet18"), default="resnet50")
    parser.add_argument("--device", default="cpu")
    args, device = start_run(parser, argv)
    torch.manual_seed(0)
    width, height = args.size
    builder = uni6d_resnet50_fpn if args.arch == "resnet50" else uni6d_resnet18_fpn
    points = 0.05 * torch.randn(args.num_classes, args.model_points, 3)
    model = builder(
        weights_backbone=None,
        num_classes=args.num_classes,
        object_points=points,
        num_model_points=args.model_points,
        min_size=height,
        max_size=max(width, height),
        box_score_thresh=-1.0,
        box_detections_per_img=args.detections,
    )
    model.eval().to(device)
    rgb, depth, K = test_image(width, height)
    frame = encode_rgbd(torch.from_numpy(rgb), torch.from_numpy(depth), K).to(device)
    counts = {}

    def runner(source):
        def run():
            model.pose_source = source
            started = time.process_time()
            with torch.inference_mode():
                out = model([frame])
            cpu_seconds = time.process_time() - started
            counts.setdefault(source, set()).add(out[0]["boxes"].shape[0])
            fallbacks.setdefault(source, set()).add(int(out[0]["pose_fallback"].sum()))
            return {"cpu": cpu_seconds}

        return run

    fallbacks = {}
    times = alternate({s: runner(s) for s in POSE_SOURCES}, args.repeats, args.warmup, device)
    detections = {k for c in counts.values() for k in c}
    if detections != {args.detections}:
        raise RuntimeError(f"expected {args.detections} detections from every source, got {sorted(detections)}")

    print(f"input {width}x{height}, {args.arch}-FPN, {args.num_classes} classes, {args.model_points} model points, "
          f"{args.detections} detections, device {device}, {args.repeats} alternating runs after {args.warmup} warm-up")  # fmt: skip
    # on a shared CPU the process's own CPU time is the steadier clock (it excludes the time
    # other processes hold the cores); on a GPU only the wall clock counts
    clocks = [("wall", "")] + ([("process CPU", "/cpu")] if device.type == "cpu" else [])
    for clock, suffix in clocks:
        base = median_ms(times["rt" + suffix])
        print(f"{clock + ' clock':16}{'median ms':>10}{'min ms':>9}{'added ms':>10}{'ratio':>8}{'fallbacks':>11}")
        for source in POSE_SOURCES:
            values = times[source + suffix]
            ms = median_ms(values)
            print(f"  {source:14}{ms:>10.1f}{1e3 * min(values):>9.1f}{ms - base:>10.1f}{ms / base:>8.3f}"
                  f"{'/'.join(str(f) for f in sorted(fallbacks[source])):>11}")  # fmt: skip
    print("target: ratio <= 1.10 on the CPU; added <= 3 ms on a GPU")
    print(f"load average at end: {load_average()}")


if __name__ == "__main__":
    main()
