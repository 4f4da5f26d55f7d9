"""Synthetic generator throughput: frames per second at 320x240 and 640x480 on 2 processes.

For each size it times one complete ``generate_dataset`` run, and its steady-state rate
without the start-up (spawning workers, importing, building BVHs), and it breaks one
process's time per frame down into ray casting, shading and noise, and file writing.
Target (issue 6): at least 20 frames a second at 320x240 on 2 cores.

    python benchmarks/bench_synth.py [--num-images 200] [--workers 2] [--models DIR]
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from uni6d_tv.synth.bop_writer import ImageWriter
from uni6d_tv.synth.compose import ImageSynthesizer
from uni6d_tv.synth.generate import generate_dataset
from uni6d_tv.synth.objects import default_objects, load_models_dir
from uni6d_tv.renderer import has_embree


def timed_run(objects, size, num_images, workers, seed=0):
    """``(frames/s in the steady state, frames/s with start-up)`` of one ``generate_dataset`` run.

    The steady-state rate comes from the modification times of the written RGB files, leaving
    out the first tenth of the images, which overlap the workers' start-up.
    """
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        generate_dataset(out, num_images=num_images, size=size, objects=objects, seed=seed, workers=workers, progress=False)
        total = time.perf_counter() - start
        written = sorted(p.stat().st_mtime_ns for p in Path(out).glob("train_synt/*/rgb/*.png"))
    skip = max(num_images // 10, 2 * workers)
    steady = (len(written) - 1 - skip) / ((written[-1] - written[skip]) * 1e-9)
    return steady, num_images / total


def stage_breakdown(objects, size, frames=20):
    """Median ms a frame in one process: ray casting, everything else in the synthesizer, writing."""
    synthesizer = ImageSynthesizer(objects, size)
    renderer = synthesizer.renderer
    cast_times = []
    original = renderer.render

    def timed_render(*args, **kwargs):
        start = time.perf_counter()
        result = original(*args, **kwargs)
        cast_times.append(time.perf_counter() - start)
        return result

    renderer.render = timed_render
    synth_times, write_times, objects_seen = [], [], []
    with tempfile.TemporaryDirectory() as out:
        writer = ImageWriter(Path(out), images_per_scene=1000, save_clean_depth=False, save_obj_coords=False)
        for index in range(frames):
            start = time.perf_counter()
            image = synthesizer(index)
            middle = time.perf_counter()
            writer.write(index, image)
            write_times.append(time.perf_counter() - middle)
            synth_times.append(middle - start)
            objects_seen.append(len(image.scene.obj_ids))
    cast = np.median(cast_times) * 1e3
    return cast, np.median(synth_times) * 1e3 - cast, np.median(write_times) * 1e3, np.mean(objects_seen)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-images", type=int, default=200, help="images of the longer run at 320x240 (half at 640x480)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--models", help="mesh folder (default: the built-in objects)")
    args = parser.parse_args(argv)

    objects = load_models_dir(args.models) if args.models else default_objects()
    print(f"command: {' '.join(shlex.quote(a) for a in [sys.executable, *sys.argv])}")
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}; "
          f"ray caster: {'embree' if has_embree() else 'trimesh'}; "
          f"{len(objects)} objects ({objects[0].name}, ...), {np.mean([len(o.mesh.faces) for o in objects]):.0f} faces each")
    print(f"{'size':>9} {'workers':>7} {'frames/s':>9} {'with start-up':>14} {'ms/frame/process: cast':>23} {'shade+noise':>12} {'write':>6} {'objects':>8}")
    for size, num_images in (((320, 240), args.num_images), ((640, 480), max(args.num_images // 2, 4 * args.workers))):
        steady, with_startup = timed_run(objects, size, num_images, args.workers)
        cast, shade, write, seen = stage_breakdown(objects, size)
        print(f"{size[0]:>4}x{size[1]:<4} {args.workers:>7} {steady:>9.1f} {with_startup:>14.1f} "
              f"{cast:>23.1f} {shade:>12.1f} {write:>6.1f} {seen:>8.1f}")
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    print(f"images: {args.num_images} at 320x240, half that at 640x480; load average after: {load}")


if __name__ == "__main__":
    main()
