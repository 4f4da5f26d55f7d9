"""What each realism element of ``uni6d demo --real-frames`` is worth on the real frames.

Each run is the real-frames demo (:meth:`~uni6d_tv.demo.DemoSettings.real`, or that with
``--settings``) with one element of its synthetic training scenes taken away, trained from the
same seed and scored on ROOT's real frames and on its own held-out synthetic images:

- ``all``: every element, the demo as it ships;
- ``painted``: the meshes' own textures replaced by the colour gradient (``own_appearance=False``);
- ``simple_depth``: the depth sensor model fitted to real frames replaced by the simple noise
  (``depth_sensor="simple"``: noise growing with depth, dropouts at depth edges only);
- ``plain_background``: the ``desaturated`` background instead of the room-like ``surfaces``;
- ``no_distractors``: no unlabelled distractor objects (``Realism.distractors = (0, 0)``);
- ``box_faces``: objects resting on a face of their bounding box instead of their stable poses
  (``Realism.stable_poses = False``).

A run's figures are cached as ``<results-dir>/<variant>_seed<S>.json`` with the settings it ran;
a cached run whose settings differ from what this call would run is run again. A finished
``uni6d demo --real-frames`` folder can stand for a run (``--adopt all=DIR``) when its seed and
settings are the run's.

    python benchmarks/sim_to_real_ablation.py --real-frames ROOT [--real-set keyframe] [--seeds 0 1]
    python benchmarks/sim_to_real_ablation.py --real-frames ROOT --adopt all=uni6d_demo
    python benchmarks/sim_to_real_ablation.py --table-only
"""

from __future__ import annotations

import argparse
import json
import statistics
from dataclasses import replace
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

from _common import REPO_ROOT, start_run
from uni6d_tv.demo import DemoData, DemoSettings, run_demo

RESULTS_DIR = REPO_ROOT / "benchmarks" / "results" / "sim_to_real"
SOURCES = ("rt", "abc", "rt+icp", "abc+icp", "auto")

#: variant name -> (what it takes away, the demo data without it)
VARIANTS: Dict[str, Tuple[str, Callable[[DemoData], DemoData]]] = {
    "all": ("nothing: every element", lambda data: data),
    "painted": ("the meshes' own textures (colour gradient instead)", lambda data: replace(data, own_appearance=False)),
    "simple_depth": ("the fitted depth sensor model (simple noise instead)", lambda data: replace(data, depth_sensor="simple")),
    "plain_background": ("the room-like backgrounds (desaturated instead)", lambda data: replace(data, background="desaturated")),
    "no_distractors": ("the distractor objects", lambda data: replace(data, realism=replace(data.realism, distractors=(0, 0)))),
    "box_faces": ("the stable resting poses (bounding-box faces instead)",
                  lambda data: replace(data, realism=replace(data.realism, stable_poses=False))),
}  # fmt: skip


def variant_settings(base: DemoSettings, variant: str) -> DemoSettings:
    """``base`` without the element ``variant`` takes away."""
    if base.data.realism is None and variant in ("no_distractors", "box_faces"):
        raise ValueError(f"variant {variant!r} takes away part of the scenes' realism, and the base settings have none")
    return replace(base, data=VARIANTS[variant][1](base.data))


def _settings_record(settings: DemoSettings) -> dict:
    """``settings`` as JSON data, less what ``run_demo`` sets from its own arguments."""
    record = json.loads(json.dumps(settings.to_dict()))
    for name in ("seed", "device", "progress"):
        record["train"].pop(name, None)
    return record


def figures(section: dict) -> dict:
    """The ablation's figures from a demo summary's top level or its ``"real"`` section, in %."""
    sources = {name: {key: 100.0 * section["pose_sources"][name][key]
                      for key in ("add_s_auc", "add_or_add_s_auc", "add_s_accuracy")}
               for name in SOURCES if name in section["pose_sources"]}  # fmt: skip
    return {
        "bbox_AP50": 100.0 * section["coco"]["bbox"]["AP50"],
        "segm_AP50": 100.0 * section["coco"]["segm"]["AP50"],
        "bop_ar": 100.0 * section["bop"]["bop_ar"],
        "sources": sources,
    }


def record_from_summary(summary: dict, variant: str, settings: DemoSettings) -> dict:
    """A cache record from a finished demo's ``summary.json``.

    Raises:
        ValueError: the summary has no ``"real"`` section, or its settings are not ``settings``.
    """
    if "real" not in summary or summary["real"] is None:
        raise ValueError("the demo summary has no 'real' section: it was not run with --real-frames")
    # fields a summary lacks were added since it ran, with what the real-frames demo did before
    ran = DemoSettings.from_dict(summary["settings"], base=DemoSettings.real())
    if _settings_record(ran) != _settings_record(settings):
        raise ValueError(f"the demo ran other settings than variant {variant!r} of these ones")
    return {
        "variant": variant,
        "seed": summary["seed"],
        "settings": _settings_record(settings),
        "frames": summary["real"]["frames"],
        "source": summary["real"]["source"],
        "seconds": summary["seconds"],
        "real": figures(summary["real"]),
        "synthetic": figures(summary),
    }


def _cache_path(results_dir: Path, variant: str, seed: int) -> Path:
    return results_dir / f"{variant}_seed{seed}.json"


def cached(results_dir: Path, variant: str, seed: int, settings: DemoSettings) -> Optional[dict]:
    """The cached run of ``variant`` at ``seed``, if it ran ``settings``."""
    path = _cache_path(results_dir, variant, seed)
    if not path.is_file():
        return None
    record = json.loads(path.read_text())
    return record if record["settings"] == _settings_record(settings) else None


