"""The Uni6D paper's two ablation tables in miniature, on synthetic YCB-Video scenes.

Table 1, input channels: RGB-D; RGB-D+UV; +XY; +PE; +NRM; all five; all five with the abc
head trained (λ1 = 1; every other run has λ1 = 0, so the abc head runs but does not learn,
which keeps the compute of every run the same).
Table 2, spatial augmentation (flips, crop, resize) without UV (RGB-D) and with UV
(RGB-D+UV), each with and without it; the runs without augmentation are Table 1's.

The paper predicts (1) translation collapses without UV or XY, because RoI-Align pools an
object's features without saying where in the image they came from, and (2) spatial
augmentation hurts without UV (a moved pixel no longer tells where it was) and not with it.

Every run trains the same light model (ResNet-18-FPN with narrow heads, see
``recipe``) from the same seed for the same number of steps on the same scenes (the
thread count, ``--threads``, is recorded with each result), then is scored on held-out scenes
with ADD-S AUC, ADD(S) AUC, the mean translation error and its per-axis break-down next to
that of always predicting the mean training translation. Each run's result is cached as ``benchmarks/results/ablation/<run>.json``
and its training is resumable (``<work-dir>/<run>/last.pt``), so the table can be completed
in parts; the script prints the table from the cached results.

    python benchmarks/ablation.py                      # every run still missing, then the tables
    python benchmarks/ablation.py --only rgbd --only all
    python benchmarks/ablation.py --max-runs 2         # at most two new runs in this call
    python benchmarks/ablation.py --table-only         # just print the cached tables
    python benchmarks/ablation.py --threads 1          # on a machine shared with other jobs
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple

import torch
from torch.utils.data import Dataset

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import REPO_ROOT, SHARED_YCBV_MODELS, cpu_model, load_average  # noqa: E402
from bench_inference import parse_size  # noqa: E402
from uni6d_tv.datasets import BOPDataset, YCBV_SYMMETRIC_IDS  # noqa: E402
from uni6d_tv.engine import ModelArgs, Recipe, TrainConfig, train_recipe  # noqa: E402
from uni6d_tv.engine.config import scaled_paper_schedule  # noqa: E402
from uni6d_tv.engine.evaluate import evaluate  # noqa: E402
from uni6d_tv.frame import ChannelConfig  # noqa: E402
from uni6d_tv.transforms import Uni6DPresetTrain  # noqa: E402

RESULTS_DIR = REPO_ROOT / "benchmarks" / "results" / "ablation"


@dataclass(frozen=True)
class Run:
    """One ablation run: the channels the network sees, the abc loss weight, augmentation."""

    name: str
    channels: str
    abc_weight: float = 0.0
    spatial_augmentation: bool = False


RUNS: Tuple[Run, ...] = (
    Run("rgbd", "rgbd"),
    Run("all", "all"),
    Run("rgbd+uv", "rgbd+uv"),
    Run("rgbd+xy", "rgbd+xy"),
    Run("rgbd+aug", "rgbd", spatial_augmentation=True),
    Run("rgbd+uv+aug", "rgbd+uv", spatial_augmentation=True),
    Run("rgbd+pe", "rgbd+pe"),
    Run("rgbd+nrm", "rgbd+nrm"),
    Run("all+abc", "all", abc_weight=1.0),
)
RUNS_BY_NAME = {run.name: run for run in RUNS}
CHANNEL_TABLE = ("rgbd", "rgbd+uv", "rgbd+xy", "rgbd+pe", "rgbd+nrm", "all", "all+abc")
AUGMENTATION_TABLE = (("rgbd", "rgbd+aug"), ("rgbd+uv", "rgbd+uv+aug"))


@dataclass(frozen=True)
class Settings:
    """Everything that defines the experiment besides the run; results record it.

    The defaults are chosen so that the nine runs fit an afternoon on two CPU cores; each
    result records its own train and evaluation seconds.
    """

    obj_names: Tuple[str, ...] = (
        "003_cracker_box",
        "005_tomato_soup_can",
        "006_mustard_bottle",
        "010_potted_meat_can",
        "024_bowl",
    )
    size: Tuple[int, int] = (160, 120)
    train_images: int = 400
    test_images: int = 100
    objects_per_image: Tuple[int, int] = (2, 4)
    camera_distance: Tuple[float, float] = (0.35, 0.7)
    steps: int = 800
    batch_size: int = 4
    lr: float = 0.01
    grad_clip_norm: float = 10.0
    seed: int = 0
    head_width: int = 128
    # training-time min_size choices of augmented runs; the last (the evaluation size) is the
    # image height, the only size of the runs without augmentation
    augmented_min_sizes: Tuple[int, ...] = (96, 108, 132, 144, 120)

    def key(self) -> Dict[str, Any]:
        return dataclasses.asdict(self)


# --- data ----------------------------------------------------------------------------------


def _generate(root: Path, settings: Settings, num_images: int, seed: int, models_dir: Path) -> None:
    from uni6d_tv.synth.generate import generate_dataset
    from uni6d_tv.synth.objects import load_models_dir
    from uni6d_tv.synth.scene import SceneConfig

    stamp = root / "settings.json"
    data_fields = ("obj_names", "size", "objects_per_image", "camera_distance")
    wanted = {"num_images": num_images, "seed": seed, "models_dir": str(models_dir),
              **{k: v for k, v in settings.key().items() if k in data_fields}}
    if stamp.is_file() and json.loads(stamp.read_text()) == json.loads(json.dumps(wanted)):
        return
    objects = [o for o in load_models_dir(models_dir, texture_size=512) if o.name in settings.obj_names]
    missing = sorted(set(settings.obj_names) - {o.name for o in objects})
    if missing:
        raise FileNotFoundError(f"objects {missing} are not in {models_dir}")
    started = time.perf_counter()
    generate_dataset(
        root,
        num_images=num_images,
        size=settings.size,
        objects=objects,
        seed=seed,
        workers=2,
        scene_config=SceneConfig(objects_per_image=settings.objects_per_image, camera_distance=settings.camera_distance),
        overwrite=True,
        progress=False,
    )
    stamp.write_text(json.dumps(wanted, indent=2))
    print(f"generated {num_images} {settings.size[0]}x{settings.size[1]} scenes in {root} "
          f"({time.perf_counter() - started:.0f} s)", flush=True)


def _label_map(dataset_root: Path, settings: Settings) -> Dict[int, int]:
    info = json.loads((dataset_root / "synth_info.json").read_text())
    by_name = {name: int(obj_id) for obj_id, name in info["objects"].items()}
    return {by_name[name]: label for label, name in enumerate(settings.obj_names, start=1)}


def _symmetric_labels(settings: Settings) -> Tuple[int, ...]:
    # YCB-Video (PoseCNN) symmetric classes, found by name: the mesh folder carries no symmetries
    from uni6d_tv.datasets import YCBV_CLASSES

    names = {YCBV_CLASSES[i - 1] for i in YCBV_SYMMETRIC_IDS}
    return tuple(label for label, name in enumerate(settings.obj_names, start=1) if name in names)


class InMemory(Dataset):
    """Samples loaded once (the object-coordinate rendering is not part of any run's budget),
    with an optional transform applied on every access."""

    def __init__(self, dataset: BOPDataset, transforms=None):
        self.samples = [dataset[i] for i in range(len(dataset))]
        self.transforms = transforms

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, index: int):
        frame, target = self.samples[index]
        if self.transforms is not None:
            return self.transforms(frame, dict(target))
        return frame, target


def load_data(work_dir: Path, settings: Settings, models_dir: Path):
    train_root, test_root = work_dir / "data" / "train", work_dir / "data" / "test"
    _generate(train_root, settings, settings.train_images, settings.seed, models_dir)
    _generate(test_root, settings, settings.test_images, settings.seed + 1_000_000, models_dir)
    label_map = _label_map(train_root, settings)
    train = BOPDataset(train_root, "train_synt", label_map=label_map)
    test = BOPDataset(test_root, "train_synt", label_map=_label_map(test_root, settings))
    return train, test


# --- model ---------------------------------------------------------------------------------


def recipe(run: Run, settings: Settings, epochs: int) -> Recipe:
    """The light Uni6D (ResNet-18-FPN, ``head_width``-wide heads, few proposals and RoIs) and
    its training run of ``settings.steps`` steps over ``epochs`` epochs.

    The box, RT, mask and abc heads are torchvision's and Uni6D's own layers, only narrower
    (``head_width`` features instead of 1024 / 256) and with two convolutions instead of
    four, so that a run fits a CPU budget. Every detection is kept at evaluation (score
    threshold 0), so that the pose metrics compare poses rather than detection thresholds.
    """
    width = settings.head_width
    height = settings.size[1]
    min_size = settings.augmented_min_sizes if run.spatial_augmentation else (height,)
    model = ModelArgs(
        "uni6d_resnet18_fpn",
        kwargs={
            "weights_backbone": None,
            "loss_weights": {"abc": run.abc_weight},
            "min_size": min_size,
            "max_size": math.ceil(max(min_size) * settings.size[0] / height),
            "representation_size": width,
            "mask_head_layers": (width, width),
            "rpn_pre_nms_top_n_train": 600,
            "rpn_post_nms_top_n_train": 300,
            "rpn_pre_nms_top_n_test": 300,
            "rpn_post_nms_top_n_test": 100,
            "box_batch_size_per_image": 64,
            "box_score_thresh": 0.0,
            "box_detections_per_img": 20,
        },
    )
    config = TrainConfig(
        **scaled_paper_schedule(epochs),
        batch_size=settings.batch_size,
        lr=settings.lr,
        grad_clip_norm=settings.grad_clip_norm,
        seed=settings.seed,
        device="cpu",
        amp=False,
        max_iters=settings.steps,
        checkpoint_every_iters=50,
        log_every_iters=10,
        progress=False,
    )
    return Recipe(model, config)


def train_transforms(run: Run):
    """Spatial augmentation (horizontal flip, object-preserving crop; the model draws the
    scale) or none; colour jitter and erasing are off in every run, so only space differs."""
    if not run.spatial_augmentation:
        return None
    return Uni6DPresetTrain(scales=None, crop_p=0.5, hflip_p=0.5, color_jitter=None, erase_p=0.0)


# --- one run -------------------------------------------------------------------------------


@torch.no_grad()
def translation_diagnostics(model, test_samples: Dataset, train_samples: "InMemory") -> Dict[str, Any]:
    """Per-axis translation errors, next to those of always predicting the mean training ``t``.

    The matching is the evaluator's (the best-scoring prediction of each class), so the
    errors are those behind the table's mean translation error. A translation error close to
    the constant predictor's means the RT head has not learned where the objects are.
    """
    from uni6d_tv.engine.data import collate_fn
    from uni6d_tv.metrics import match_instances

    model.eval()
    errors, truths = [], []
    loader = torch.utils.data.DataLoader(test_samples, batch_size=4, collate_fn=collate_fn)
    for frames, targets in loader:
        for output, target in zip(model(list(frames)), targets):
            matched = match_instances(output["labels"], output["scores"], output["translations"],
                                      target["labels"], target["translations"])
            keep = matched >= 0
            errors.append((output["translations"][matched[keep]] - target["translations"][keep]).abs())
            truths.append(target["translations"])
    errors, truths = torch.cat(errors), torch.cat(truths)
    mean_t = torch.cat([t["translations"] for _, t in train_samples.samples]).mean(dim=0)
    baseline = (truths - mean_t).abs()
    return {
        "mean_abs_error_xyz_m": errors.mean(dim=0).tolist(),
        "constant_mean_t_abs_error_xyz_m": baseline.mean(dim=0).tolist(),
        "constant_mean_t_translation_error_m": (truths - mean_t).norm(dim=-1).mean().item(),
    }



def result_path(run: Run) -> Path:
    return RESULTS_DIR / f"{run.name}.json"


def execute(
    run: Run, settings: Settings, train: BOPDataset, test_samples: Dataset, work_dir: Path, threads: int
) -> Dict[str, Any]:
    """Train (resuming if interrupted) and evaluate one run; write and return its result."""
    torch.set_num_threads(threads)
    symmetric = _symmetric_labels(settings)
    train_set = InMemory(train, train_transforms(run))
    iters_per_epoch = math.ceil(len(train_set) / settings.batch_size)
    run_recipe = recipe(run, settings, math.ceil(settings.steps / iters_per_epoch))
    # the channels are normalised with the training frames' statistics
    channels = ChannelConfig.from_frames((frame for frame, _ in train_set.samples), run.channels)
    spec = run_recipe.model_spec(train, channels=channels, symmetric_classes=symmetric)
    run_dir = work_dir / run.name
    resume = (run_dir / "last.pt").is_file()
    load_start = load_average()
    # training seconds summed over the calls that trained this run (an interrupted call adds
    # its time up to the interruption; at most 50 steps of it are redone on resume)
    seconds_file = run_dir / "train_seconds.json"
    previous = json.loads(seconds_file.read_text())["seconds"] if resume and seconds_file.is_file() else 0.0
    started = time.perf_counter()
    try:
        model = train_recipe(run_recipe, train_set, out_dir=run_dir, spec=spec, resume=resume).model
    finally:
        train_seconds = previous + time.perf_counter() - started
        if run_dir.is_dir():
            seconds_file.write_text(json.dumps({"seconds": train_seconds}))
    log_path = run_dir / "log.jsonl"
    log = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()] if log_path.is_file() else []
    last_losses = [r for r in log if r.get("type") == "iter"][-4:]

    classes = dataclasses.replace(test_samples.dataset.classes, symmetric=symmetric)
    started = time.perf_counter()
    evaluation = evaluate(model, test_samples, classes=classes, batch_size=4)
    eval_seconds = time.perf_counter() - started
    diagnostics = translation_diagnostics(model, test_samples, train_set)
    report = evaluation.report
    result = {
        "run": dataclasses.asdict(run),
        "settings": settings.key(),
        "metrics": {
            "add_s_auc": report.pooled.add_s_auc,
            "add_or_add_s_auc": report.pooled.add_or_add_s_auc,
            "translation_error_m": report.pooled.translation_error,
            "add_s_below_2cm": report.pooled.add_s_accuracy,
            "instances": report.pooled.count,
            "misses": report.pooled.misses,
        },
        "translation_diagnostics": diagnostics,
        "per_class": [
            {"name": r.name, "count": r.count, "add_s_auc": r.add_s_auc, "add_or_add_s_auc": r.add_or_add_s_auc,
             "translation_error_m": r.translation_error}
            for r in report.per_class
        ],
        "final_losses": {k: sum(r[k] for r in last_losses) / len(last_losses) for k in last_losses[0] if k.startswith("loss")}
        if last_losses else {},
        "train_seconds": train_seconds,
        "resumed": resume,
        "eval_seconds": eval_seconds,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": f"{cpu_model()}, {os.cpu_count()} logical cores, torch {torch.__version__}, {threads} threads",
        "load_average_start": load_start,
        "load_average_end": load_average(),
        "command": " ".join(sys.argv),
    }
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    tmp = result_path(run).with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=2, default=float) + "\n")
    os.replace(tmp, result_path(run))
    return result


# --- tables --------------------------------------------------------------------------------


def _cached(settings: Settings) -> Dict[str, Dict[str, Any]]:
    out = {}
    for run in RUNS:
        path = result_path(run)
        if path.is_file():
            result = json.loads(path.read_text())
            if result["settings"] == json.loads(json.dumps(settings.key())):
                out[run.name] = result
            else:
                print(f"note: {path} was made with other settings; it is not used (delete it to redo the run)")
    return out


def _row(name: str, result: Optional[Dict[str, Any]]) -> str:
    if result is None:
        return f"| {name} | pending | | | | | |"
    m = result["metrics"]
    diagnostics = result.get("translation_diagnostics")
    axes = "/".join(f"{100 * e:.1f}" for e in diagnostics["mean_abs_error_xyz_m"]) if diagnostics else "-"
    minutes = (result["train_seconds"] + result["eval_seconds"]) / 60
    resumed = " (resumed)" if result["resumed"] else ""
    return (f"| {name} | {100 * m['add_s_auc']:.1f} | {100 * m['add_or_add_s_auc']:.1f} | "
            f"{100 * m['translation_error_m']:.1f} | {axes} | {m['instances'] - m['misses']}/{m['instances']} | "
            f"{minutes:.1f}{resumed}, load {result['load_average_start'].split()[0]} |")


def print_tables(settings: Settings) -> None:
    results = _cached(settings)
    header = ("| run | ADD-S AUC | ADD(S) AUC | mean t err (cm) | mean abs x/y/z err (cm) | matched | "
              "minutes (train + eval), load |\n| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    print("\nTable 1: input channels (no spatial augmentation; λ1 = 0 except all+abc)\n" + header)
    for name in CHANNEL_TABLE:
        print(_row(name, results.get(name)))
    print("\nTable 2: spatial augmentation (flip, crop, multi-scale) without and with UV\n" + header)
    for pair in AUGMENTATION_TABLE:
        for name in pair:
            print(_row(name, results.get(name)))
    constant = next((r["translation_diagnostics"] for r in results.values() if "translation_diagnostics" in r), None)
    if constant:
        axes = "/".join(f"{100 * e:.1f}" for e in constant["constant_mean_t_abs_error_xyz_m"])
        print(f"\nalways predicting the mean training translation: mean t err "
              f"{100 * constant['constant_mean_t_translation_error_m']:.1f} cm, x/y/z {axes} cm")
    pending = [run.name for run in RUNS if run.name not in results]
    print(f"\ndone: {sorted(results)}; pending: {pending}")


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--only", action="append", choices=[r.name for r in RUNS], help="run only this (repeatable)")
    parser.add_argument("--max-runs", type=int, default=None, help="at most this many new runs in this call")
    parser.add_argument("--table-only", action="store_true", help="print the cached tables and exit")
    parser.add_argument("--models", type=Path, default=SHARED_YCBV_MODELS, help="YCB-Video mesh folder")
    parser.add_argument("--work-dir", type=Path, default=REPO_ROOT / "runs" / "ablation",
                        help="scenes and resumable run folders (not committed)")
    parser.add_argument("--steps", type=int, default=None, help="override the training steps (changes the settings)")
    parser.add_argument("--train-images", type=int, default=None, help="override (changes the settings)")
    parser.add_argument("--test-images", type=int, default=None, help="override (changes the settings)")
    parser.add_argument("--size", type=parse_size, default=None, help="override WIDTHxHEIGHT (changes the settings)")
    parser.add_argument("--threads", type=int, default=2,
                        help="torch threads (default 2; on a machine shared with other jobs 1 can be faster, "
                        "because 2 threads then wait on each other)")
    parser.add_argument("--results-dir", type=Path, default=None, help="where results are cached (default benchmarks/results/ablation)")
    args = parser.parse_args(argv)

    global RESULTS_DIR
    if args.results_dir is not None:
        RESULTS_DIR = args.results_dir
    overrides = {k: v for k, v in (("steps", args.steps), ("train_images", args.train_images),
                                    ("test_images", args.test_images), ("size", args.size)) if v is not None}
    if args.size is not None:
        height = args.size[1]
        overrides["augmented_min_sizes"] = tuple(round(height * f) for f in (0.8, 0.9, 1.1, 1.2)) + (height,)
    settings = Settings(**overrides)
    if args.table_only:
        print_tables(settings)
        return
    if not args.models.is_dir():
        parser.error(f"--models {args.models} is not a folder: the ablation renders the YCB-Video meshes "
                     "(../shared/data/ycbv/models next to the repository)")
    done = _cached(settings)
    todo = [RUNS_BY_NAME[n] for n in (args.only or [r.name for r in RUNS]) if n not in done]
    if args.max_runs is not None:
        todo = todo[: args.max_runs]
    print(f"settings: {settings}\nruns this call: {[r.name for r in todo]}; load average {load_average()}", flush=True)
    if todo:
        torch.set_num_threads(args.threads)
        train, test = load_data(args.work_dir, settings, args.models)
        test_samples = InMemory(test)
        test_samples.dataset = test
        for run in todo:
            print(f"run {run.name}: {run}", flush=True)
            result = execute(run, settings, train, test_samples, args.work_dir, args.threads)
            m = result["metrics"]
            print(f"  ADD-S AUC {100 * m['add_s_auc']:.1f}, ADD(S) AUC {100 * m['add_or_add_s_auc']:.1f}, "
                  f"t err {100 * m['translation_error_m']:.1f} cm; train {result['train_seconds']:.0f} s, "
                  f"eval {result['eval_seconds']:.0f} s", flush=True)
    print_tables(settings)


if __name__ == "__main__":
    main()
