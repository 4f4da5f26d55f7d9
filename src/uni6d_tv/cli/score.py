"""``uni6d score``: the BOP 2019 Average Recall of any method's BOP results CSV (see :func:`add_parser`)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from .common import add_command_parser, output_folder, positive_int

__all__ = ["add_parser", "run"]

_EXAMPLES = """\
examples:
  uni6d score --data bop/ycbv --split test --results results/gdrnpp_ycbv-test.csv
  uni6d score --data data/synth --split test --results runs/r18/eval/uni6d_synth-test.csv \\
      --errors mssd,mspd --out runs/r18/score

Scores the estimates of a BOP results CSV (scene_id,im_id,obj_id,score,R,t,time; this
package's or any other method's) against the dataset's ground truth with the BOP 2019-2020
score: AR = (AR_VSD + AR_MSSD + AR_MSPD) / 3, per object and pooled. The errors are computed
on models_eval/ when the dataset has it. The targets are the test_targets_bop19.json beside
--results when there is one (`uni6d demo` writes its held-out images' there), else the
dataset's (for a test split), else every instance at least 10 % visible. A warning counts the
scored images without any estimate: each of their targets is a miss.
With --out it writes bop_scores.csv and bop_scores.json.
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``score`` command to ``uni6d``'s sub-parsers."""
    parser = add_command_parser(
        subparsers,
        "score",
        help="score a BOP results CSV with the BOP 2019 average recall (VSD, MSSD, MSPD)",
        description="Score any method's BOP results CSV against a BOP dataset (BOP 2019-2020 AR).",
        examples=_EXAMPLES,
    )
    parser.add_argument("--data", metavar="DIR", required=True, help="the BOP dataset folder")
    parser.add_argument("--split", default="test", help="the split folder (default test)")
    parser.add_argument("--results", metavar="CSV", required=True, help="a BOP results CSV")
    parser.add_argument("--targets-file", metavar="JSON", default="auto",
                        help="test-target list; default: the test_targets_bop19.json beside --results (as "
                             "`uni6d demo` writes it), else the dataset's for a test split")  # fmt: skip
    parser.add_argument("--models-dir", default="auto",
                        help="model folder inside --data; default: models_eval when present, else models")  # fmt: skip
    parser.add_argument("--errors", default="vsd,mssd,mspd",
                        help="comma-separated pose errors to score (default vsd,mssd,mspd)")  # fmt: skip
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="processes computing the errors (default 1; each starts in a few seconds)")  # fmt: skip
    parser.add_argument("--out", metavar="DIR", help="also write bop_scores.csv and bop_scores.json here")
    parser.set_defaults(func=run)
    return parser


def run(args: argparse.Namespace) -> int:
    """Score as the parsed arguments say."""
    from ..metrics import BOP_TARGETS_NAME, BopScorer, open_bop_split, read_bop_results

    errors = tuple(e.strip() for e in args.errors.split(",") if e.strip())
    out = output_folder(args.out, what="score output folder (--out)") if args.out else None
    started = time.perf_counter()
    estimates = read_bop_results(args.results)
    targets_file = args.targets_file
    beside_results = Path(args.results).expanduser().parent / BOP_TARGETS_NAME
    if targets_file == "auto" and beside_results.is_file():
        targets_file = beside_results
        print(f"uni6d score: targets from {beside_results} (beside --results)")
    images, models, models_name = open_bop_split(
        args.data, args.split, targets_file=targets_file, models_dir=args.models_dir
    )
    estimated = {(e.scene_id, e.im_id) for e in estimates}
    missed = [im for im in images if (im.scene_id, im.im_id) not in estimated]
    if missed:
        print(f"uni6d score: warning: {len(missed)} of the {len(images)} images scored have no estimate in "
              f"{args.results}, so each of their targets counts as a miss; if the results cover only some images "
              f"of --split {args.split}, pass the test-target list they were made for with --targets-file")  # fmt: skip
    scorer = BopScorer(models, errors=errors, models_name=models_name)
    scores = scorer.score(images, estimates, workers=args.workers)
    seconds = time.perf_counter() - started
    print(scores.to_text(), end="")
    print(f"{len(estimates)} estimates on {len(images)} images scored in {seconds:.1f} s")
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        scores.to_csv(out / "bop_scores.csv")
        summary = {"results": str(args.results), "data": str(args.data), "split": args.split, **scores.as_json()}
        (out / "bop_scores.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"  scores: {out / 'bop_scores.csv'}, {out / 'bop_scores.json'}")
    return 0
