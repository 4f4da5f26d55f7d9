"""Depth refinement on real sensor depth: perturbed ground-truth poses refined on real YCB-Video frames.

On the real YCB-Video frames in ``../shared/data/ycbv/real_video`` (every ``--every``-th frame
of each video), each instance's ground-truth pose is perturbed ``--trials`` times by a
rotation of exactly ``A`` degrees about a random axis and a translation of exactly ``D`` cm in
a random direction (seeded), then refined by the methods below. The start 0° / 0 cm refines
the ground truth itself: where the depth's own optimum lies from the annotated pose, the
floor of the other rows.

- ``refine_on_depth``: :func:`uni6d_tv.pose.refine_on_depth` with its defaults, on the
  instance's box and its ground-truth mask as the mask probabilities;
- ``without retry``: the same with ``axis_turns=()`` (what the model's ``*+icp`` sources
  run), without the retry of the fits that put the object where the camera saw through (from
  themselves turned 20° both ways about each principal axis of the model points);
- ``grid path``: the model's former path (before the refinement on full-resolution depth),
  ICP on the box's 14x14 RoI grid (nearest pixel), normals on that grid, 10 iterations, keep 0.9;
- ``naive ICP``: plain trimmed point-to-point ICP of 2000 random masked depth pixels, 30
  iterations, keep 0.9.

All run in float32, as the model does, and use 500 model points per object; the errors are ADD, and ADD-S for the five YCB-Video
symmetric objects, on the dataset's evaluation points (``points.xyz``). Printed per start and
method: the median error, the share under 1 cm and under 2 mm, milliseconds per detection
(each frame's detections batched, median over frames), and the share under 1 cm per object.

    python benchmarks/bench_refine_real.py [--every 4] [--trials 2] [--threads 2] [--device cpu] [--json OUT.json]

With ``--json`` the table's rows (and the shares per object) are also written as data, with
the command's settings, for ``benchmarks/results/``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torchvision.models.detection.roi_heads import project_masks_on_boxes

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import REPO_ROOT, start_run, synchronize  # noqa: E402
from uni6d_tv.datasets import YCBVideoDataset  # noqa: E402
from uni6d_tv.datasets.object_models import YCBV_SYMMETRIC_IDS  # noqa: E402
from uni6d_tv.frame import frame_points  # noqa: E402
from uni6d_tv.geometry import depth_normals  # noqa: E402
from uni6d_tv.metrics import add_or_add_s_error  # noqa: E402
from uni6d_tv.pose import icp, refine_on_depth, sample_roi_grid  # noqa: E402

SHARED_YCBV = REPO_ROOT.parent / "shared" / "data" / "ycbv"
STARTS = ((0.0, 0.0), (10.0, 0.02), (20.0, 0.05))
METHODS = ("refine_on_depth", "without retry", "grid path", "naive ICP")


def axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """``[N, 3, 3]`` rotations about unit ``axis`` ``[N, 3]`` by ``angle`` ``[N]`` radians (Rodrigues)."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    skew = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=axis.dtype).expand_as(skew)
    s, c = angle.sin()[:, None, None], angle.cos()[:, None, None]
    return eye + s * skew + (1 - c) * skew @ skew


def perturb(R, t, degrees: float, metres: float, generator: torch.Generator):
    """The poses turned by exactly ``degrees`` about random axes and moved by exactly ``metres``."""
    num = R.shape[0]
    axis = torch.nn.functional.normalize(torch.randn(num, 3, generator=generator, dtype=R.dtype), dim=-1)
    direction = torch.nn.functional.normalize(torch.randn(num, 3, generator=generator, dtype=R.dtype), dim=-1)
    turn = axis_angle(axis, torch.full((num,), math.radians(degrees), dtype=R.dtype))
    return turn @ R, t + metres * direction


def mask_boxes(masks: torch.Tensor) -> torch.Tensor:
    """``[N, 4]`` torchvision boxes ``(x1, y1, x2, y2)`` enclosing each mask's pixels."""
    boxes = []
    for mask in masks:
        rows, cols = torch.where(mask)
        boxes.append(torch.stack((cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)).float())
    return torch.stack(boxes)


def grid_path(model, points, mask_probs, boxes, R, t):
    """The model's former path: ICP on each box's 14x14 RoI grid of the full-resolution points."""
    grid_size = 14
    index = torch.zeros(boxes.shape[0], dtype=torch.int64)
    grid = sample_roi_grid(points, index, boxes, grid_size)
    observed = grid.flatten(2).transpose(1, 2)
    normals = depth_normals(grid).flatten(2).transpose(1, 2)
    prob = torch.nn.functional.adaptive_avg_pool2d(mask_probs[:, None], grid_size)[:, 0].flatten(1)
    weights = prob * (prob >= 0.5) * (observed[..., 2] > 0)
    return icp(model, observed, weights, R, t, normals=normals, iterations=10, keep=0.9, min_points=16)


