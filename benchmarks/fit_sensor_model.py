"""Fit the depth sensor model (``uni6d_tv.synth.sensor.DepthNoise``) to real YCB-Video frames.

For each real frame it renders the ground-truth depth of the annotated objects at their
ground-truth poses (``uni6d_tv.renderer.RaycastRenderer`` on the YCB-Video model meshes), and
builds the clean depth a synthetic frame would have: the rendered objects in front of the
real background (the real depth outside the objects, its holes filled). It then compares, on
the objects' rendered silhouettes (the masks):

* the histogram of (sensor depth - rendered depth), real against the model applied to the
  clean depth, by their Wasserstein-1 distance in mm;
* the rate of missing depth by distance to the silhouette's edge (pixels), and by the cosine
  between the surface normal and the viewing ray (at least 4 pixels inside), by the largest
  difference in percentage points.

The parameters are fitted on the even frames, one effect at a time, each from its own
measurement: the quantisation step (the smallest step between depth values), the noise
(the robust spread of each instance's residual about its median, against its depth), the
misalignment (the whole-pixel shift that best aligns each real depth image with the rendered
one), the holes (the missing rate far from edges at steep views, and the hole sizes), then
the edge and grazing dropouts by a small grid search on the rates above. The figures are
reported on the odd frames (or, with ``--fit-videos``, fitted on some videos and reported on
the others). The frames come from two short videos, so this is not a test on
other scenes: the model keeps few, physical parameters for that reason.

    python benchmarks/fit_sensor_model.py [--frames ../shared/data/ycbv/real_video]
        [--png benchmarks/results/sensor_model.png]
"""

from __future__ import annotations

import argparse
import itertools
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import scipy.io
import scipy.stats

from _common import REPO_ROOT, start_run
from uni6d_tv.datasets.depth_fill import fill_depth_holes
from uni6d_tv.datasets.object_models import load_mesh
from uni6d_tv.renderer import RaycastRenderer, pixel_rays
from uni6d_tv.synth.sensor import DepthNoise

_DISTANCE_BINS = (1, 2, 3, 4, 6, 11, 10_000)  # pixels from the silhouette's edge, [a, b)
_COSINE_BINS = (0.0, 0.2, 0.35, 0.5, 0.7, 0.85, 1.01)
_INNER = 4  # pixels: "inside" for the grazing-angle rates, away from the edge dropouts
_HISTOGRAM_MM = np.arange(-15.0, 15.5, 1.0)


def load_frames(root: Path, per_video: Optional[int] = None):
    """Per real frame (the first ``per_video`` of each video): real depth, clean depth,
    silhouette, distance to its edge, incidence cosine, K."""
    classes = (root.parent / "classes.txt").read_text().split()
    meshes = {}
    frames = []
    paths = [p for video in sorted(root.iterdir()) if video.is_dir() for p in sorted(video.glob("*-meta.mat"))[:per_video]]
    for meta_path in paths:
        stem = str(meta_path)[: -len("-meta.mat")]
        meta = scipy.io.loadmat(str(meta_path))
        ids = [int(i) for i in meta["cls_indexes"].reshape(-1)]
        for i in ids:
            if i not in meshes:
                meshes[i] = load_mesh(root.parent / "models" / classes[i - 1] / "textured.obj")
        poses, K = meta["poses"], np.asarray(meta["intrinsic_matrix"], dtype=np.float64)
        factor = float(np.asarray(meta["factor_depth"]).reshape(-1)[0])
        real = cv2.imread(stem + "-depth.png", cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(factor)
        height, width = real.shape
        render = RaycastRenderer({i: meshes[i] for i in ids}).render(
            ids, poses[:, :3].transpose(2, 0, 1), poses[:, 3].T, K, width, height
        )
        objects = render.instance >= 0
        clean = np.where(objects, render.depth, fill_depth_holes(np.where(objects, 0, real), method="inpaint"))
        distance = np.zeros(real.shape, dtype=np.float32)
        for index in range(len(ids)):
            mask = render.instance == index
            distance[mask] = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 3)[mask]
        vs, us = np.mgrid[0:height, 0:width]
        rays = pixel_rays(K, us.ravel(), vs.ravel()).reshape(height, width, 3)
        cosine = np.abs((rays * render.normals).sum(axis=2)) / np.linalg.norm(rays, axis=2)
        frames.append(dict(video=meta_path.parent.name, real=real, clean=clean.astype(np.float32), render=render,
                           mask=objects, distance=distance, cosine=cosine, K=K))  # fmt: skip
    return frames


