"""Peak memory of inference and of a training step, Uni6D against stock Mask R-CNN, on the same input.

Each of the four measurements (stock / Uni6D x inference / training) runs in a fresh
subprocess, so that one's peak, allocator caches and freed-but-kept pages never count for
another. In each, the model is built, moved to the device and given its input first, and one
inference call on a 64x48 image sets up the libraries; then

* on the CPU: the process's resident set is read (``VmRSS``), its high-water mark reset
  (``/proc/self/clear_refs``), the runs made, and the high-water mark read (``VmHWM``).
  Reported: **peak RSS during the runs minus RSS before them**, i.e. what the runs add on top
  of the built model and its input;
* on a GPU: ``torch.cuda.max_memory_allocated`` during the runs minus
  ``torch.cuda.memory_allocated`` before them (and the same for what the caching allocator
  reserved).

The runs: ``--calls`` (default 2) inference calls, or ``--calls`` training steps (forward,
``sum(losses).backward()``, SGD step with momentum); the first step allocates the gradients
and the momentum buffers, which persist, so they are counted, as are caches kept across
calls (Uni6D's conv1 keeps its response to the position channels). Inference uses the inputs
of ``bench_inference.py`` (a random 640x480 image and a depth plane, random weights, 100
detections kept by both), training those of ``bench_train.py`` (a batch of rendered synthetic
scenes). Targets (issue 14): inference <= 1.10x stock, training step <= 1.20x.

    python benchmarks/bench_memory.py [--size 640x480] [--batch 2] [--fg-iou-thresh 0.05] [--device cuda]
"""

from __future__ import annotations

import argparse
import ctypes
import gc
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_inference  # noqa: E402
import bench_train  # noqa: E402
from _common import SHARED_YCBV_MODELS, load_average, start_run, stock_inputs, synchronize, synthetic_samples  # noqa: E402
from bench_inference import parse_size  # noqa: E402
from uni6d_tv import encode_rgbd  # noqa: E402
from uni6d_tv.datasets import BOPDataset  # noqa: E402

_MODES = ("inference", "training")
_MODELS = ("stock", "uni6d")


def _proc_status_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def _release_freed_memory() -> None:
    """Collect garbage and hand glibc's freed pages back, so that RSS is what is live."""
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _inference_run(model_name: str, args, device: torch.device):
    build_args = SimpleNamespace(
        size=args.size, min_size=None, max_size=None, detections=100, num_classes=22, arch=args.arch,
        channels=args.channels, channels_last=False, compile=False, rpn_nms_thresh=0.7,
    )
    model = bench_inference.build_models(build_args, device)[model_name]
    rgb, depth, K = bench_inference.test_image(*args.size)
    rgb, depth = torch.from_numpy(rgb).to(device), torch.from_numpy(depth).to(device)
    image = encode_rgbd(rgb, depth, K) if model_name == "uni6d" else rgb.permute(2, 0, 1).float().div(255.0)

    def run():
        with torch.inference_mode():
            out = model([image])
        if len(out[0]["boxes"]) != 100:
            raise RuntimeError(f"{model_name} kept {len(out[0]['boxes'])} detections, not 100")

    return model, run


