"""What :func:`~uni6d_tv.demo.run_demo` returns: :class:`DemoResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional

__all__ = ["DemoResult"]


@dataclass
class DemoResult:
    """What :func:`run_demo` did and where it wrote it.

    Attributes:
        out_dir (Path): the demo folder.
        paths (dict[str, Path]): every output by name (``dataset``, ``checkpoint``, ``log``,
            ``table_text``, ``table_markdown``, ``table_csv_model``, ``table_csv_baseline``,
            ``bop_results``, ``bop_targets``, ``summary``, ``overlays``; with ``real_frames`` also
            ``bop_results_real``).
        overlays (list[Path]): the overlay PNGs.
        model (dict[str, float]): the model's headline pose numbers (pooled).
        baseline (dict[str, float]): the baseline's, on the same detections.
        coco (dict[str, dict[str, float]]): COCO ``bbox`` and ``segm`` statistics of the model.
        seconds (dict[str, float]): wall time of each stage and in total.
        learned (bool): whether the model's ADD-S AUC beats the baseline's.
        report_text (str): the printed results.
        pose_source (str): the model's pose source, whose numbers ``model`` holds.
        pose_sources (dict[str, dict[str, float]]): every pose source's headline numbers on
            the same detections, with ``ms_added`` (ms per image over the RT head, measured)
            and ``fallbacks``.
        real (dict, optional): with ``real_frames``, the same figures on the real frames
            (``model``, ``baseline``, ``pose_sources``, ``coco``, ``bop``), ``frames`` (how
            many) and ``overlays``.
    """

    out_dir: Path
    paths: Dict[str, Path]
    overlays: List[Path]
    model: Dict[str, float]
    baseline: Dict[str, float]
    coco: Dict[str, Dict[str, float]]
    seconds: Dict[str, float]
    learned: bool
    report_text: str = field(repr=False, default="")
    pose_source: str = "rt"
    pose_sources: Dict[str, Dict[str, float]] = field(default_factory=dict)
    real: Optional[Dict[str, Any]] = None