def naive_icp(model, points, masks, R, t, generator):
    """Plain trimmed point-to-point ICP of 2000 random masked depth pixels, 30 iterations."""
    flat = points[0].flatten(1).T  # [H*W, 3]
    observed, weights = [], []
    for mask in masks:
        pixels = torch.where(mask.flatten() & (flat[:, 2] > 0))[0]
        pick = pixels[torch.randperm(pixels.numel(), generator=generator)[:2000]]
        chosen = torch.zeros(2000, 3)
        chosen[: pick.numel()] = flat[pick]
        weight = torch.zeros(2000)
        weight[: pick.numel()] = 1.0
        observed.append(chosen)
        weights.append(weight)
    return icp(model, torch.stack(observed), torch.stack(weights), R, t, iterations=30, keep=0.9, min_points=16)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=SHARED_YCBV, help="the shared ycbv folder (real_video/, models/)")
    parser.add_argument("--every", type=int, default=4, help="use every N-th frame of each video (default 4)")
    parser.add_argument("--trials", type=int, default=2, help="perturbations per instance and start (default 2)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-points", type=int, default=None, help="refine_on_depth's num_points (default: its own)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows as JSON to this file")
    args, device = start_run(parser, argv)
    videos = sorted(p for p in (args.data / "real_video").iterdir() if p.is_dir())
    models_dir = args.data / "models"
    datasets = [YCBVideoDataset(v, image_set=None, models=models_dir) for v in videos]
    classes = datasets[0].classes
    model_points = classes.object_points(num_points=500)
    eval_points = {}
    for label in range(1, model_points.shape[0]):
        name = datasets[0].class_names[label - 1]
        path = models_dir / name / "points.xyz"
        if path.is_file():
            eval_points[label] = torch.from_numpy(np.loadtxt(path, dtype=np.float32))
    # the perturbations and the naive ICP's pixel draws from their own generators, so that every
    # method refines the same starts
    options = {} if args.num_points is None else {"num_points": args.num_points}
    generator = torch.Generator().manual_seed(args.seed)
    pixel_generator = torch.Generator().manual_seed(args.seed + 1)
    errors = {(s, m): [] for s in STARTS for m in METHODS}
    times = {(s, m): [] for s in STARTS for m in METHODS}
    by_object = {(s, m): {} for s in STARTS for m in METHODS}
    frames_used = 0
    for dataset in datasets:
        for index in range(0, len(dataset), args.every):
            frame, target = dataset[index]
            frames_used += 1
            points = frame_points(frame)[None]
            labels = target["labels"].repeat(args.trials)
            masks = target["masks"].bool().repeat(args.trials, 1, 1)
            R_gt = target["rotations"].repeat(args.trials, 1, 1)
            t_gt = target["translations"].repeat(args.trials, 1)
            boxes = mask_boxes(masks)
            mask_probs = project_masks_on_boxes(masks.float(), boxes, torch.arange(masks.shape[0]), 28)
            model = model_points[labels]
            for start in STARTS:
                R0, t0 = perturb(R_gt, t_gt, *start, generator)
                runs = {
                    "refine_on_depth": lambda: refine_on_depth(
                        model.to(device), points.to(device), mask_probs.to(device), boxes.to(device),
                        torch.zeros(len(labels), dtype=torch.int64, device=device), R0.to(device), t0.to(device),
                        **options,
                    ),
                    "without retry": lambda: refine_on_depth(
                        model.to(device), points.to(device), mask_probs.to(device), boxes.to(device),
                        torch.zeros(len(labels), dtype=torch.int64, device=device), R0.to(device), t0.to(device),
                        **options, axis_turns=(),
                    ),
                    "grid path": lambda: grid_path(model, points, mask_probs, boxes, R0, t0),
                    "naive ICP": lambda: naive_icp(model, points, masks, R0, t0, pixel_generator),
                }
                for method, run in runs.items():
                    synchronize(device)
                    begin = time.perf_counter()
                    fit = run()
                    synchronize(device)
                    times[start, method].append(1000 * (time.perf_counter() - begin) / len(labels))
                    for k, label in enumerate(labels.tolist()):
                        err = add_or_add_s_error(
                            fit.rotations[k : k + 1].cpu(), fit.translations[k : k + 1].cpu(),
                            R_gt[k : k + 1], t_gt[k : k + 1], eval_points[label][None],
                            label in YCBV_SYMMETRIC_IDS,
                        )  # fmt: skip
                        errors[start, method].append(float(err))
                        by_object[start, method].setdefault(label, []).append(float(err))
    print(f"frames: {frames_used} (every {args.every}-th of {len(videos)} videos), trials per instance: {args.trials}, "
          f"detections per start: {len(errors[STARTS[0], METHODS[0]])}")
    names = {label: datasets[0].class_names[label - 1] for label in eval_points}
    print("share under 1 cm per object:")
    for start in STARTS:
        for method in METHODS:
            shares = ", ".join(
                f"{names[label]} {100 * np.mean(np.array(e) < 0.01):.0f} %" for label, e in sorted(by_object[start, method].items())
            )
            print(f"  {start[0]:.0f}° / {100 * start[1]:.0f} cm, {method}: {shares}")
    print("| start | method | median ADD(-S) | < 1 cm | < 2 mm | ms / detection |")
    print("| --- | --- | --- | --- | --- | --- |")
    rows = []
    for start in STARTS:
        for method in METHODS:
            e = np.array(errors[start, method])
            row = {
                "start_degrees": start[0], "start_cm": 100 * start[1], "method": method,
                "median_cm": float(100 * np.median(e)), "under_1cm": float(np.mean(e < 0.01)),
                "under_2mm": float(np.mean(e < 0.002)), "ms_per_detection": statistics.median(times[start, method]),
                "under_1cm_per_object": {
                    names[label]: float(np.mean(np.array(v) < 0.01)) for label, v in sorted(by_object[start, method].items())
                },
            }  # fmt: skip
            rows.append(row)
            print(
                f"| {start[0]:.0f}° / {row['start_cm']:.0f} cm | {method} | {row['median_cm']:.2f} cm | "
                f"{100 * row['under_1cm']:.0f} % | {100 * row['under_2mm']:.0f} % | {row['ms_per_detection']:.1f} |"
            )
    if args.json is not None:
        settings = {"every": args.every, "trials": args.trials, "seed": args.seed, "num_points": args.num_points,
                    "threads": torch.get_num_threads(), "device": str(device), "frames": frames_used}  # fmt: skip
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"settings": settings, "rows": rows}, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