def statistics(frames, depths):
    """Residuals (mm) on the masks, the same about each instance's median (which takes out a
    ground-truth pose's offset), and missing rates by distance to the edge and by cosine."""
    residuals, centred = [], []
    by_distance, by_cosine = np.zeros((2, len(_DISTANCE_BINS) - 1)), np.zeros((2, len(_COSINE_BINS) - 1))
    for frame, depth in zip(frames, depths):
        mask, rendered = frame["mask"], frame["render"].depth
        measured = mask & (depth > 0)
        residuals.append((depth[measured] - rendered[measured]) * 1000.0)
        instance = frame["render"].instance[measured]
        for index in np.unique(instance):
            residual = residuals[-1][instance == index]
            centred.append(residual - np.median(residual))
        missing = mask & (depth == 0)
        for b, (low, high) in enumerate(zip(_DISTANCE_BINS[:-1], _DISTANCE_BINS[1:])):
            pick = mask & (frame["distance"] >= low) & (frame["distance"] < high)
            by_distance[:, b] += pick.sum(), (pick & missing).sum()
        inner = mask & (frame["distance"] >= _INNER)
        for b, (low, high) in enumerate(zip(_COSINE_BINS[:-1], _COSINE_BINS[1:])):
            pick = inner & (frame["cosine"] >= low) & (frame["cosine"] < high)
            by_cosine[:, b] += pick.sum(), (pick & missing).sum()
    rates = by_distance[1] / by_distance[0], by_cosine[1] / np.maximum(by_cosine[0], 1)
    return (np.concatenate(residuals), np.concatenate(centred), *rates)


def simulate(frames, model: DepthNoise, seed: int):
    return [model.apply(f["clean"], np.random.default_rng((seed, i)), f["K"]) for i, f in enumerate(frames)]


def distances(real_stats, synthetic_stats, rng):
    """(W1 of the residuals and of the centred residuals in mm, largest rate difference by
    distance and by cosine, in points)."""
    clip = lambda r: rng.choice(r, size=min(len(r), 200_000), replace=False)  # noqa: E731
    w1 = [scipy.stats.wasserstein_distance(clip(real), clip(ours)) for real, ours in zip(real_stats[:2], synthetic_stats[:2])]
    return (*w1, *(100 * np.abs(real - ours).max() for real, ours in zip(real_stats[2:], synthetic_stats[2:])))


