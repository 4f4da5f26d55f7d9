"""Realistic against plain synthetic scenes of the YCB-Video objects, beside the real frames.

It renders the same number of images of the objects the real frames show, with their own
textures and the real frames' camera (``synth.camera.read_camera`` on a ``-meta.mat``), once
with ``SceneConfig(realism=Realism(), background="surfaces")`` and the fitted depth sensor
(what ``uni6d synth`` does for textured meshes) and once plain, and prints the time per image,
the objects per image and how much of each object is visible (visible pixels over its
unoccluded silhouette), next to the same occlusion figure on the real frames (their label
image over the silhouette rendered at the ground-truth pose).

    python benchmarks/synth_realism.py [--images 12] [--frames ../shared/data/ycbv/real_video]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
import scipy.io

from _common import REPO_ROOT, start_run
from uni6d_tv.datasets.object_models import YCBV_CLASSES
from uni6d_tv.renderer import RaycastRenderer
from uni6d_tv.synth.camera import read_camera
from uni6d_tv.synth.compose import ImageSynthesizer
from uni6d_tv.synth.objects import load_models_dir
from uni6d_tv.synth.realism import Realism
from uni6d_tv.synth.scene import SceneConfig
from uni6d_tv.synth.sensor import DepthNoise


def real_visibility(frames: Path, objects) -> list:
    meshes = {obj.obj_id: obj.mesh for obj in objects}
    fractions = []
    for meta_path in sorted(frames.glob("*/*-meta.mat")):
        meta = scipy.io.loadmat(str(meta_path))
        ids = [int(i) for i in meta["cls_indexes"].reshape(-1)]
        label = cv2.imread(str(meta_path).replace("-meta.mat", "-label.png"), cv2.IMREAD_UNCHANGED)
        poses = meta["poses"]
        render = RaycastRenderer({i: meshes[i] for i in ids}).render(
            ids, poses[:, :3].transpose(2, 0, 1), poses[:, 3].T, meta["intrinsic_matrix"], label.shape[1], label.shape[0]
        )
        for index, obj_id in enumerate(ids):
            full = render.silhouettes[index].sum()
            if full:
                fractions.append(float(((label == obj_id) & render.silhouettes[index]).sum() / full))
    return fractions


def synthetic(objects, camera, config, depth_noise, images: int):
    synthesizer = ImageSynthesizer(objects, (camera.width, camera.height), seed=0, scene_config=config, depth_noise=depth_noise)
    fractions, counts, seconds = [], [], []
    for index in range(images):
        started = time.perf_counter()
        image = synthesizer(index)
        seconds.append(time.perf_counter() - started)
        counts.append(len(image.scene.obj_ids))
        for k in range(len(image.scene.obj_ids)):
            full = image.render.silhouettes[k].sum()
            if full:
                fractions.append(float((image.render.instance == k).sum() / full))
    return fractions, counts, seconds


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=12)
    parser.add_argument("--frames", type=Path, default=REPO_ROOT.parent / "shared" / "data" / "ycbv" / "real_video")
    parser.add_argument("--texture-size", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="cpu", help=argparse.SUPPRESS)
    args, _ = start_run(parser, argv)
    shown = sorted({int(i) for p in args.frames.glob("*/*-meta.mat") for i in scipy.io.loadmat(str(p))["cls_indexes"].ravel()})
    started = time.perf_counter()
    objects = load_models_dir(args.frames.parent / "models", obj_ids=shown, texture_size=args.texture_size)
    print(f"loaded {[YCBV_CLASSES[i - 1] for i in shown]} with {args.texture_size}-pixel textures in "
          f"{time.perf_counter() - started:.1f} s")  # fmt: skip
    camera = read_camera(next(args.frames.glob("*/*-meta.mat")))
    real = real_visibility(args.frames, objects)
    runs = {
        "realistic": (SceneConfig(intrinsics=camera.K, realism=Realism(), background="surfaces"), DepthNoise.structured_light()),
        "plain": (SceneConfig(intrinsics=camera.K), DepthNoise()),
    }
    print(f"\n{'':12}{'s / image':>10}{'objects / image':>17}   visible fraction of each object: quartiles (mean)")
    print(f"{'real':12}{'':>10}{'':>17}   " + " ".join(f"{q:.2f}" for q in np.percentile(real, [25, 50, 75]))
          + f" ({np.mean(real):.2f}), {len(real)} instances")  # fmt: skip
    for name, (config, depth_noise) in runs.items():
        fractions, counts, seconds = synthetic(objects, camera, config, depth_noise, args.images)
        print(f"{name:12}{np.median(seconds):10.2f}{np.mean(counts):17.1f}   "
              + " ".join(f"{q:.2f}" for q in np.percentile(fractions, [25, 50, 75]))
              + f" ({np.mean(fractions):.2f}), {len(fractions)} instances")  # fmt: skip


if __name__ == "__main__":
    main()
