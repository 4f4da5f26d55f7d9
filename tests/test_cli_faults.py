"""The ``uni6d`` commands under faults and hostile arguments: one-line errors, no clobbered run.

Ctrl-C, a full disk and a diverging loss end a command with a one-line message and an exit
status; a second run into a busy folder is refused; output names stay inside ``--out``;
``uni6d predict`` refuses inputs it would silently get wrong; files follow the umask.
"""

import errno
import json
import os
import shlex
import socket
import stat
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
import torch

import uni6d_tv.engine.checkpoint as checkpoint_module
import uni6d_tv.engine.train as train_module
from test_cli_engine import _fails, _fake_run, _train_args, synth_data  # noqa: F401 - synth_data is a fixture
from uni6d_tv.cli import main
from uni6d_tv.engine import load_checkpoint, save_checkpoint
from uni6d_tv.engine.run_lock import LOCK_NAME


def _exits(argv, capsys, code, *expected):
    """Run ``uni6d argv``: it must exit with ``code`` and a one-line stderr message holding ``expected``."""
    with pytest.raises(SystemExit) as excinfo:
        main(argv)
    assert excinfo.value.code == code
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err, err
    for text in expected:
        assert text in last, err
    return last


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield 0o644
    os.umask(old)


# --- item 3: one run per folder -------------------------------------------------------------


def _write_lock(run: Path, pid: int, host: str):
    run.mkdir(parents=True, exist_ok=True)
    (run / LOCK_NAME).write_text(json.dumps({"pid": pid, "host": host, "started": "earlier"}))


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_a_second_run_into_a_busy_folder_is_refused(synth_data, tmp_path, capsys):
    run = tmp_path / "run"
    for pid, host in ((os.getpid(), socket.gethostname()), (_dead_pid(), "another-host")):
        _write_lock(run, pid, host)
        _fails(_train_args(synth_data, run, "--max-iters", "1"), capsys, "another training run is writing into")
        assert sorted(p.name for p in run.iterdir()) == [LOCK_NAME]  # nothing written
    # a lock whose process has ended on this host is stale: replaced, and the run goes ahead
    _write_lock(run, _dead_pid(), socket.gethostname())
    with pytest.warns(UserWarning, match="replacing the stale lock"):
        assert main(_train_args(synth_data, run, "--max-iters", "1")) == 0
    assert (run / "last.pt").is_file() and not (run / LOCK_NAME).exists()  # released at the end


# --- item 5: faults end in one line ---------------------------------------------------------


def test_ctrl_c_prints_the_resume_command_and_resuming_finishes(synth_data, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    real = train_module.train_one_epoch
    calls = []

    def interrupted_in_epoch_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(train_module, "train_one_epoch", interrupted_in_epoch_2)
    argv = _train_args(synth_data, run)
    last = _exits(argv, capsys, 130, "interrupted", "continue with: uni6d train", "--resume")
    assert not (run / LOCK_NAME).exists()
    monkeypatch.setattr(train_module, "train_one_epoch", real)
    command = shlex.split(last.split("continue with: ", 1)[1])
    assert command[0] == "uni6d" and main(command[1:]) == 0
    assert "finished after 2/2 epochs" in capsys.readouterr().out

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_module, "train_one_epoch", interrupted)
    _exits(_train_args(synth_data, tmp_path / "fresh"), capsys, 130, "interrupted", "no checkpoint was written yet")


def test_a_full_disk_names_enospc_and_the_checkpoint(synth_data, tmp_path, capsys, monkeypatch):
    real_save = torch.save

    def save_to_a_full_disk(obj, f, *args, **kwargs):
        with open("/dev/full", "wb") as full:  # the kernel's always-full device: a real ENOSPC
            real_save(obj, full, *args, **kwargs)
            full.flush()

    if not os.path.exists("/dev/full"):
        pytest.skip("needs /dev/full")
    monkeypatch.setattr(checkpoint_module.torch, "save", save_to_a_full_disk)
    run = tmp_path / "run"
    _exits(_train_args(synth_data, run, "--max-iters", "1"), capsys, 1,
           "No space left on device (ENOSPC)", str(run / "last.pt"))  # fmt: skip
    assert sorted(p.name for p in run.iterdir()) == ["config.json", "log.jsonl"]  # no temporary file, no lock


def test_save_checkpoint_names_the_file_on_a_write_error(tmp_path, monkeypatch):
    def fail(obj, f, *args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    save_checkpoint({"a": 1}, tmp_path / "last.pt")
    monkeypatch.setattr(checkpoint_module.torch, "save", fail)
    with pytest.raises(OSError, match="No space left") as excinfo:
        save_checkpoint({"a": 2}, tmp_path / "last.pt")
    assert excinfo.value.errno == errno.ENOSPC and excinfo.value.filename == str(tmp_path / "last.pt")
    monkeypatch.undo()
    assert torch.load(tmp_path / "last.pt", weights_only=True) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]