def fit(frames, seed: int) -> DepthNoise:
    """Each effect from its own measurement, then the edge and grazing dropouts by grid search."""
    values = np.unique(np.concatenate([f["real"][f["real"] > 0] for f in frames]))
    step = round(float(np.diff(values).min()), 6)

    spreads, depths = [], []
    for frame in frames:
        render = frame["render"]
        for index in range(int(render.instance.max()) + 1):
            pick = (render.instance == index) & (frame["distance"] >= 6) & (frame["cosine"] > 0.5) & (frame["real"] > 0)
            if pick.sum() > 500:
                residual = frame["real"][pick] - render.depth[pick]
                mad = np.median(np.abs(residual - np.median(residual)))
                spreads.append(np.sqrt(max((1.4826 * mad) ** 2 - step**2 / 12, 0.0)))
                depths.append(float(render.depth[pick].mean()))
    design = np.stack((np.ones(len(depths)), (np.array(depths) - 0.4) ** 2), axis=1)
    sigma_base, sigma_quadratic = np.clip(np.linalg.lstsq(design, np.array(spreads), rcond=None)[0], 0.0, None)

    shifts = []
    for frame in frames:
        band = frame["mask"] & (frame["distance"] < 4)
        best = max(itertools.product(range(-3, 4), repeat=2), key=lambda s: _aligned(frame, band, s))
        shifts.append(best)
    print("best (du, dv) per frame:", shifts)
    # the shift is drawn from a disc: its radius is the median frame's shift
    misalignment = float(np.median(np.hypot(*np.array(shifts).T)))

    model = replace(DepthNoise(), sigma_base=round(float(sigma_base), 5), sigma_quadratic=round(float(sigma_quadratic), 5),
                    depth_step=step, misalignment=round(misalignment * 2) / 2, grazing_cos=0.45, grazing_dropout=0.6)  # fmt: skip
    real_stats = statistics(frames, [f["real"] for f in frames])

    def loss(candidate, which):
        synthetic = statistics(frames, simulate(frames, candidate, seed))
        return float(((synthetic[which] - real_stats[which]) ** 2).sum())

    model = min((replace(model, edge_dropout=p, edge_width=w) for p in (0.3, 0.4, 0.5, 0.6) for w in (2.0, 3.0, 4.0, 5.0, 6.0)),
                key=lambda m: loss(m, 2))  # fmt: skip
    model = min((replace(model, grazing_cos=c, grazing_dropout=p) for c in (0.3, 0.45, 0.6) for p in (0.4, 0.6, 0.8)),
                key=lambda m: loss(m, 3))  # fmt: skip

    # the holes: what the real frames miss far from edges at steep views beyond what the model
    # already drops there, in blobs the size of the real ones
    interior, areas = [], []
    for frame, depth in zip(frames, simulate(frames, model, seed)):
        pick = frame["mask"] & (frame["distance"] >= 11) & (frame["cosine"] > 0.5)
        missing = pick & (frame["real"] == 0)
        interior.append((missing.sum(), (pick & (depth == 0)).sum(), pick.sum()))
        _, _, stats, _ = cv2.connectedComponentsWithStats(missing.astype(np.uint8), connectivity=8)
        areas.extend(stats[1:, cv2.CC_STAT_AREA])
    real_missing, model_missing, count = np.sum(interior, axis=0)
    hole_fraction = float(np.clip((real_missing - model_missing) / count, 0.0, 1.0))
    hole_size = float(max(1.0, np.sqrt(4 * np.median(areas) / np.pi))) if areas else 1.0
    model = replace(model, hole_fraction=round(hole_fraction, 4), hole_size=round(hole_size, 1))
    return model


def _same(a: DepthNoise, b: DepthNoise) -> bool:
    return all(np.isclose(x, y, rtol=1e-4) for x, y in zip(a.settings().values(), b.settings().values()))


def _aligned(frame, band, shift) -> float:
    """Fraction of the band's pixels whose real depth, moved back by ``shift``, is within 1 cm of the rendered."""
    du, dv = shift
    moved = np.roll(frame["real"], (-dv, -du), axis=(0, 1))
    pick = band & (moved > 0)
    return float((np.abs(moved[pick] - frame["render"].depth[pick]) < 0.01).mean())


