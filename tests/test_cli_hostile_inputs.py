"""The ``uni6d`` commands against hostile input, round 3 (issue 23): nothing lost, nothing
silently wrong, every failure one line."""

import json
import shutil

import pytest

from test_cli_engine import _fails, _fake_run, synth_data  # noqa: F401 - synth_data is a fixture
from uni6d_tv.cli import main


def _snapshot(root):
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --- item 4: predict never writes over an input ----------------------------------------------


def test_predict_refuses_to_write_an_overlay_over_its_input(synth_data, tmp_path, capsys):
    checkpoint = _fake_run(tmp_path / "run", "uni6d_resnet18_fpn", num_classes=3)
    scene = synth_data / "train_synt" / "000000"
    out = tmp_path / "pred"
    (out / "overlays").mkdir(parents=True)
    rgb = shutil.copy(scene / "rgb" / "000000.png", out / "overlays" / "000000.png")
    depth = shutil.copy(scene / "depth" / "000000.png", out / "depth.png")
    before = _snapshot(tmp_path)
    common = ["predict", "--checkpoint", str(checkpoint), "--K", "80,80,40,32", "--depth-scale", "0.0001",
              "--out", str(out), "--device", "cpu", "--no-progress"]  # fmt: skip
    _fails([*common, "--rgb", str(rgb), "--depth", str(depth)], capsys, "would be written over the input --rgb")
    # and the predictions file over a --K file
    K = out / "predictions.json"
    K.write_text(json.dumps({"fx": 80, "fy": 80, "cx": 40, "cy": 32}))
    before = _snapshot(tmp_path)
    argv = [*common, "--rgb", str(scene / "rgb" / "000000.png"), "--depth", str(depth), "--overlay", "none"]
    argv[argv.index("80,80,40,32")] = str(K)
    _fails(argv, capsys, "the predictions file would be written over the input --K")
    assert _snapshot(tmp_path) == before