def run_variant(variant: str, seed: int, settings: DemoSettings, args: argparse.Namespace) -> dict:
    """Run the demo for one variant and seed, cache and return its record."""
    out_dir = args.work_dir / f"{variant}_seed{seed}"
    print(f"running {variant} (without {VARIANTS[variant][0]}), seed {seed}, into {out_dir}", flush=True)
    run_demo(out_dir, settings=settings, seed=seed, device=args.device, overwrite=True, progress=args.progress,
             real_frames=args.real_frames, real_set=args.real_set)  # fmt: skip
    record = record_from_summary(json.loads((out_dir / "summary.json").read_text()), variant, settings)
    _write(args.results_dir, record)
    return record


def _write(results_dir: Path, record: dict) -> None:
    results_dir.mkdir(parents=True, exist_ok=True)
    _cache_path(results_dir, record["variant"], record["seed"]).write_text(json.dumps(record, indent=1) + "\n")


def _cell(values: List[float]) -> str:
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ({' / '.join(f'{v:.1f}' for v in values)})"


def table(records: Sequence[dict], source: str) -> str:
    """The Markdown table: one row per variant, the mean over its seeds (and each seed's value)."""
    by_variant: Dict[str, List[dict]] = {}
    for record in records:
        by_variant.setdefault(record["variant"], []).append(record)
    head = (f"| without | seeds | real AP50 | real ADD-S AUC | real ADD(S) AUC | real ADD-S < 2 cm | real BOP AR "
            f"| best source on real: ADD-S AUC | synthetic ADD-S AUC | synthetic AP50 |")  # fmt: skip
    lines = [f"`{source}` unless named, %:", "", head, "|" + " --- |" * 10]
    for variant in VARIANTS:
        runs = sorted(by_variant.get(variant, []), key=lambda r: r["seed"])
        if not runs:
            continue
        real = [r["real"] for r in runs]
        best = [max(r["sources"].items(), key=lambda item: item[1]["add_s_auc"]) for r in real]
        cells = [
            _cell([f["bbox_AP50"] for f in real]),
            _cell([f["sources"][source]["add_s_auc"] for f in real]),
            _cell([f["sources"][source]["add_or_add_s_auc"] for f in real]),
            _cell([f["sources"][source]["add_s_accuracy"] for f in real]),
            _cell([f["bop_ar"] for f in real]),
            _cell([b[1]["add_s_auc"] for b in best]) + f" `{'/'.join(sorted({b[0] for b in best}))}`",
            _cell([r["synthetic"]["sources"][source]["add_s_auc"] for r in runs]),
            _cell([r["synthetic"]["bbox_AP50"] for r in runs]),
        ]
        name = "nothing" if variant == "all" else VARIANTS[variant][0]
        lines.append(f"| {name} | {', '.join(str(r['seed']) for r in runs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--real-frames", type=Path, help="the YCB-Video or BOP root that `uni6d demo --real-frames` takes")
    parser.add_argument("--real-set", default=None, help="its image set or split (default: the demo's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--only", action="append", choices=sorted(VARIANTS), help="run only these variants (repeatable)")
    parser.add_argument("--settings", default=None, help="JSON overrides of the real-frames demo's settings, as `uni6d demo --settings`")
    parser.add_argument("--adopt", action="append", default=[], metavar="VARIANT=DIR",
                        help="cache a finished `uni6d demo --real-frames` folder as VARIANT's run at its seed")  # fmt: skip
    parser.add_argument("--max-runs", type=int, default=None, help="at most this many new runs in this call")
    parser.add_argument("--table-only", action="store_true", help="print the cached table and run nothing")
    parser.add_argument("--source", default="abc+icp", choices=SOURCES, help="the pose source of the table's columns")
    parser.add_argument("--work-dir", type=Path, default=REPO_ROOT / "runs" / "sim_to_real")
    parser.add_argument("--results-dir", type=Path, default=RESULTS_DIR)
    parser.add_argument("--progress", action="store_true", help="show the demo's progress bars")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--device", default="cpu")
    args, _ = start_run(parser, argv)
    base = DemoSettings.real()
    if args.settings:
        base = DemoSettings.from_dict(json.loads(args.settings), base=base)
    variants = args.only or list(VARIANTS)
    if not args.table_only and args.real_frames is None:
        parser.error("--real-frames ROOT is needed to run (or --table-only)")
    for entry in args.adopt:
        variant, _, folder = entry.partition("=")
        if variant not in VARIANTS or not folder:
            parser.error(f"--adopt takes VARIANT=DIR with VARIANT one of {sorted(VARIANTS)}, got {entry!r}")
        summary = json.loads((Path(folder) / "summary.json").read_text())
        _write(args.results_dir, record_from_summary(summary, variant, variant_settings(base, variant)))
        print(f"adopted {folder} as {variant}, seed {summary['seed']}")

    records, new_runs = [], 0
    for variant in variants:
        settings = variant_settings(base, variant)
        for seed in args.seeds:
            record = cached(args.results_dir, variant, seed, settings)
            if record is None and not args.table_only and (args.max_runs is None or new_runs < args.max_runs):
                record = run_variant(variant, seed, settings, args)
                new_runs += 1
            if record is not None:
                records.append(record)
    if not records:
        print("no run cached yet")
        return
    frames = {r["frames"] for r in records}
    print(f"\n{', '.join(map(str, sorted(frames)))} real frames ({records[0]['source']})\n")
    print(table(records, args.source))


if __name__ == "__main__":
    main()