def draw(path: Path, real_stats, synthetic: dict) -> None:
    """Three panels: the residual histograms, the missing rates by distance and by cosine."""
    colours = {"real": (40, 40, 40), **dict(zip(synthetic, [(40, 90, 230), (60, 180, 60)]))}  # BGR
    width, height, margin = 300, 220, 30
    canvas = np.full((height + 2 * margin, 3 * width + 4 * margin // 2, 3), 255, np.uint8)

    def panel(index, title, xs, series, y_max, x_label):
        x0 = margin // 2 + index * (width + margin // 2) + margin // 2
        cv2.rectangle(canvas, (x0, margin), (x0 + width - margin, margin + height), (180, 180, 180), 1)
        cv2.putText(canvas, title, (x0, margin - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(canvas, x_label, (x0, margin + height + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
        for name, ys in series.items():
            px = x0 + (np.asarray(xs) - xs[0]) / (xs[-1] - xs[0]) * (width - margin)
            py = margin + height - np.clip(np.asarray(ys) / y_max, 0, 1) * height
            cv2.polylines(canvas, [np.stack((px, py), 1).astype(np.int32)], False, colours[name], 2, cv2.LINE_AA)

    def histogram(residuals):
        counts, _ = np.histogram(residuals, bins=_HISTOGRAM_MM)
        return counts / len(residuals)

    centres = (_HISTOGRAM_MM[:-1] + _HISTOGRAM_MM[1:]) / 2
    everything = {"real": real_stats, **synthetic}
    hist = {name: histogram(s[0]) for name, s in everything.items()}
    panel(0, "sensor - GT depth in the masks, -15..15 mm", centres, hist, max(h.max() for h in hist.values()) * 1.05, "")
    panel(1, "missing 0..50 % vs px from edge: 1 2 3 4 6 11+", np.arange(len(_DISTANCE_BINS) - 1),
          {name: s[2] for name, s in everything.items()}, 0.5, "")  # fmt: skip
    panel(2, "missing 0..50 % vs cos(incidence) 0..1", (np.array(_COSINE_BINS[:-1]) + np.array(_COSINE_BINS[1:])) / 2,
          {name: s[3] for name, s in everything.items()}, 0.5, "")  # fmt: skip
    for column, name in enumerate(everything):  # the legend
        cv2.putText(canvas, name, (margin + 120 * column, canvas.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.42,
                    colours[name], 1, cv2.LINE_AA)  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), canvas)


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=Path, default=REPO_ROOT.parent / "shared" / "data" / "ycbv" / "real_video")
    parser.add_argument("--png", type=Path, default=REPO_ROOT / "benchmarks" / "results" / "sensor_model.png")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames-per-video", type=int, default=None, help="the first N frames of each video (default all)")
    parser.add_argument("--fit-videos", nargs="+", metavar="VIDEO",
                        help="fit on these videos and report on the others (default: fit on the even frames, "
                        "report on the odd ones)")  # fmt: skip
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    args, _ = start_run(parser, argv)
    frames = load_frames(args.frames, args.frames_per_video)
    if args.fit_videos:
        fit_frames = [f for f in frames if f["video"] in args.fit_videos]
        report_frames = [f for f in frames if f["video"] not in args.fit_videos]
        if not fit_frames or not report_frames:
            parser.error(f"--fit-videos {args.fit_videos} must name some but not all of the videos in {args.frames}")
    else:
        fit_frames, report_frames = frames[0::2], frames[1::2]
    fitted = fit(fit_frames, args.seed)
    print("fitted on", len(fit_frames), "frames:", fitted.settings())
    print("DepthNoise.structured_light():", DepthNoise.structured_light().settings())
    print("the same parameters:", _same(fitted, DepthNoise.structured_light()))

    rng = np.random.default_rng(args.seed)
    real = statistics(report_frames, [f["real"] for f in report_frames])
    models = {"DepthNoise()": DepthNoise(), "fitted": fitted}
    synthetic = {name: statistics(report_frames, simulate(report_frames, m, args.seed + 1)) for name, m in models.items()}
    print(f"\non the {len(report_frames)} other frames (videos {sorted({f['video'] for f in report_frames})}):")
    print(f"{'':16}{'W1 residual':>12}{'W1 centred':>12}{'max diff, by edge px':>22}{'max diff, by cosine':>21}")
    for name, stats in synthetic.items():
        w1, w1_centred, d, c = distances(real, stats, rng)
        print(f"{name:16}{w1:9.2f} mm{w1_centred:9.2f} mm{d:19.1f} pt{c:18.1f} pt")
    for index, what in enumerate(("residual", "centred residual")):
        print(f"\n{what} percentiles (mm)".ljust(30) + "".join(f"{p:>6}" for p in (1, 5, 25, 50, 75, 95, 99)))
        for name, stats in {"real": real, **synthetic}.items():
            print(f"  {name:26}" + "".join(f"{p:6.1f}" for p in np.percentile(stats[index], [1, 5, 25, 50, 75, 95, 99])))
    print("\nmissing rate (%) by px from the edge", [f"[{a},{b})" for a, b in zip(_DISTANCE_BINS[:-1], _DISTANCE_BINS[1:])])
    for name, stats in {"real": real, **synthetic}.items():
        print(f"  {name:22}" + "".join(f"{100 * r:7.1f}" for r in stats[2]))
    print(f"missing rate (%) by cosine, >= {_INNER} px inside", list(zip(_COSINE_BINS[:-1], _COSINE_BINS[1:])))
    for name, stats in {"real": real, **synthetic}.items():
        print(f"  {name:22}" + "".join(f"{100 * r:7.1f}" for r in stats[3]))
    draw(args.png, real, synthetic)
    print(f"\nwrote {args.png}")


if __name__ == "__main__":
    main()
