"""Generate a synthetic BOP dataset with several processes.

Image ``i`` is drawn from its own random generator, seeded by ``(seed, i)``, so a run is
reproducible file for file whatever the number of workers. Workers are ``spawn``-started (safe
with threads, CUDA and macOS / Windows); each builds its ray-casting structures once and
writes its images itself, and the parent writes the per-scene JSON files at the end.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
from tqdm import tqdm

from .bop_writer import DEFAULT_SPLIT, DEPTH_SCALE, ImageWriter, write_camera, write_models, write_scene_json
from .compose import ImageSynthesizer
from .objects import SynthObject, default_objects
from .scene import SceneConfig, default_intrinsics
from .sensor import DepthNoise

__all__ = ["generate_dataset"]

_worker = None  # (ImageSynthesizer, ImageWriter) of this worker process


def _init_worker(objects, size, seed, scene_config, depth_noise, writer_options) -> None:
    global _worker
    _worker = (
        ImageSynthesizer(objects, size, seed=seed, scene_config=scene_config, depth_noise=depth_noise),
        ImageWriter(**writer_options),
    )


def _init_pool_worker(*args) -> None:
    import cv2

    cv2.setNumThreads(1)  # the workers already keep every core busy
    _init_worker(*args)


def _make_image(index: int):
    synthesizer, writer = _worker
    return writer.write(index, synthesizer(index))


def _check_size(size: Tuple[int, int]) -> Tuple[int, int]:
    try:
        width, height = (int(x) for x in size)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"size must be (width, height) in pixels, got {size!r}") from exc
    if width < 8 or height < 8 or (width, height) != tuple(size):
        raise ValueError(f"size must be integer (width, height) of at least 8x8 pixels, got {size!r}")
    return width, height


def generate_dataset(
    out_dir: str | Path,
    *,
    num_images: int,
    size: Tuple[int, int],
    objects: Optional[Sequence[SynthObject]] = None,
    seed: int = 0,
    workers: Optional[int] = None,
    scene_config: SceneConfig = SceneConfig(),
    depth_noise: DepthNoise = DepthNoise(),
    split: str = DEFAULT_SPLIT,
    images_per_scene: int = 1000,
    save_clean_depth: bool = False,
    save_obj_coords: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Render ``num_images`` random scenes into a BOP dataset at ``out_dir``.

    See :mod:`uni6d_tv.synth.bop_writer` for the layout. With ``workers > 1`` the workers are
    spawned, which re-imports the calling script: call this under ``if __name__ == "__main__":``.

    Args:
        out_dir (str or Path): the dataset root (created).
        num_images (int): number of images.
        size (tuple[int, int]): ``(width, height)`` in pixels.
        objects (Sequence[SynthObject], optional): the objects; default
            :func:`~uni6d_tv.synth.objects.default_objects`.
        seed (int): the run's seed; the same seed gives identical files.
        workers (int, optional): processes; default all CPU cores. 1 renders in this process.
        scene_config (SceneConfig): scene sampling ranges.
        depth_noise (DepthNoise): sensor model; ``DepthNoise.none()`` for clean depth.
        split (str): the split folder's name.
        images_per_scene (int): images per scene folder (BOP's synthetic sets use 1000).
        save_clean_depth (bool): also write noise-free depth to ``depth_clean/`` (the objects'
            part can always be re-rendered from the poses, as ``BOPDataset`` does).
        save_obj_coords (bool): also write per-pixel object coordinates to ``obj_coords/``.
        overwrite (bool): replace an existing split, and the models of ``objects`` where the
            dataset's ``models/`` holds other geometry under their ids (see
            :func:`~uni6d_tv.synth.bop_writer.write_models`; the models of other ids stay).
        progress (bool): show a tqdm progress bar on stderr.

    Returns:
        Path: the split folder, ``out_dir / split``.

    Raises:
        ValueError: for a non-positive ``num_images``, ``images_per_scene`` or ``workers``, a
            bad ``size`` or ``split``, objects with repeated ids, or (without ``overwrite``) an
            object whose id ``models/`` already holds with other geometry.
        FileExistsError: if the split folder already holds files and ``overwrite`` is False.
    """
    width, height = _check_size(size)
    if num_images < 1 or images_per_scene < 1:
        raise ValueError(f"num_images and images_per_scene must be positive, got {num_images}, {images_per_scene}")
    if not split or Path(split).name != split or split == "models":
        raise ValueError(f"split must be a plain folder name other than 'models', got {split!r}")
    if workers is None:
        workers = os.cpu_count() or 1
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    objects = list(default_objects() if objects is None else objects)

    out_dir = Path(out_dir)
    split_dir = out_dir / split
    occupied = split_dir.exists() and any(split_dir.iterdir())
    if occupied and not overwrite:
        raise FileExistsError(f"{split_dir} already holds data; choose another --out or pass overwrite (--overwrite)")

    writer_options = dict(
        split_dir=split_dir,
        images_per_scene=images_per_scene,
        save_clean_depth=save_clean_depth,
        save_obj_coords=save_obj_coords,
    )
    init_args = (objects, (width, height), seed, scene_config, depth_noise, writer_options)
    # built here first so that bad objects fail before any worker starts or any file changes
    _init_worker(*init_args)
    # merged into the models other splits may show, and checked against them, before the split goes
    write_models(out_dir, objects, replace=overwrite)
    if occupied:
        shutil.rmtree(split_dir)
    split_dir.mkdir(parents=True, exist_ok=True)
    if scene_config.intrinsics is None:
        K = default_intrinsics(width, height, scene_config.focal)
    else:
        K = np.asarray(scene_config.intrinsics, dtype=np.float64).reshape(3, 3)
    write_camera(out_dir, K, width, height)
    _write_info(out_dir, objects, num_images, (width, height), seed, scene_config, depth_noise, split)

    bar = tqdm(total=num_images, desc="uni6d synth", unit="img", disable=not progress, file=sys.stderr)
    entries: List[dict] = []
    workers = min(workers, num_images)
    if workers == 1:
        for index in range(num_images):
            entries.append(_make_image(index))
            bar.update()
    else:
        import multiprocessing

        context = multiprocessing.get_context("spawn")
        chunksize = max(1, min(8, num_images // (4 * workers)))
        with context.Pool(workers, initializer=_init_pool_worker, initargs=init_args) as pool:
            for entry in pool.imap_unordered(_make_image, range(num_images), chunksize=chunksize):
                entries.append(entry)
                bar.update()
    bar.close()

    for scene_id in sorted({e["scene_id"] for e in entries}):
        write_scene_json(split_dir / f"{scene_id:06d}", [e for e in entries if e["scene_id"] == scene_id])
    return split_dir


def _write_info(out_dir, objects, num_images, size, seed, scene_config, depth_noise, split) -> None:
    info = {
        "generator": "uni6d_tv.synth",
        "split": split,
        "num_images": num_images,
        "width": size[0],
        "height": size[1],
        "seed": seed,
        "depth_scale": DEPTH_SCALE,
        "units": "BOP: millimetres in the JSON files and models; depth png * depth_scale = mm",
        "objects": {str(obj.obj_id): obj.name for obj in objects},
        "scene_config": scene_config.settings(),
        "depth_noise": depth_noise.settings(),
    }
    (out_dir / "synth_info.json").write_text(json.dumps(info, indent=2))