def test_a_diverging_loss_is_one_line_and_claims_no_checkpoint_it_lacks(synth_data, tmp_path, capsys, monkeypatch):
    from test_engine_fit import BoxesDataset, _config, tiny_maskrcnn

    class ExplodingAfter(BoxesDataset):
        """Finite for the first ``good`` samples, then infinite."""

        def __init__(self, good):
            super().__init__(2)
            self.good, self.loaded = good, 0

        def __getitem__(self, i):
            image, target = super().__getitem__(i)
            self.loaded += 1
            return (image if self.loaded <= self.good else image * float("inf")), target

    with pytest.raises(FloatingPointError, match="no checkpoint was written in this run"):
        train_module.fit(tiny_maskrcnn(), ExplodingAfter(0), _config(epochs=1), out_dir=tmp_path / "a")
    with pytest.raises(FloatingPointError, match=r"last\.pt holds the state after step 1"):
        train_module.fit(tiny_maskrcnn(), ExplodingAfter(2), _config(epochs=2), out_dir=tmp_path / "b")

    def diverging(*args, **kwargs):
        raise FloatingPointError("training loss is nan at iteration 1")

    monkeypatch.setattr(train_module, "train_one_epoch", diverging)
    _exits(_train_args(synth_data, tmp_path / "c"), capsys, 1, "loss is nan", "no checkpoint was written in this run")


def _png_header_only(path: Path, width: int, height: int) -> Path:
    def chunk(kind, data):
        return len(data).to_bytes(4, "big") + kind + data + zlib.crc32(kind + data).to_bytes(4, "big")

    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 2, 0, 0, 0])
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))
    return path


def test_a_png_header_claiming_a_huge_image_is_refused_naming_it(tmp_path):
    from uni6d_tv.datasets.files import read_image_size

    bomb = _png_header_only(tmp_path / "bomb.png", 20000, 20000)
    with pytest.raises(ValueError, match=r"refused colour image .*bomb\.png.*pixels"):
        read_image_size(bomb, "colour image")


def test_a_corrupt_backbone_file_in_the_hub_cache_is_named(tmp_path):
    from torchvision.models import ResNet18_Weights

    import uni6d_tv

    previous = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path))
    try:
        cached = tmp_path / "checkpoints" / Path(ResNet18_Weights.IMAGENET1K_V1.url).name
        cached.parent.mkdir()
        cached.write_bytes(b"this is not a checkpoint")
        with pytest.raises(ValueError, match=rf"cached .* file {cached} is unreadable.*delete it"):
            uni6d_tv.uni6d_resnet18_fpn(num_classes=3, weights_backbone="cached")
    finally:
        torch.hub.set_dir(previous)


# --- a trained tiny run for the commands that need real outputs ------------------------------


@pytest.fixture(scope="module")
def trained(synth_data, tmp_path_factory):
    old = os.umask(0o022)
    try:
        run = tmp_path_factory.mktemp("trained") / "run"
        assert main(_train_args(synth_data, run, "--epochs", "1", "--max-iters", "1")) == 0
    finally:
        os.umask(old)
    return run / "last.pt"


# --- item 13: modes, eval defaults, BOP file names -----------------------------------------


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def test_outputs_follow_the_umask_like_open(trained, tmp_path, umask_022):
    from uni6d_tv.metrics import BopResult, write_bop_results
    from uni6d_tv.engine.predict import write_predictions

    assert _mode(trained) == umask_022 == _mode(trained.parent / "config.json")
    bop = write_bop_results(tmp_path / "uni6d_x-test.csv", [BopResult(1, 2, 3, 0.5, torch.eye(3), torch.zeros(3))])
    predictions = write_predictions([], tmp_path / "predictions.json")
    assert _mode(bop) == _mode(predictions) == umask_022
    os.umask(0o077)
    assert _mode(save_checkpoint({"a": 1}, tmp_path / "private.pt")) == 0o600


def _edited_checkpoint(trained: Path, folder: Path, **spec_kwargs) -> Path:
    checkpoint = load_checkpoint(trained)
    checkpoint["metadata"]["obj_ids"] = {2: 2}  # as if trained on object 2 alone
    checkpoint["metadata"]["class_names"] = {2: checkpoint["metadata"]["class_names"][2]}
    checkpoint["model_spec"]["kwargs"].update(spec_kwargs)
    folder.mkdir()
    return save_checkpoint(checkpoint, folder / "last.pt")


