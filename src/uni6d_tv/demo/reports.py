"""The demo's reports: the printed table, Markdown, CSV, BOP results and ``summary.json`` (:func:`write_reports`)."""

from __future__ import annotations

import json
import math
import os
from typing import TYPE_CHECKING, Any, Dict, List, Mapping, Optional, Tuple

import torch

from ..engine.evaluate import pose_source_table
from ..metrics import write_bop_results, write_bop_target_counts
from .evaluation import DemoScores
from .settings import DemoSettings

if TYPE_CHECKING:
    from .result import DemoResult

__all__ = ["scores_summary", "write_reports"]

_HEADLINE = (
    ("ADD-S AUC", "add_s_auc", 100.0),
    ("ADD(S) AUC", "add_or_add_s_auc", 100.0),
    ("ADD-S < 2 cm", "add_s_accuracy", 100.0),
    ("ADD(S) < 0.1 d", "add_or_add_s_accuracy", 100.0),
    ("mean t error (cm)", "translation_error", 100.0),
)


def _number(value: float, scale: float) -> str:
    return "-" if value is None or math.isnan(value) else f"{scale * value:.2f}"


def _comparison_rows(result: DemoResult) -> List[Tuple[str, str, str]]:
    rows = [(name, _number(result.model[key], scale), _number(result.baseline[key], scale)) for name, key, scale in _HEADLINE]
    return rows


def _best_source_line(result: DemoResult) -> str:
    """The best pose source (by ADD(S) AUC, then ADD-S AUC) against the baseline."""
    if not result.pose_sources:
        return ""
    best = max(result.pose_sources, key=lambda s: (result.pose_sources[s]["add_or_add_s_auc"], result.pose_sources[s]["add_s_auc"]))
    scores, baseline = result.pose_sources[best], result.baseline
    parts = [
        f"{name} {100 * scores[key]:.2f} vs {100 * baseline[key]:.2f}"
        for name, key in (("ADD-S AUC", "add_s_auc"), ("ADD(S) AUC", "add_or_add_s_auc"),
                          ("ADD-S < 2 cm", "add_s_accuracy"), ("ADD(S) < 0.1 d", "add_or_add_s_accuracy"))
    ]  # fmt: skip
    return (
        f"Best pose source: {best} (+{scores['ms_added']:.1f} ms per image over rt) against the baseline: "
        + ", ".join(parts) + "."
    )


def _verdict(result: DemoResult) -> str:
    model, baseline = 100 * result.model["add_s_auc"], 100 * result.baseline["add_s_auc"]
    best = _best_source_line(result)
    return _model_verdict(result, model, baseline) + (f"\n{best}" if best else "")


def _model_verdict(result: DemoResult, model: float, baseline: float) -> str:
    if result.learned:
        return (
            f"The model beats the baseline: ADD-S AUC {model:.2f} vs {baseline:.2f} "
            f"(+{model - baseline:.2f} points), so its pose heads learned from the data."
        )
    return (
        f"WARNING: the model does NOT beat the baseline: ADD-S AUC {model:.2f} vs {baseline:.2f}. "
        "In this run its pose heads did not learn more than each class's mean pose; train longer "
        "(run without --quick) or see the training log."
    )


def scores_summary(scores: DemoScores) -> Dict[str, Any]:
    """``model``, ``baseline``, ``pose_sources``, ``coco`` and ``bop`` of one test set's scores,
    as ``summary.json`` holds them."""
    return {
        "model": scores.model.report.summary(),
        "baseline": scores.baseline.summary(),
        "pose_sources": {
            row.source: {**row.report.summary(), "ms_added": row.ms_added, "fallbacks": row.fallbacks}
            for row in scores.model.pose_sources
        },
        "coco": scores.model.coco,
        "bop": scores.bop.as_json(),
    }


