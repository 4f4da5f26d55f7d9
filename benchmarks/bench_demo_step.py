"""The demo's training step at several FPN widths, against torchvision's 256, in one process.

``uni6d demo --quick`` trains ``uni6d_resnet18_fpn`` from scratch on 192x144 images, where the
FPN and RPN convolutions and the RoI-Align backward over 256 channels are most of a step. This
builds the quick demo's model (:meth:`uni6d_tv.demo.DemoSettings.model_spec`) at each width of
``--widths``, on batches of the demo's own synthetic scenes, and times alternating training
steps (forward, ``sum(losses).backward()``, an SGD step). Reported: the median step of each
width and its ratio to the 256-channel model's.

    python benchmarks/bench_demo_step.py [--widths 256 128 64] [--repeats 5] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import alternate, median_ms, start_run  # noqa: E402
from uni6d_tv.datasets import BOPDataset  # noqa: E402
from uni6d_tv.demo import DEMO_SPLIT, DemoSettings, demo_objects  # noqa: E402
from uni6d_tv.engine.data import collate_fn  # noqa: E402
from uni6d_tv.engine.device import to_device  # noqa: E402
from uni6d_tv.frame import ChannelConfig  # noqa: E402
from uni6d_tv.synth.generate import generate_dataset  # noqa: E402
from uni6d_tv.synth.scene import SceneConfig  # noqa: E402

_BASELINE_WIDTH = 256


def demo_batches(settings: DemoSettings, num_batches: int):
    """``num_batches`` training batches of the demo's scenes, and the dataset they came from."""
    data, batch_size = settings.data, settings.train.batch_size
    objects, _ = demo_objects(data.objects, data.pattern_cycles, data.texture)
    root = Path(tempfile.mkdtemp(prefix="uni6d_bench_demo_"))
    num_images = num_batches * batch_size
    generate_dataset(
        root, num_images=num_images, size=data.image_size, objects=objects, seed=0, workers=1,
        scene_config=SceneConfig(objects_per_image=data.objects_per_image, background=data.background),
        split=DEMO_SPLIT, images_per_scene=num_images, save_clean_depth=False, progress=False,
    )  # fmt: skip
    label_map = {obj.obj_id: label for label, obj in enumerate(objects, start=1)}
    dataset = BOPDataset(root, DEMO_SPLIT, label_map=label_map)
    samples = [dataset[i] for i in range(num_images)]
    batches = [collate_fn(samples[i : i + batch_size]) for i in range(0, num_images, batch_size)]
    return batches, dataset, samples


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--widths", type=int, nargs="+", default=[256, 128, 64], help="FPN widths to time")
    parser.add_argument("--batches", type=int, default=4, help="batches of the demo's batch size per timed run")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each width")
    parser.add_argument("--warmup", type=int, default=1, help="untimed rounds first")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    args, device = start_run(parser, argv)
    widths = list(dict.fromkeys([_BASELINE_WIDTH, *args.widths]))
    settings = DemoSettings.quick()
    batches, dataset, samples = demo_batches(settings, args.batches)
    width, height = settings.data.image_size
    channels = ChannelConfig.from_frames((frame for frame, _ in samples), reference_size=(width, height))
    heads = settings.model.kwargs
    print(f"the quick demo's model and {len(batches)} batches of {settings.train.batch_size} {width}x{height} scenes; "
          f"heads {heads['mask_head_layers']}, representation {heads['representation_size']}")  # fmt: skip

    def steps(model, optimizer):
        def run():
            for frames, targets in batches:
                losses = model(to_device(list(frames), device), to_device(list(targets), device))
                optimizer.zero_grad()
                sum(losses.values()).backward()
                optimizer.step()

        return run

    runs = {}
    for fpn in widths:
        torch.manual_seed(0)
        wider = replace(settings, model=settings.model.replace_kwargs(fpn_channels=fpn))
        model = wider.model_spec(dataset, channels=channels).build().to(device).train()
        optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-3, momentum=0.9)
        runs[f"fpn {fpn}"] = steps(model, optimizer)
    times = alternate(runs, args.repeats, args.warmup, device)
    base = median_ms(times[f"fpn {_BASELINE_WIDTH}"])
    for name, values in times.items():
        per_step = median_ms(values) / len(batches)
        spread = f"min {1e3 * min(values) / len(batches):.0f}, max {1e3 * max(values) / len(batches):.0f}"
        print(f"{name:8s} median {per_step:7.1f} ms/step ({spread})   ratio to fpn {_BASELINE_WIDTH}: "
              f"{median_ms(values) / base:.3f}")  # fmt: skip


if __name__ == "__main__":
    main()
