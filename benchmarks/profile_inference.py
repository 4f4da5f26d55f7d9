"""Where Uni6D's inference time goes against stock Mask R-CNN: ``torch.profiler``, side by side.

The models, image and settings of ``bench_inference.py`` (random weights, K detections kept by
a score threshold below any softmax score). Each round profiles one forward of each model
(alternating which goes first) with ``torch.profiler`` on the CPU (``record_shapes``); every
stage below is a ``record_function`` range opened by forward hooks on the module that runs
it, so its time includes the ops inside. Reported per stage: the median over rounds of its
milliseconds in each model, on the profiler's (wall) clock and on the process CPU clock over the
same range, their differences and the call counts; then, per stage, the part of that CPU time
spent in the kernel and the minor page faults (a fresh allocation too large for the allocator
to keep is mapped anew and faulted in page by page on every call); then the ops whose self time
differs most between the models (grouped by op and input shapes). On a shared machine the CPU
clock is the steadier one (it leaves out the time other processes hold the cores), and a stage
both models run alike shows how far the load alone moves a difference.

    python benchmarks/profile_inference.py [--size 640x480] [--rounds 3] [--threads 1] \
        [--json benchmarks/results/inference_profile.json]
"""

from __future__ import annotations

import argparse
import json
import resource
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


def _system_and_faults() -> Tuple[float, int]:
    """The process's kernel CPU seconds and minor page faults so far."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_stime, usage.ru_minflt


class _Stage:
    """A ``record_function`` range that also adds the process CPU time it took to ``cpu_ms[label]``,
    the kernel's part of it to ``sys_ms[label]`` and its minor page faults to ``faults[label]``."""

    def __init__(self, label: str, cpu_ms: Dict[str, float], sys_ms: Dict[str, float], faults: Dict[str, int]):
        self.label, self.cpu_ms, self.sys_ms, self.faults = label, cpu_ms, sys_ms, faults
        self.range = record_function(label)

    def __enter__(self):
        self.range.__enter__()
        self.started = time.process_time()
        self.started_system, self.started_faults = _system_and_faults()
        return self

    def __exit__(self, *exc):
        system, faults = _system_and_faults()
        self.cpu_ms[self.label] = self.cpu_ms.get(self.label, 0.0) + 1e3 * (time.process_time() - self.started)
        self.sys_ms[self.label] = self.sys_ms.get(self.label, 0.0) + 1e3 * (system - self.started_system)
        self.faults[self.label] = self.faults.get(self.label, 0) + faults - self.started_faults
        self.range.__exit__(*exc)


class _Stages:
    """While active, runs each stage of one model inside a :class:`_Stage`; ``cpu_ms``, ``sys_ms``
    and ``faults`` collect their CPU times, kernel times and minor page faults."""

    def __init__(self, model: nn.Module):
        self.model = model
        self.undo: List[Callable[[], None]] = []
        self.open: Dict[int, List[_Stage]] = defaultdict(list)
        self.cpu_ms: Dict[str, float] = {}
        self.sys_ms: Dict[str, float] = {}
        self.faults: Dict[str, int] = {}

    def stage(self, label: str) -> _Stage:
        return _Stage(label, self.cpu_ms, self.sys_ms, self.faults)

    def _hooks(self, label: str) -> Tuple[Callable, Callable]:
        def enter(module, args):
            self.open[id(module)].append(self.stage(label).__enter__())

        def leave(module, args, output):
            self.open[id(module)].pop().__exit__(None, None, None)

        return enter, leave

    def _wrap(self, owner, name: str, label: str) -> None:
        original = getattr(owner, name)

        def staged(*args, **kwargs):
            with self.stage(label):
                return original(*args, **kwargs)

        setattr(owner, name, staged)
        self.undo.append(lambda: setattr(owner, name, original))

    def __enter__(self):
        for label, path in _MODULE_STAGES:
            module = _module(self.model, path)
            if module is not None:
                enter, leave = self._hooks(label)
                self.undo += [module.register_forward_pre_hook(enter).remove, module.register_forward_hook(leave).remove]
        self._wrap(self.model.transform, "postprocess", _POSTPROCESS)
        self._wrap(uni6d_transform, "network_input", _NETWORK_INPUT)
        return self

    def __exit__(self, *exc):
        for undo in reversed(self.undo):
            undo()
        self.undo = []


