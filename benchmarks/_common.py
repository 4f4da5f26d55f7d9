"""What the benchmark scripts share: the run start and header, alternating timing, synthetic samples.

Timings on a shared machine drift with the load, so every ratio is measured in one process
with the runs of the candidate and its baseline alternating (A, B, A, B, ...) and compared by
their medians: a load change then hits both alike. Every script prints its command line, the
machine and the load average, so a figure can be traced to how it was made.
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import torch

from uni6d_tv.engine.device import synchronize

__all__ = [
    "REPO_ROOT",
    "SHARED_YCBV_MODELS",
    "cpu_model",
    "load_average",
    "print_header",
    "start_run",
    "alternate",
    "median_ms",
    "synchronize",
    "synthetic_samples",
    "stock_inputs",
]

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_YCBV_MODELS = REPO_ROOT.parent / "shared" / "data" / "ycbv" / "models"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load_average() -> str:
    """The 1, 5 and 15 minute load averages, as ``"1.23 0.98 0.50"`` (``"n/a"`` off Unix)."""
    try:
        return " ".join(f"{x:.2f}" for x in os.getloadavg())
    except (AttributeError, OSError):
        return "n/a"


def print_header(device: torch.device, extra: str = "") -> None:
    """Print the command line, the date, the machine, torch's threads and the load."""
    print(f"command: {' '.join(shlex.quote(a) for a in [sys.executable, *sys.argv])}")
    print(f"date: {time.strftime('%Y-%m-%d %H:%M:%S %Z')}")
    machine = f"{cpu_model()}, {os.cpu_count()} logical cores, torch {torch.__version__} ({torch.get_num_threads()} threads)"
    if device.type == "cuda":
        machine += f", GPU {torch.cuda.get_device_name(device)}"
    print(f"machine: {machine}, python {platform.python_version()}{extra}")
    print(f"load average at start: {load_average()}")


def start_run(
    parser: argparse.ArgumentParser, argv: Optional[Sequence[str]] = None
) -> Tuple[argparse.Namespace, torch.device]:
    """Parse ``argv``, apply ``--threads``, check ``--device`` and print the run header.

    Args:
        parser (ArgumentParser): the script's parser; it defines ``--threads`` and ``--device``.
        argv (Sequence[str], optional): the arguments (default ``sys.argv[1:]``).

    Returns:
        tuple[Namespace, torch.device]: the parsed arguments and the device.
    """
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda but CUDA is not available")
    print_header(device)
    return args, device


def alternate(
    runs: Mapping[str, Callable[[], Optional[Mapping[str, float]]]],
    repeats: int,
    warmup: int,
    device: torch.device,
) -> Dict[str, List[float]]:
    """Time each callable ``repeats`` times, interleaved, after ``warmup`` untimed rounds.

    The order within a round alternates (A B, B A, ...) so neither run always follows the
    other. A callable may return extra named durations in seconds (e.g. a stage it timed
    inside); they are collected under ``"<name>/<key>"``.

    Returns:
        dict[str, list[float]]: seconds per run (and per returned stage).
    """
    names = list(runs)
    times: Dict[str, List[float]] = {}
    for round_index in range(warmup + repeats):
        order = names if round_index % 2 == 0 else names[::-1]
        for name in order:
            synchronize(device)
            start = time.perf_counter()
            stages = runs[name]()
            synchronize(device)
            elapsed = time.perf_counter() - start
            if round_index >= warmup:
                times.setdefault(name, []).append(elapsed)
                for key, value in (stages or {}).items():
                    times.setdefault(f"{name}/{key}", []).append(value)
    return times


def median_ms(values: Sequence[float]) -> float:
    return 1e3 * statistics.median(values)


def synthetic_samples(
    num_images: int,
    size: Tuple[int, int],
    *,
    models_dir: Optional[Path] = None,
    obj_ids: Optional[Sequence[int]] = None,
    seed: int = 0,
    objects_per_image: Tuple[int, int] = (3, 6),
):
    """Render ``num_images`` synthetic scenes and load them back as Uni6D samples.

    Uses ``uni6d_tv.synth`` in this process and ``BOPDataset`` to read the result, so the
    samples are exactly what training sees: ``encode_rgbd`` frames and targets with boxes,
    masks, labels, rotations, translations and ``obj_coords``.

    Returns:
        tuple[list, BOPDataset]: the ``(frame, target)`` samples and the dataset they came from.
    """
    from uni6d_tv.datasets import BOPDataset
    from uni6d_tv.synth.generate import generate_dataset
    from uni6d_tv.synth.objects import default_objects, load_models_dir
    from uni6d_tv.synth.scene import SceneConfig

    objects = load_models_dir(models_dir, obj_ids=obj_ids, texture_size=256) if models_dir else default_objects()
    if obj_ids is not None and not models_dir:
        objects = [o for o in objects if o.obj_id in set(obj_ids)]
    objects_per_image = (min(objects_per_image[0], len(objects)), min(objects_per_image[1], len(objects)))
    root = Path(tempfile.mkdtemp(prefix="uni6d_bench_"))
    generate_dataset(
        root,
        num_images=num_images,
        size=size,
        objects=objects,
        seed=seed,
        workers=1,
        scene_config=SceneConfig(objects_per_image=objects_per_image),
        progress=False,
    )
    dataset = BOPDataset(root, "train_synt")
    return [dataset[i] for i in range(len(dataset))], dataset


def stock_inputs(frames: Sequence[torch.Tensor]) -> List[torch.Tensor]:
    """The RGB channels of frames as plain ``[3, H, W]`` tensors, for stock Mask R-CNN."""
    return [f.as_subclass(torch.Tensor)[:3].contiguous() for f in frames]