def _gap_rows(synthetic: Mapping[str, Any], real: Mapping[str, Any]) -> List[Tuple[str, str, str, str]]:
    """``(metric, synthetic, real, baseline on real)`` rows: the headline pose figures, the
    detection APs and the BOP average recall (%)."""
    rows = [(name, _number(synthetic["model"][key], scale), _number(real["model"][key], scale),
             _number(real["baseline"][key], scale)) for name, key, scale in _HEADLINE]  # fmt: skip
    for task in ("bbox", "segm"):
        for key in ("AP", "AP50"):
            rows.append((f"{task} {key}", _number(synthetic["coco"][task][key], 100.0),
                         _number(real["coco"][task][key], 100.0), "-"))  # fmt: skip
    rows.append(("BOP AR", _number(synthetic["bop"]["bop_ar"], 100.0), _number(real["bop"]["bop_ar"], 100.0), "-"))
    return rows


def _real_sections(result: DemoResult, scores: DemoScores, real_scores: DemoScores) -> Tuple[List[str], List[str]]:
    """The printed and the Markdown lines on the real frames: the gap to the synthetic
    figures, every pose source, per object, and the BOP recall."""
    real = result.real
    rows = _gap_rows(scores_summary(scores), real)
    width = max(len(r[0]) for r in rows)
    header = f"{'':{width}}  {'synthetic':>9}  {'real':>9}  {'baseline (real)':>15}"
    title = f"Sim-to-real: the same model on {real['source']} (%; pose source {result.pose_source}):"
    text = [title, header, *[f"{n:{width}}  {a:>9}  {b:>9}  {c:>15}" for n, a, b, c in rows], "",
            "Every pose source on the real frames (pooled, %):", pose_source_table(real_scores.model.pose_sources),
            "Uni6D per object on the real frames:", real_scores.model.report.to_text(),
            f"Uni6D on the real frames, {real_scores.bop.to_text()}"]  # fmt: skip
    markdown = [f"## Sim-to-real: {real['source']}", "", f"Pose source {result.pose_source}; %.", "",
                "| metric | synthetic | real | baseline (real) |", "| --- | ---: | ---: | ---: |",
                *[f"| {n} | {a} | {b} | {c} |" for n, a, b, c in rows], "",
                "### Every pose source on the real frames", "", pose_source_table(real_scores.model.pose_sources, markdown=True),
                "", "### Uni6D per object on the real frames", "", real_scores.model.report.to_markdown(),
                "### Uni6D on the real frames, BOP 2019 average recall (%)", "", real_scores.bop.to_markdown()]  # fmt: skip
    return text, markdown


def _duration(seconds: float) -> str:
    minutes, rest = divmod(int(round(seconds)), 60)
    return f"{minutes}m{rest:02d}s" if minutes else f"{rest}s"