def _profile_once(run: Callable[[_Stages], None], stages: _Stages) -> Tuple[Dict[str, Tuple], Dict[Tuple[str, str], float]]:
    """One profiled call: ``{stage: (wall ms, CPU ms, calls, kernel ms, minor faults)}`` and
    ``{(op, input shapes): self ms}``."""
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        with stages.stage(_TOTAL):
            run(stages)
    result = {}
    for event in prof.key_averages():
        if event.key in _ORDER:
            key = event.key
            result[key] = (event.cpu_time_total / 1e3, stages.cpu_ms[key], event.count, stages.sys_ms[key], stages.faults[key])
    ops = {}
    for event in prof.key_averages(group_by_input_shape=True):
        if event.key.startswith("aten::") and event.self_cpu_time_total > 0:
            ops[(event.key, str(event.input_shapes))] = event.self_cpu_time_total / 1e3
    return result, ops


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

    def run_stock(stages: _Stages):
        with torch.inference_mode():
            with stages.stage(_INPUT):
                image = rgb_host.permute(2, 0, 1).float().div_(255.0)
            models["stock"]([image])

    def run_uni6d(stages: _Stages):
        with torch.inference_mode():
            with stages.stage(_INPUT):
                frame = encode_rgbd(rgb_host, depth_host, K)
            models["uni6d"]([frame])

    runs = {"stock": run_stock, "uni6d": run_uni6d}
    for name, run in runs.items():  # warm-up: conv1's cache, allocator, lazy initialisation
        run(_Stages(models[name]))
    stages = {name: defaultdict(list) for name in runs}
    ops = {name: defaultdict(list) for name in runs}
    for round_index in range(args.rounds):
        for name in list(runs) if round_index % 2 == 0 else list(runs)[::-1]:
            with _Stages(models[name]) as model_stages:
                round_stages, round_ops = _profile_once(runs[name], model_stages)
            for key, value in round_stages.items():
                stages[name][key].append(value)
            for key, value in round_ops.items():
                ops[name][key].append(value)

    def median_stage(name, key):
        """(wall ms, CPU ms, calls, kernel ms, minor faults) of a stage, medians over rounds; Nones
        where the model has no such stage."""
        values = stages[name].get(key)
        if not values:
            return None, None, 0, None, None
        median = lambda index: statistics.median(v[index] for v in values)  # noqa: E731
        return median(0), median(1), values[0][2], median(3), median(4)

    print(f"input {width}x{height}, {args.arch}-FPN, K = {args.detections}, rpn_nms_thresh={args.rpn_nms_thresh}, "
          f"Uni6D channels {models['uni6d'].channels.describe()}, {args.rounds} profiled rounds each (medians); "
          "wall: the profiler's range, CPU: the process CPU clock over the same range")
    print(f"{'stage':38}{'stock':>9}{'Uni6D':>9}{'diff':>9} |{'stock':>9}{'Uni6D':>9}{'diff':>9}{'calls':>7}")
    print(f"{'':38}{'wall ms':>27} |{'CPU ms':>27}")
    rows = []
    cell = lambda v: f"{v:>9.1f}" if v is not None else f"{'-':>9}"  # noqa: E731
    minus = lambda a, b: a - (b or 0.0) if a is not None else None  # noqa: E731
    for key in _ORDER:
        stock_wall, stock_cpu, stock_calls, stock_sys, stock_faults = median_stage("stock", key)
        uni6d_wall, uni6d_cpu, uni6d_calls, uni6d_sys, uni6d_faults = median_stage("uni6d", key)
        wall_diff, cpu_diff = minus(uni6d_wall, stock_wall), minus(uni6d_cpu, stock_cpu)
        calls = f"{stock_calls}/{uni6d_calls}"
        rows.append({"stage": key.strip(), "stock_wall_ms": stock_wall, "uni6d_wall_ms": uni6d_wall,
                     "diff_wall_ms": wall_diff, "stock_cpu_ms": stock_cpu, "uni6d_cpu_ms": uni6d_cpu,
                     "diff_cpu_ms": cpu_diff, "calls": calls, "stock_sys_ms": stock_sys, "uni6d_sys_ms": uni6d_sys,
                     "stock_minor_faults": stock_faults, "uni6d_minor_faults": uni6d_faults})  # fmt: skip
        print(f"{key:38}{cell(stock_wall)}{cell(uni6d_wall)}{cell(wall_diff)} |"
              f"{cell(stock_cpu)}{cell(uni6d_cpu)}{cell(cpu_diff)}{calls:>7}")
    total_stock, total_uni6d = median_stage("stock", _TOTAL), median_stage("uni6d", _TOTAL)
    print(f"ratio Uni6D / stock with the profiler on: wall {total_uni6d[0] / total_stock[0]:.3f}, "
          f"CPU {total_uni6d[1] / total_stock[1]:.3f}")

    print("of that CPU time, the kernel's (page faults, mapping and unmapping memory), and the minor page faults:")
    print(f"{'stage':38}{'stock':>9}{'Uni6D':>9}{'diff':>9} |{'stock':>9}{'Uni6D':>9}{'diff':>9}")
    print(f"{'':38}{'kernel CPU ms':>27} |{'minor page faults':>27}")
    count = lambda v: f"{v:>9.0f}" if v is not None else f"{'-':>9}"  # noqa: E731
    for row, key in zip(rows, _ORDER):
        stock_sys, uni6d_sys = row["stock_sys_ms"], row["uni6d_sys_ms"]
        stock_faults, uni6d_faults = row["stock_minor_faults"], row["uni6d_minor_faults"]
        print(f"{key:38}{cell(stock_sys)}{cell(uni6d_sys)}{cell(minus(uni6d_sys, stock_sys))} |"
              f"{count(stock_faults)}{count(uni6d_faults)}{count(minus(uni6d_faults, stock_faults))}")

    median_ops = {name: {k: statistics.median(v) for k, v in ops[name].items()} for name in runs}
    keys = set(median_ops["stock"]) | set(median_ops["uni6d"])
    differences = sorted(
        ((median_ops["uni6d"].get(k, 0.0) - median_ops["stock"].get(k, 0.0), k) for k in keys),
        key=lambda item: -abs(item[0]),
    )[: args.top_ops]
    print("ops whose self time differs most (op, input shapes; medians):")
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
                     "rpn_nms_thresh": args.rpn_nms_thresh,
                     "threads": torch.get_num_threads(), "rounds": args.rounds, "channels": args.channels},
        "load_average": {"start": load_start, "end": load_end},
        "ratio_with_profiler": {"wall": total_uni6d[0] / total_stock[0], "cpu": total_uni6d[1] / total_stock[1]},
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