def test_eval_warns_of_unscored_objects_and_writes_no_empty_bop_file(synth_data, trained, tmp_path, capsys):
    subset = _edited_checkpoint(trained, tmp_path / "subset", box_score_thresh=0.99)  # nothing detected
    out = tmp_path / "eval"
    # a split given with a trailing slash names the same folder and the same results file
    assert main(["eval", "--data", str(synth_data), "--split", "train_synt/", "--checkpoint", str(subset),
                 "--out", str(out), "--device", "cpu", "--no-progress"]) == 0  # fmt: skip
    captured = capsys.readouterr()
    assert "trained on objects [2] only; the dataset's objects [5] are not scored" in captured.err
    assert "no detections" in captured.out and "uni6d_synth-train-synt.csv not written" in captured.out
    assert not list(out.glob("*.csv.tmp")) and not (out / "uni6d_synth-train-synt.csv").exists()
    assert (out / "pose_metrics.csv").is_file()


def test_eval_without_split_uses_the_split_the_dataset_has(synth_data, trained, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "--data", str(synth_data), "--checkpoint", str(trained), "--out", str(out),
                 "--device", "cpu", "--no-progress", "--method", "uni6d-r18"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "has no 'test' split; using --split train_synt" in printed
    assert json.loads((out / "summary.json").read_text())["split"] == "train_synt"
    # a model one step old may detect nothing, and then says so instead of writing the file
    assert (out / "uni6d-r18_synth-train-synt.csv").is_file() != ("no detections" in printed)


# --- item 6: output names stay inside --out -------------------------------------------------


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--method", "../../X"], "method '../../X' breaks BOP's file name rule"),
        (["--method", "my_method"], "method 'my_method' breaks BOP's file name rule"),
        (["--bop-dataset", "my_data"], "dataset 'my_data' breaks"),
        (["--split", "train_synt_a"], "split 'train_synt_a' breaks"),
    ],
)
def test_eval_refuses_output_names_before_any_work(synth_data, tmp_path, capsys, extra, message):
    before = sorted(tmp_path.parent.rglob("*"))
    argv = ["eval", "--data", str(synth_data), "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "o"),
            "--split", "train_synt", *extra]  # fmt: skip
    _fails(argv, capsys, message)  # refused before the (missing) checkpoint is even opened
    assert sorted(tmp_path.parent.rglob("*")) == before


def test_bop_results_file_names_parse_as_the_bop_toolkit_reads_them():
    from uni6d_tv.metrics import bop_results_filename

    assert bop_results_filename("uni6d", "ycbv", "test") == "uni6d_ycbv-test.csv"
    assert bop_results_filename("uni6d-r18", "tless", "test_primesense") == "uni6d-r18_tless-test-primesense.csv"
    for name in ("uni6d_lmo-train-pbr.csv", bop_results_filename("uni6d", "lmo", "train_pbr")):
        # the toolkit's rule: method up to the first "_", then dataset-split-type split at "-"
        method, rest = name[: -len(".csv")].split("_", 1)
        assert (method, *rest.split("-")) == ("uni6d", "lmo", "train", "pbr")
    for bad in (("a.b", "lmo", "test"), ("uni6d", "lm-o", "test"), ("uni6d", "lmo", "te/st"), ("", "lmo", "test")):
        with pytest.raises(ValueError, match="breaks BOP's file name rule"):
            bop_results_filename(*bad)


# --- item 7: uni6d predict ------------------------------------------------------------------


def test_predict_gives_images_with_one_basename_distinct_names(synth_data, trained, tmp_path, capsys):
    import shutil

    scene = synth_data / "train_synt" / "000000"
    paths = []
    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        paths.append(shutil.copy(scene / "rgb" / "000000.png", tmp_path / folder / "x.png"))
    depth = str(scene / "depth" / "000000.png")
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(trained), "--rgb", *map(str, paths), "--depth", depth, depth,
                 "--K", str(synth_data / "camera.json"), "--depth-scale", "0.0001", "--score-threshold", "0",
                 "--out", str(out), "--device", "cpu", "--no-progress"]) == 0  # fmt: skip
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["a_x.png", "b_x.png"]
    assert {r["image"] for r in json.loads((out / "predictions.json").read_text())} <= {"a_x", "b_x"}
    same = ["predict", "--checkpoint", str(trained), "--rgb", str(paths[0]), str(paths[0]), "--depth", depth, depth,
            "--K", "80,80,40,32", "--depth-scale", "0.0001", "--out", str(tmp_path / "p2")]  # fmt: skip
    _fails(same, capsys, "more than once")


def test_predict_refuses_a_colour_depth_image_and_a_nan_threshold(synth_data, tmp_path, capsys):
    checkpoint = _fake_run(tmp_path / "run", "uni6d_resnet18_fpn", num_classes=3)
    rgb = str(synth_data / "train_synt" / "000000" / "rgb" / "000000.png")
    common = ["predict", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "p"), "--K", "80,80,40,32"]
    _fails([*common, "--rgb", rgb, "--depth", rgb, "--depth-scale", "0.001"], capsys, "has 3 channels")
    depth = str(synth_data / "train_synt" / "000000" / "depth" / "000000.png")
    _fails([*common, "--rgb", rgb, "--depth", depth, "--score-threshold", "nan"], capsys, "expected a finite number")
    assert not (tmp_path / "p").exists()
