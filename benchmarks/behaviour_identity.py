"""Show that a refactor changed no behaviour: the same seeded commands on two source trees.

Each side is a checkout whose ``src/`` goes on ``PYTHONPATH`` (``--old DIR``), or a git
revision of this repository (``--old e306218``), exported with ``git archive`` into a
temporary folder. Every command runs in its own subprocess with the torch and OpenMP threads
fixed, so the two sides differ only in their code:

(a) a small ``uni6d synth``: the sha256 of every output file;
(b) a small ``uni6d train`` on the old side's synthetic data (so that a difference in (a)
    does not show up again here): the checkpoint's model weights, tensor by tensor;
(c) ``uni6d demo --quick --seed S`` (``--skip-demo`` skips it): the pose tables of
    ``summary.json`` (timings left out) and the checkpoint's model weights.

It prints one line per check, ``identical`` or ``differs`` with the first difference, and
exits with status 1 on any difference.

    python benchmarks/behaviour_identity.py --old /path/to/old_checkout --new .
    python benchmarks/behaviour_identity.py --old e306218 --new HEAD --skip-demo
"""

import argparse
import hashlib
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

REPO = Path(__file__).resolve().parents[1]

# Keys of summary.json that measure time, not behaviour.
_TIMING_KEYS = frozenset({"ms_added", "seconds", "train_seconds", "eval_seconds", "total_seconds", "elapsed"})

_RUNNER = (
    "import sys, torch; torch.set_num_threads(int(sys.argv[1])); "
    "from uni6d_tv.cli import main; sys.exit(main(sys.argv[2:]))"
)


def _tree(spec: str, scratch: Path, name: str) -> Path:
    """A folder holding ``src/uni6d_tv`` for ``spec``: the folder itself, or ``git archive`` of a revision."""
    path = Path(spec)
    if path.is_dir():
        if not (path / "src" / "uni6d_tv").is_dir():
            raise ValueError(f"{spec}: expected a checkout with src/uni6d_tv, found none")
        return path.resolve()
    out = scratch / f"tree_{name}"
    out.mkdir()
    try:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", spec], check=True, capture_output=True).stdout
    except subprocess.CalledProcessError as exc:
        raise ValueError(f"{spec!r} is neither a folder nor a git revision of {REPO}: {exc.stderr.decode().strip()}") from None
    subprocess.run(["tar", "-x", "-C", str(out)], input=archive, check=True)
    return out


def _run(tree: Path, argv: Sequence[str], threads: int, log: Path) -> None:
    """Run ``uni6d argv`` with ``tree/src`` first on the path; raise with the log's tail on failure."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src"), "OMP_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads), "CUDA_VISIBLE_DEVICES": "", "PYTHONHASHSEED": "0"}  # fmt: skip
    with open(log, "w") as handle:
        status = subprocess.run([sys.executable, "-c", _RUNNER, str(threads), *argv], env=env, stdout=handle,
                                stderr=subprocess.STDOUT, cwd=log.parent).returncode  # fmt: skip
    if status != 0:
        tail = log.read_text(errors="replace").splitlines()[-15:]
        raise RuntimeError(f"`uni6d {' '.join(argv)}` in {tree} exited with {status}:\n" + "\n".join(tail))


def _file_hashes(root: Path) -> Dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


def compare_files(old: Path, new: Path) -> Optional[str]:
    """The first difference between two folders' files (names and sha256), or None."""
    a, b = _file_hashes(old), _file_hashes(new)
    for name in sorted(set(a) | set(b)):
        if name not in b:
            return f"{name} only in old ({len(a)} files against {len(b)})"
        if name not in a:
            return f"{name} only in new ({len(a)} files against {len(b)})"
        if a[name] != b[name]:
            return f"{name}: sha256 {a[name][:12]} against {b[name][:12]}"
    return None


def compare_checkpoints(old: Path, new: Path) -> Optional[str]:
    """The first tensor of the checkpoints' ``model`` state dicts that differs, or None."""
    import torch

    a = torch.load(old, map_location="cpu", weights_only=True)["model"]
    b = torch.load(new, map_location="cpu", weights_only=True)["model"]
    if list(a) != list(b):
        missing = sorted(set(a) ^ set(b))
        return f"state_dict keys differ (first: {missing[0] if missing else 'order'})"
    for key in a:
        x, y = a[key], b[key]
        if x.shape != y.shape or x.dtype != y.dtype:
            return f"{key}: {tuple(x.shape)} {x.dtype} against {tuple(y.shape)} {y.dtype}"
        if not torch.equal(x, y):
            delta = (x.double() - y.double()).abs().max().item()
            return f"{key}: max |difference| {delta:.3g} ({len(a)} tensors)"
    return None


def _without_timings(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if k not in _TIMING_KEYS}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


def _first_difference(a: Any, b: Any, where: str = "") -> Optional[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in list(a) + [k for k in b if k not in a]:
            if key not in a or key not in b:
                return f"{where}/{key} only in {'old' if key in a else 'new'}"
            found = _first_difference(a[key], b[key], f"{where}/{key}")
            if found:
                return found
        return None
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return f"{where}: {len(a)} entries against {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            found = _first_difference(x, y, f"{where}[{i}]")
            if found:
                return found
        return None
    same = a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))
    return None if same else f"{where}: {a!r} against {b!r}"


