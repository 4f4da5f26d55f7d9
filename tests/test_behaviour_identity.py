"""``benchmarks/behaviour_identity.py``: same code gives "identical", a changed side gives "differs" and status 1."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "behaviour_identity.py"
TINY = ["--skip-demo", "--num-images", "2", "--size", "64x48", "--epochs", "1", "--threads", "1"]

sys.path.insert(0, str(REPO / "benchmarks"))
import behaviour_identity  # noqa: E402


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_this_checkout_against_itself_is_identical():
    result = _run("--old", str(REPO), "--new", str(REPO), *TINY)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "(a) uni6d synth files: identical" in result.stdout
    assert "(b) uni6d train weights: identical" in result.stdout
    assert result.stdout.rstrip().endswith("behaviour identical")


@pytest.mark.slow
def test_another_seed_on_one_side_is_reported_as_a_difference():
    result = _run("--old", str(REPO), "--new", str(REPO), "--new-seed", "1", *TINY)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "(a) uni6d synth files: differs: " in result.stdout
    assert "(b) uni6d train weights: differs: " in result.stdout
    assert result.stdout.rstrip().endswith("behaviour differs")


def test_a_folder_without_the_package_is_refused(tmp_path):
    result = _run("--old", str(tmp_path), "--new", str(REPO), *TINY)
    assert result.returncode == 2
    assert "expected a checkout with src/uni6d_tv" in result.stderr


def test_compare_files_names_the_first_differing_file(tmp_path):
    old, new = tmp_path / "old", tmp_path / "new"
    for root in (old, new):
        (root / "a").mkdir(parents=True)
        (root / "a" / "x.png").write_bytes(b"same")
    assert behaviour_identity.compare_files(old, new) is None
    (new / "a" / "x.png").write_bytes(b"other")
    assert behaviour_identity.compare_files(old, new).startswith("a/x.png: sha256 ")
    (old / "extra.json").write_text("{}")
    assert behaviour_identity.compare_files(old, new).startswith("a/x.png")
    (new / "a" / "x.png").write_bytes(b"same")
    assert behaviour_identity.compare_files(old, new).startswith("extra.json only in old")


def test_compare_checkpoints_names_the_first_differing_tensor(tmp_path):
    weights = {"conv.weight": torch.ones(2, 2), "fc.bias": torch.zeros(3)}
    torch.save({"model": weights, "epoch": 1}, tmp_path / "old.pt")
    torch.save({"model": {k: v.clone() for k, v in weights.items()}, "epoch": 2}, tmp_path / "same.pt")
    changed = {**weights, "fc.bias": torch.tensor([0.0, 1e-7, 0.0])}
    torch.save({"model": changed}, tmp_path / "new.pt")
    assert behaviour_identity.compare_checkpoints(tmp_path / "old.pt", tmp_path / "same.pt") is None
    found = behaviour_identity.compare_checkpoints(tmp_path / "old.pt", tmp_path / "new.pt")
    assert found.startswith("fc.bias: max |difference| 1e-07")


def test_compare_summaries_ignores_timings_and_finds_pose_differences(tmp_path):
    summary = {"model": {"add_s_auc": 0.8}, "pose_sources": {"abc": {"add_s_auc": 0.7, "ms_added": 12.0}},
               "seed": 0, "train_seconds": 100.0}  # fmt: skip
    slower = json.loads(json.dumps(summary))
    slower["pose_sources"]["abc"]["ms_added"] = 99.0
    slower["train_seconds"] = 200.0
    other = json.loads(json.dumps(summary))
    other["pose_sources"]["abc"]["add_s_auc"] = 0.71
    paths = {}
    for name, value in {"old": summary, "slower": slower, "other": other}.items():
        paths[name] = tmp_path / f"{name}.json"
        paths[name].write_text(json.dumps(value))
    assert behaviour_identity.compare_summaries(paths["old"], paths["slower"]) is None
    assert behaviour_identity.compare_summaries(paths["old"], paths["other"]) == "/pose_sources/abc/add_s_auc: 0.7 against 0.71"


def test_an_unknown_revision_is_refused():
    result = _run("--old", "no-such-revision-xyz", "--new", str(REPO), *TINY)
    assert result.returncode == 2
    assert "neither a folder nor a git revision" in result.stderr
