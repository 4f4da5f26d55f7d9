"""Where Uni6D's inference time goes against stock Mask R-CNN: ``torch.profiler``, side by side.

The models, image and settings of ``bench_inference.py`` (random weights, K detections kept by
a score threshold below any softmax score). Each round profiles one forward of each model
(alternating which goes first) with ``torch.profiler`` on the CPU (``record_shapes``); every
stage below is a ``record_function`` range opened by forward hooks on the module that runs
it, so its time includes the ops inside. Reported per stage: the median over rounds of its
milliseconds in each model, their difference and the call count; then the ops whose self time
differs most between the models (grouped by op and input shapes). The medians over rounds damp
a load change; on a loaded machine the absolute milliseconds grow, so read the differences
against each other.

    python benchmarks/profile_inference.py [--size 640x480] [--rounds 3] [--threads 1] \
        [--json benchmarks/results/inference_profile.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Callable, Dict, List, Tuple

import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile, record_function

sys.path.insert(0, str(Path(__file__).resolve().parent))

import uni6d_tv.models.transform as uni6d_transform  # noqa: E402
from _common import load_average, start_run  # noqa: E402
from bench_inference import add_model_arguments, build_models, test_image  # noqa: E402
from uni6d_tv import encode_rgbd  # noqa: E402

# (label, module path in the model): the stages a forward runs through, in order; a path
# missing in a model (stock has no RT head) leaves its column empty
_MODULE_STAGES: Tuple[Tuple[str, str], ...] = (
    ("transform (incl. network_input)", "transform"),
    ("backbone body (incl. conv1)", "backbone.body"),
    ("  conv1", "backbone.body.conv1"),
    ("FPN", "backbone.fpn"),
    ("RPN", "rpn"),
    ("RoI heads (all)", "roi_heads"),
    ("  box RoI pool (calls)", "roi_heads.box_roi_pool"),
    ("  box head", "roi_heads.box_head"),
    ("  box predictor", "roi_heads.box_predictor"),
    ("  mask RoI pool", "roi_heads.mask_roi_pool"),
    ("  mask head", "roi_heads.mask_head"),
    ("  mask predictor", "roi_heads.mask_predictor"),
    ("  RT head", "roi_heads.rt_head"),
    ("  RT predictor", "roi_heads.rt_predictor"),
    ("  abc head", "roi_heads.abc_head"),
)
_INPUT = "input (uint8 -> float / encode_rgbd)"
_NETWORK_INPUT = "  network_input"
_POSTPROCESS = "postprocess (paste masks)"
_TOTAL = "whole forward incl. input"
_ORDER = [_TOTAL, _INPUT, *(label for label, _ in _MODULE_STAGES[:1]), _NETWORK_INPUT,
          *(label for label, _ in _MODULE_STAGES[1:]), _POSTPROCESS]  # fmt: skip


def _module(model: nn.Module, path: str):
    try:
        return model.get_submodule(path)
    except AttributeError:
        return None


class _Stages:
    """Opens a ``record_function`` range around each stage of one model while active."""

    def __init__(self, model: nn.Module):
        self.model = model
        self.handles: List = []
        self.open: Dict[int, List] = defaultdict(list)

    def _hooks(self, label: str) -> Tuple[Callable, Callable]:
        def enter(module, args):
            context = record_function(label)
            context.__enter__()
            self.open[id(module)].append(context)

        def leave(module, args, output):
            self.open[id(module)].pop().__exit__(None, None, None)

        return enter, leave

    def __enter__(self):
        for label, path in _MODULE_STAGES:
            module = _module(self.model, path)
            if module is not None:
                enter, leave = self._hooks(label)
                self.handles += [module.register_forward_pre_hook(enter), module.register_forward_hook(leave)]
        transform = self.model.transform
        postprocess = transform.postprocess

        def timed_postprocess(*args, **kwargs):
            with record_function(_POSTPROCESS):
                return postprocess(*args, **kwargs)

        transform.postprocess = timed_postprocess
        self.handles.append(_Restore(lambda: delattr(transform, "postprocess")))
        original = uni6d_transform.network_input

        def timed_network_input(frames, config):
            with record_function(_NETWORK_INPUT):
                return original(frames, config)

        uni6d_transform.network_input = timed_network_input
        self.handles.append(_Restore(lambda: setattr(uni6d_transform, "network_input", original)))
        return self

    def __exit__(self, *exc):
        for handle in reversed(self.handles):
            handle.remove()
        self.handles = []


class _Restore:
    def __init__(self, undo: Callable[[], None]):
        self.remove = undo


def _profile_once(run: Callable[[], None]) -> Tuple[Dict[str, Tuple[float, int]], Dict[Tuple[str, str], float]]:
    """One profiled call: ``{stage: (ms, calls)}`` and ``{(op, input shapes): self ms}``."""
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        with record_function(_TOTAL):
            run()
    stages = {}
    for event in prof.key_averages():
        if event.key in _ORDER:
            stages[event.key] = (event.cpu_time_total / 1e3, event.count)
    ops = {}
    for event in prof.key_averages(group_by_input_shape=True):
        if event.key.startswith("aten::") and event.self_cpu_time_total > 0:
            ops[(event.key, str(event.input_shapes))] = event.self_cpu_time_total / 1e3
    return stages, ops


def main(argv=None) -> Dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_model_arguments(parser)
    parser.add_argument("--rounds", type=int, default=3, help="profiled forwards of each model (default 3)")
    parser.add_argument("--top-ops", type=int, default=15, help="ops listed by their difference (default 15)")
    parser.add_argument("--json", type=Path, default=None, help="also write the tables here as JSON")
    args, device = start_run(parser, argv)
    if device.type != "cpu":
        parser.error("the profile is of the CPU: run it with --device cpu")
    load_start = load_average()
    torch.manual_seed(0)
    width, height = args.size
    models = build_models(args, device)
    rgb, depth, K = test_image(width, height)
    rgb_host, depth_host = torch.from_numpy(rgb), torch.from_numpy(depth)

    def run_stock():
        with torch.inference_mode():
            with record_function(_INPUT):
                image = rgb_host.permute(2, 0, 1).float().div_(255.0)
            models["stock"]([image])

    def run_uni6d():
        with torch.inference_mode():
            with record_function(_INPUT):
                frame = encode_rgbd(rgb_host, depth_host, K)
            models["uni6d"]([frame])

    runs = {"stock": run_stock, "uni6d": run_uni6d}
    for run in runs.values():  # warm-up: conv1's cache, allocator, lazy initialisation
        run()
    stages = {name: defaultdict(list) for name in runs}
    ops = {name: defaultdict(list) for name in runs}
    cpu_seconds = {name: [] for name in runs}
    for round_index in range(args.rounds):
        for name in list(runs) if round_index % 2 == 0 else list(runs)[::-1]:
            with _Stages(models[name]):
                started = time.process_time()
                round_stages, round_ops = _profile_once(runs[name])
                cpu_seconds[name].append(time.process_time() - started)
            for key, value in round_stages.items():
                stages[name][key].append(value)
            for key, value in round_ops.items():
                ops[name][key].append(value)

    def median_stage(name, key):
        values = stages[name].get(key)
        if not values:
            return None, 0
        return statistics.median(v[0] for v in values), values[0][1]

    print(f"input {width}x{height}, {args.arch}-FPN, K = {args.detections}, Uni6D channels "
          f"{models['uni6d'].channels.describe()}, {args.rounds} profiled rounds each (medians)")
    print(f"{'stage':38}{'stock ms':>10}{'Uni6D ms':>10}{'diff ms':>10}{'calls':>7}")
    rows = []
    for key in _ORDER:
        (stock_ms, stock_calls), (uni6d_ms, uni6d_calls) = median_stage("stock", key), median_stage("uni6d", key)
        diff = None if stock_ms is None or uni6d_ms is None else uni6d_ms - stock_ms
        calls = f"{stock_calls}/{uni6d_calls}"
        rows.append({"stage": key.strip(), "stock_ms": stock_ms, "uni6d_ms": uni6d_ms, "diff_ms": diff, "calls": calls})
        cell = lambda v: f"{v:>10.1f}" if v is not None else f"{'-':>10}"  # noqa: E731
        print(f"{key:38}{cell(stock_ms)}{cell(uni6d_ms)}{cell(diff if diff is not None else uni6d_ms)}{calls:>7}")
    stock_cpu, uni6d_cpu = (statistics.median(cpu_seconds[n]) for n in runs)
    print(f"process CPU time a forward (median, profiler on): stock {1e3 * stock_cpu:.1f} ms, "
          f"Uni6D {1e3 * uni6d_cpu:.1f} ms, ratio {uni6d_cpu / stock_cpu:.3f}")

    median_ops = {name: {k: statistics.median(v) for k, v in ops[name].items()} for name in runs}
    keys = set(median_ops["stock"]) | set(median_ops["uni6d"])
    differences = sorted(
        ((median_ops["uni6d"].get(k, 0.0) - median_ops["stock"].get(k, 0.0), k) for k in keys),
        key=lambda item: -abs(item[0]),
    )[: args.top_ops]
    print(f"ops whose self time differs most (op, input shapes; medians):")
    print(f"{'op':28}{'stock ms':>10}{'Uni6D ms':>10}{'diff ms':>10}  input shapes")
    top = []
    for diff, (op, shapes) in differences:
        stock_ms, uni6d_ms = median_ops["stock"].get((op, shapes), 0.0), median_ops["uni6d"].get((op, shapes), 0.0)
        top.append({"op": op, "input_shapes": shapes, "stock_ms": stock_ms, "uni6d_ms": uni6d_ms, "diff_ms": diff})
        print(f"{op:28}{stock_ms:>10.1f}{uni6d_ms:>10.1f}{diff:>10.1f}  {shapes[:90]}")
    load_end = load_average()
    print(f"load average at end: {load_end}")
    result = {
        "command": " ".join(sys.argv),
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "settings": {"size": f"{width}x{height}", "arch": args.arch, "detections": args.detections,
                     "threads": torch.get_num_threads(), "rounds": args.rounds, "channels": args.channels},
        "load_average": {"start": load_start, "end": load_end},
        "process_cpu_ms": {"stock": 1e3 * stock_cpu, "uni6d": 1e3 * uni6d_cpu},
        "stages": rows,
        "top_ops": top,
    }  # fmt: skip
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.json}")
    return result


if __name__ == "__main__":
    main()