def compare_summaries(old: Path, new: Path) -> Optional[str]:
    """The first difference between two ``summary.json`` pose tables (timings left out), or None."""
    tables = ("model", "baseline", "pose_sources", "coco", "bop", "real")
    a, b = (json.loads(p.read_text()) for p in (old, new))
    a, b = ({k: _without_timings(s[k]) for k in tables if k in s} for s in (a, b))
    return _first_difference(a, b)


def _report(name: str, difference: Optional[str]) -> bool:
    print(f"{name}: {'identical' if difference is None else 'differs: ' + difference}", flush=True)
    return difference is None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--old", required=True, help="a checkout folder (its src/ is used) or a git revision of this repository")
    parser.add_argument("--new", required=True, help="the same, for the changed code")
    parser.add_argument("--seed", type=int, default=0, help="seed of every command (default 0)")
    parser.add_argument("--new-seed", type=int, default=None,
                        help="another seed for the new side only, to see a difference reported (default: --seed)")
    parser.add_argument("--num-images", type=int, default=8, help="synthetic images for (a) and (b) (default 8)")
    parser.add_argument("--size", default="96x72", help="their size, WxH (default 96x72)")
    parser.add_argument("--epochs", type=int, default=1, help="training epochs of (b) (default 1)")
    parser.add_argument("--threads", type=int, default=1, help="torch and OpenMP threads of every command (default 1)")
    parser.add_argument("--skip-demo", action="store_true", help="leave out (c), the quick demo")
    parser.add_argument("--work", type=Path, default=None, help="keep the outputs in this folder (default: a temporary one)")
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Run the checks; return 0 when every one is identical, 1 on a difference, 2 when a side fails."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.num_images < 2 or args.epochs < 1 or args.threads < 1:
        parser.error("--num-images must be at least 2, --epochs and --threads at least 1")
    print("command: " + " ".join([Path(sys.argv[0]).name] + (sys.argv[1:] if argv is None else list(argv))), flush=True)
    try:
        return _compare(args)
    except (ValueError, RuntimeError) as exc:
        print(f"behaviour_identity: {exc}", file=sys.stderr)
        return 2


def _compare(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory(prefix="uni6d_identity_") as tmp:
        scratch = Path(tmp)
        work = args.work.resolve() if args.work else scratch / "work"
        trees = {"old": _tree(args.old, scratch, "old"), "new": _tree(args.new, scratch, "new")}
        seeds = {"old": args.seed, "new": args.seed if args.new_seed is None else args.new_seed}
        print(f"old: {trees['old']} (seed {seeds['old']}); new: {trees['new']} (seed {seeds['new']}); "
              f"{args.threads} thread(s)", flush=True)  # fmt: skip
        same = True
        for side, tree in trees.items():
            (work / side).mkdir(parents=True, exist_ok=True)
            _run(tree, ["synth", "--out", str(work / side / "synth"), "--num-images", str(args.num_images), "--size", args.size,
                        "--seed", str(seeds[side]), "--workers", "1", "--no-progress"], args.threads, work / side / "synth.log")  # fmt: skip
        same &= _report("(a) uni6d synth files", compare_files(work / "old" / "synth", work / "new" / "synth"))
        width, height = (int(v) for v in args.size.lower().split("x"))
        for side, tree in trees.items():
            _run(tree, ["train", "--data", str(work / "old" / "synth"), "--split", "train_synt", "--out", str(work / side / "train"),
                        "--arch", "uni6d_resnet18_fpn", "--weights-backbone", "none", "--epochs", str(args.epochs),
                        "--batch-size", "2", "--num-points", "64", "--min-size", str(min(width, height)),
                        "--max-size", str(max(width, height)), "--seed", str(seeds[side]), "--workers", "0",
                        "--device", "cpu", "--no-progress"], args.threads, work / side / "train.log")  # fmt: skip
        same &= _report("(b) uni6d train weights", compare_checkpoints(work / "old" / "train" / "last.pt", work / "new" / "train" / "last.pt"))
        if not args.skip_demo:
            for side, tree in trees.items():
                _run(tree, ["demo", "--quick", "--seed", str(seeds[side]), "--out", str(work / side / "demo"),
                            "--threads", str(args.threads), "--no-progress"], args.threads, work / side / "demo.log")  # fmt: skip
            demo = {side: work / side / "demo" for side in trees}
            same &= _report("(c) uni6d demo --quick summary.json pose tables",
                            compare_summaries(demo["old"] / "summary.json", demo["new"] / "summary.json"))  # fmt: skip
            same &= _report("(c) uni6d demo --quick weights",
                            compare_checkpoints(demo["old"] / "train" / "last.pt", demo["new"] / "train" / "last.pt"))  # fmt: skip
    print("behaviour identical" if same else "behaviour differs", flush=True)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