def _training_run(model_name: str, args, device: torch.device):
    dataset = BOPDataset(args.scenes, "train_synt")
    samples = [dataset[i] for i in range(len(dataset))]
    frames = [f.to(device) for f, _ in samples]
    targets = [{k: v.to(device) for k, v in t.items() if isinstance(v, torch.Tensor)} for _, t in samples]
    build_args = SimpleNamespace(
        size=args.size, min_size=None, max_size=None, fg_iou_thresh=args.fg_iou_thresh, channels=args.channels,
        arch=args.arch,
    )
    torch.manual_seed(0)
    model = bench_train.build_models(build_args, dataset.classes.num_classes, dataset.classes.object_points(), dataset.classes.symmetric)
    model = model[model_name].train().to(device)
    if model_name == "stock":
        images = stock_inputs(frames)
        targets = [{k: t[k] for k in ("boxes", "labels", "masks")} for t in targets]
    else:
        images = frames
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-4, momentum=0.9)

    def run():
        loss = sum(model(list(images), [dict(t) for t in targets]).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return model, run


def _warm_up(model: torch.nn.Module, model_name: str, device: torch.device) -> None:
    """One inference call on a 64x48 image, so that the libraries' one-time set-up (thread
    pools, kernels, allocator arenas) is not counted as the model's memory."""
    rgb, depth, K = bench_inference.test_image(64, 48)
    rgb, depth = torch.from_numpy(rgb).to(device), torch.from_numpy(depth).to(device)
    image = encode_rgbd(rgb, depth, K) if model_name == "uni6d" else rgb.permute(2, 0, 1).float().div(255.0)
    training = model.training
    with torch.inference_mode():
        model.eval()([image])
    model.train(training)


def measure(model_name: str, mode: str, args, device: torch.device) -> dict:
    """Build, then measure what ``args.calls`` runs add to memory, in this process."""
    model, run = (_inference_run if mode == "inference" else _training_run)(model_name, args, device)
    _warm_up(model, model_name, device)
    _release_freed_memory()
    result = {"model": model_name, "mode": mode, "calls": args.calls}
    if device.type == "cuda":
        synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        allocated, reserved = torch.cuda.memory_allocated(device), torch.cuda.memory_reserved(device)
    else:
        before = _proc_status_kib("VmRSS")
        Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
    for _ in range(args.calls):
        run()
    if device.type == "cuda":
        synchronize(device)
        result["cuda_peak_allocated_mib"] = (torch.cuda.max_memory_allocated(device) - allocated) / 2**20
        result["cuda_peak_reserved_mib"] = (torch.cuda.max_memory_reserved(device) - reserved) / 2**20
        result["cuda_model_and_input_mib"] = allocated / 2**20
    else:
        result["rss_peak_minus_before_mib"] = (_proc_status_kib("VmHWM") - before) / 1024
        result["rss_before_mib"] = before / 1024
    return result


def _child(args, device) -> None:
    print("RESULT " + json.dumps(measure(args.model, args.mode, args, device)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=parse_size, default=(640, 480), help="WIDTHxHEIGHT (default 640x480)")
    parser.add_argument("--batch", type=int, default=2, help="training images per step")
    parser.add_argument("--calls", type=int, default=2, help="inference calls or training steps measured")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--channels", default="all", help="Uni6D channel spec (default all)")
    parser.add_argument("--arch", choices=("resnet50", "resnet18"), default="resnet50")
    parser.add_argument("--fg-iou-thresh", type=float, default=0.05,
                        help="RoI foreground IoU of the training step (default 0.05: the positive quota full, "
                        "as a trained RPN fills it; see bench_train.py)")
    parser.add_argument("--models", type=Path, default=None,
                        help=f"mesh folder for the training scenes (default {SHARED_YCBV_MODELS} when present)")
    parser.add_argument("--modes", nargs="+", choices=_MODES, default=list(_MODES))
    parser.add_argument("--device", default="cpu")
    # the measuring subprocess's own arguments
    parser.add_argument("--model", choices=_MODELS, help=argparse.SUPPRESS)
    parser.add_argument("--mode", choices=_MODES, help=argparse.SUPPRESS)
    parser.add_argument("--scenes", type=Path, help=argparse.SUPPRESS)
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--model" in argv:
        args = parser.parse_args(argv)
        torch.set_num_threads(args.threads)
        _child(args, torch.device(args.device))
        return
    args, device = start_run(parser, argv)
    if device.type == "cpu" and not Path("/proc/self/clear_refs").exists():
        parser.error("the CPU measurement reads /proc/self/status and resets VmHWM: it needs Linux")
    scenes = None
    if "training" in args.modes:
        models_dir = args.models or (SHARED_YCBV_MODELS if SHARED_YCBV_MODELS.is_dir() else None)
        _, dataset = synthetic_samples(args.batch, args.size, models_dir=models_dir, seed=0)
        scenes = dataset.root
    results = {}
    for mode in args.modes:
        for model_name in _MODELS:
            child = [sys.executable, __file__, *argv, "--model", model_name, "--mode", mode]
            if scenes is not None:
                child += ["--scenes", str(scenes)]
            done = subprocess.run(child, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"the {model_name} {mode} measurement failed:\n{done.stderr}")
            line = next(x for x in done.stdout.splitlines() if x.startswith("RESULT "))
            results[mode, model_name] = json.loads(line[len("RESULT "):])
    key = "cuda_peak_allocated_mib" if device.type == "cuda" else "rss_peak_minus_before_mib"
    what = ("torch.cuda.max_memory_allocated during the calls minus memory_allocated before them"
            if device.type == "cuda" else "peak RSS (VmHWM) during the calls minus RSS (VmRSS) before them")
    print(f"input {args.size[0]}x{args.size[1]}, {args.arch}-FPN, device {device}, Uni6D channels {args.channels}; "
          f"training: batch {args.batch}, fg_iou_thresh {args.fg_iou_thresh}; {args.calls} calls/steps each, "
          f"each measurement in a fresh process after building the model and its input")
    print(f"reported: {what}")
    print(f"{'':12}{'stock MiB':>11}{'Uni6D MiB':>11}{'ratio':>8}   (model + input before: stock, Uni6D MiB)  target")
    for mode, target in (("inference", 1.10), ("training", 1.20)):
        if mode not in args.modes:
            continue
        stock, uni6d = results[mode, "stock"], results[mode, "uni6d"]
        base_key = "cuda_model_and_input_mib" if device.type == "cuda" else "rss_before_mib"
        print(f"{mode:12}{stock[key]:>11.1f}{uni6d[key]:>11.1f}{uni6d[key] / stock[key]:>8.3f}   "
              f"({stock[base_key]:.0f}, {uni6d[base_key]:.0f}){'':27}<= {target:.2f}")
    print(f"load average at end: {load_average()}")


if __name__ == "__main__":
    main()