def _finite(value: Any) -> Any:
    """``value`` with NaN and inf floats replaced by None, for strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


def write_reports(
    result: DemoResult,
    scores: DemoScores,
    settings: DemoSettings,
    fit_result: Any,
    source: str,
    num_test: int,
    seed: int,
    *,
    real_scores: Optional[DemoScores] = None,
) -> str:
    """Write the tables, the CSVs, the BOP results and the summary; return the printed text.

    With ``real_scores`` (``uni6d demo --real-frames``) the text and the Markdown gain the
    real frames' figures beside the synthetic ones, and ``summary.json`` a ``"real"`` section.
    """
    paths = result.paths
    model_report, baseline_report = scores.model.report, scores.baseline
    coco = result.coco
    width, height = settings.data.image_size
    instances = model_report.pooled.count
    last_epoch = fit_result.history[-1] if fit_result.history else {}
    fpn = settings.model.kwargs["fpn_channels"]
    title = f"uni6d demo: Uni6D (ResNet-18 with a {fpn}-channel FPN, trained from scratch) vs a mean-pose baseline"
    context = [
        f"data:     {settings.data.num_train} training and {num_test} held-out synthetic RGB-D images at {width}x{height} "
        f"of {len(scores.eval_points)} objects ({source}); seed {seed}",
        f"training: {fit_result.epochs_done} epochs, {fit_result.global_step} steps ({settings.train.optimizer}, peak lr "
        f"{settings.train.lr:g}), "
        f"final epoch loss {last_epoch.get('loss', math.nan):.3f}",
        "baseline: each class's mean training pose (chordal mean rotation, mean depth) on the ray "
        "through the centre of the model's own detected box",
    ]
    rows = _comparison_rows(result)
    name_width = max(len(r[0]) for r in rows)
    comparison = [f"{'':{name_width}}  {'Uni6D':>8}  {'baseline':>8}"]
    comparison += [f"{name:{name_width}}  {m:>8}  {b:>8}" for name, m, b in rows]
    detection = (
        f"detection (COCO, model): bbox mAP {100 * coco['bbox']['AP']:.1f} (AP50 {100 * coco['bbox']['AP50']:.1f}), "
        f"segm mAP {100 * coco['segm']['AP']:.1f} (AP50 {100 * coco['segm']['AP50']:.1f})"
    )
    source_rows = scores.model.pose_sources
    verdict_markdown = "\n\n".join(f"**{line}**" for line in _verdict(result).splitlines())
    times = ", ".join(f"{name} {_duration(value)}" for name, value in result.seconds.items())
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    times += f" ({os.cpu_count()} cores, {torch.get_num_threads()} torch threads, load average {load:.1f} at the end)"
    where = [f"  {name:<19} {path}" for name, path in paths.items()]
    real_text, real_markdown = _real_sections(result, scores, real_scores) if real_scores is not None else ([], [])

    text = "\n".join(
        [title, *context, "",
         f"Pose accuracy on the held-out images, pooled over {instances} objects (scores in %; AUC over 0-10 cm):",
         *comparison, f"(Uni6D: pose source {result.pose_source})", "",
         "Every pose source on the same detections (pooled, %; +ms/image over the RT head, measured):",
         pose_source_table(source_rows), _verdict(result), "",
         "Uni6D per object (* = symmetric, scored with ADD-S):", model_report.to_text(),
         "Baseline per object:", baseline_report.to_text(),
         f"Uni6D, {scores.bop.to_text()}",
         detection, "", *real_text, *([""] if real_text else []), f"times: {times}", "",
         "overlays: ground truth | Uni6D | baseline (masks, 3D boxes of the posed models)",
         "outputs:", *where]  # fmt: skip
    )
    markdown = "\n".join(
        [f"# {title}", "", *[f"- {line}" for line in context], "",
         f"## Pose accuracy, pooled over {instances} objects (%, AUC over 0-10 cm)", "",
         "| metric | Uni6D | baseline |", "| --- | ---: | ---: |", *[f"| {n} | {m} | {b} |" for n, m, b in rows], "",
         f"Uni6D's pose source: {result.pose_source}.", "", "## Every pose source, same detections", "",
         pose_source_table(source_rows, markdown=True), "",
         verdict_markdown, "", "## Uni6D per object", "", model_report.to_markdown(),
         "## Baseline per object", "", baseline_report.to_markdown(),
         "## Uni6D, BOP 2019 average recall (%)", "", scores.bop.to_markdown(), f"{detection}", "",
         *real_markdown, *([""] if real_markdown else []), f"Times: {times}.", ""]  # fmt: skip
    )
    paths["table_text"].write_text(text + "\n")
    paths["table_markdown"].write_text(markdown)
    model_report.to_csv(paths["table_csv_model"])
    baseline_report.to_csv(paths["table_csv_baseline"])
    for name, results in (("bop_results", scores.model.bop_results),
                          ("bop_results_real", real_scores.model.bop_results if real_scores is not None else None)):  # fmt: skip
        if results:  # the BOP toolkit rejects a results file without estimates
            write_bop_results(paths[name], results)
    # the held-out images' targets beside the results: `uni6d score` takes them from there,
    # and scores the held-out images only, not the training scene of the same split folder
    write_bop_target_counts(paths["bop_targets"], scores.bop_images)
    summary = {
        "model": result.model,
        "baseline": result.baseline,
        "learned": result.learned,
        "pose_source": result.pose_source,
        "pose_sources": result.pose_sources,
        "coco": coco,
        "bop": scores.bop.as_json(),
        "seconds": result.seconds,
        "seed": seed,
        "settings": settings.to_dict(),
        "objects_source": source,
        "paths": {name: str(path) for name, path in paths.items()},
        "overlays": [str(p) for p in result.overlays],
    }
    if result.real is not None:
        summary["real"] = result.real
    paths["summary"].write_text(json.dumps(_finite(summary), indent=2) + "\n")
    return text
