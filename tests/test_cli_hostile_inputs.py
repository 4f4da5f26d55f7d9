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
    # and over the checkpoint, when predicting on a dataset
    moved = checkpoint.rename(out / "predictions.json")
    _fails(["predict", "--checkpoint", str(moved), "--data", str(synth_data), "--split", "train_synt", "--out",
            str(out), "--device", "cpu", "--no-progress"], capsys, "would be written over the input --checkpoint")  # fmt: skip
    assert moved.is_file()


def _exits(argv, capsys, code, *expected):
    """``uni6d argv`` exits with ``code`` and a one-line message holding ``expected``, no traceback."""
    with pytest.raises(SystemExit) as excinfo:
        main(argv)
    assert excinfo.value.code == code
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for text in expected:
        assert text in err, err
    return err


def _tiny_checkpoint(path, change=None):
    """A checkpoint of a real, tiny uni6d_resnet18_fpn; ``change(state_dict)`` edits its weights first."""
    import torch

    from test_cli_engine import TINY_MODEL
    from uni6d_tv.engine import CHECKPOINT_FORMAT, ModelSpec, save_checkpoint
    from uni6d_tv.engine.config import TrainConfig

    kwargs = dict(num_classes=3, weights_backbone=None, fpn_channels=16, min_size=64, max_size=80,
                  object_points=torch.rand(3, 8, 3) * 0.05, **TINY_MODEL)  # fmt: skip
    spec = ModelSpec("uni6d_resnet18_fpn", kwargs)
    state = spec.build().state_dict()
    if change is not None:
        change(state)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(
        {"format": CHECKPOINT_FORMAT, "model_spec": spec.to_dict(), "model": state, "optimizer": {},
         "config": TrainConfig().to_dict(), "metadata": {}},
        path,
    )  # fmt: skip
    return path


# --- item 9: training and checkpoints ----------------------------------------------------------


def test_an_infinite_learning_rate_is_refused_before_training(synth_data, tmp_path, capsys):
    from test_cli_engine import _train_args
    from uni6d_tv.engine.config import TrainConfig

    for value in (float("inf"), float("nan")):
        with pytest.raises(ValueError, match="TrainConfig.lr must be finite"):
            TrainConfig(lr=value)
    _exits(_train_args(synth_data, tmp_path / "run", "--lr", "inf"), capsys, 2, "TrainConfig.lr must be finite")
    assert not (tmp_path / "run" / "last.pt").exists()


def test_weights_that_turn_nan_are_never_checkpointed(synth_data, tmp_path, capsys, monkeypatch):
    """A step with a finite loss can still overflow the weights: the checkpoint keeps the last good state."""
    import torch

    import uni6d_tv.engine.train as train_module
    from test_cli_engine import _train_args

    real = train_module.build_optimizer
    steps = []

    def optimizer_that_overflows_on_its_second_step(params, config):
        optimizer = real(params, config)

        def overflow(optimizer, args, kwargs):
            steps.append(1)
            if len(steps) == 2:
                with torch.no_grad():
                    for group in optimizer.param_groups:
                        for parameter in group["params"]:
                            parameter.fill_(float("nan"))

        optimizer.register_step_post_hook(overflow)
        return optimizer

    monkeypatch.setattr(train_module, "build_optimizer", optimizer_that_overflows_on_its_second_step)
    run = tmp_path / "run"
    # one image a batch, so epoch 1 is 2 steps: a checkpoint after step 1, then resumed; the
    # weights turn NaN in step 2, whose loss was finite
    assert main(_train_args(synth_data, run, "--batch-size", "1", "--max-iters", "1")) == 0
    err = _exits(_train_args(synth_data, run, "--batch-size", "1", "--resume"), capsys, 1,
                 "weights are not finite after step 2", f"{run / 'last.pt'} holds the state after step 1")  # fmt: skip
    from uni6d_tv.engine import load_checkpoint, load_model

    checkpoint = load_checkpoint(run / "last.pt")
    assert checkpoint["global_step"] == 1, err
    load_model(checkpoint)  # the state after step 1 is finite and loads


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda state: state["roi_heads.box_predictor.cls_score.weight"].fill_(float("nan")), "not finite"),
        (lambda state: state["roi_heads.object_points"].mul_(1000.0), "expected metres"),
    ],
    ids=["nan-weights", "millimetre-points"],
)
def test_a_checkpoint_of_nan_weights_or_millimetre_points_is_refused(tmp_path, capsys, change, message):
    from uni6d_tv.engine import load_model

    checkpoint = _tiny_checkpoint(tmp_path / "run" / "last.pt", change)
    with pytest.raises(ValueError, match=message):
        load_model(checkpoint)
    rgb = tmp_path / "rgb.png"
    _write_png(rgb, 8)
    depth = tmp_path / "depth.png"
    _write_png(depth, 16)
    argv = ["predict", "--checkpoint", str(checkpoint), "--rgb", str(rgb), "--depth", str(depth), "--K", "50,50,16,12",
            "--depth-scale", "0.001", "--out", str(tmp_path / "pred"), "--device", "cpu", "--no-progress"]  # fmt: skip
    _exits(argv, capsys, 2, message, str(checkpoint))


def test_training_on_a_split_without_instances_is_refused(synth_data, tmp_path, capsys):
    from test_cli_engine import _train_args

    data = tmp_path / "data"
    shutil.copytree(synth_data, data)
    for scene_gt in (data / "train_synt").glob("*/scene_gt.json"):
        scene_gt.write_text(json.dumps({key: [] for key in json.loads(scene_gt.read_text())}))
    for scene_info in (data / "train_synt").glob("*/scene_gt_info.json"):
        scene_info.write_text(json.dumps({key: [] for key in json.loads(scene_info.read_text())}))
    _exits(_train_args(data, tmp_path / "run"), capsys, 2, "holds no object instances")
    assert not (tmp_path / "run" / "last.pt").exists()


# --- item 10: image bit depths -----------------------------------------------------------------


def _write_png(path, bits, size=(24, 32), channels=None):
    import cv2
    import numpy as np

    dtype = np.uint8 if bits == 8 else np.uint16
    shape = size + ((channels,) if channels else ())
    image = np.full(shape, 200 if bits == 8 else 1000, dtype=dtype)
    if channels is None and bits == 8 and "depth" not in path.name:
        image = np.full(size + (3,), 128, dtype=np.uint8)
    assert cv2.imwrite(str(path), image)
    return path


def test_a_16_bit_colour_image_and_an_8_bit_depth_image_are_refused(tmp_path, capsys):
    import torch

    from uni6d_tv.engine.predict import read_rgbd

    K = torch.tensor([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    rgb8, rgb16 = _write_png(tmp_path / "rgb8.png", 8), _write_png(tmp_path / "rgb16.png", 16, channels=3)
    depth16, depth8 = _write_png(tmp_path / "depth16.png", 16), _write_png(tmp_path / "depth8.png", 8)
    read_rgbd(rgb8, depth16, K, depth_scale=0.001)  # the usual pair is read
    with pytest.raises(ValueError, match=r"rgb16\.png has 16-bit pixels .*expected an 8-bit colour image"):
        read_rgbd(rgb16, depth16, K, depth_scale=0.001)
    with pytest.raises(ValueError, match=r"depth8\.png has 8-bit pixels"):
        read_rgbd(rgb8, depth8, K, depth_scale=0.001)


# --- item 11: a real full disk ------------------------------------------------------------------


def test_a_failed_write_inside_torch_save_raises_its_enospc(tmp_path, monkeypatch):
    """torch's zip writer turns a failed write into RuntimeError('unexpected pos'): the OSError comes out."""
    import errno
    import io

    import torch

    import uni6d_tv.engine.checkpoint as checkpoint_module

    real_fdopen = checkpoint_module.os.fdopen

    class FullAfter(io.RawIOBase):
        def __init__(self, file, budget):
            self.file, self.budget = file, budget

        def writable(self):
            return True

        def write(self, data):
            if self.budget < len(data):
                raise OSError(errno.ENOSPC, "No space left on device")
            self.budget -= len(data)
            return self.file.write(data)

        def close(self):
            self.file.close()
            super().close()

        def fileno(self):
            return self.file.fileno()

    monkeypatch.setattr(
        checkpoint_module.os, "fdopen", lambda fd, mode: io.BufferedWriter(FullAfter(real_fdopen(fd, mode), 20000))
    )
    target = tmp_path / "last.pt"
    with pytest.raises(OSError) as excinfo:
        checkpoint_module.save_checkpoint({"w": torch.zeros(100000)}, target)
    assert excinfo.value.errno == errno.ENOSPC and excinfo.value.filename == str(target)
    assert list(tmp_path.iterdir()) == []  # the temporary file is gone


@pytest.fixture
def small_filesystem(tmp_path):
    """A 1 MiB tmpfs (it fills in the middle of a checkpoint), where root may mount one; skipped elsewhere."""
    import os
    import subprocess

    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("mounting a small tmpfs needs root")
    folder = tmp_path / "small"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    yield folder
    subprocess.run(["umount", str(folder)], check=True)


def test_a_real_full_disk_during_a_checkpoint_is_one_enospc_line(synth_data, small_filesystem, capsys):
    from test_cli_engine import _train_args

    run = small_filesystem / "run"
    _exits(_train_args(synth_data, run, "--max-iters", "1"), capsys, 1, "ENOSPC", str(run / "last.pt"), "free some disk")
    assert not list(run.glob(".last.pt.*.tmp"))


# --- item 12: TypeError -------------------------------------------------------------------------


def test_values_of_the_wrong_type_end_in_one_line(synth_data, tmp_path, capsys):
    from test_cli_engine import _train_args
    from uni6d_tv.engine.config import TrainConfig

    argv = _train_args(synth_data, tmp_path / "a")
    argv[argv.index("--model-kwargs") + 1] = json.dumps({"box_detections_per_img": "4"})
    _exits(argv, capsys, 2, "box_detections_per_img='4' must be an int")
    config = tmp_path / "config.json"
    config.write_text(json.dumps({"lr": "0.1"}))
    _exits(_train_args(synth_data, tmp_path / "b", "--config", str(config)), capsys, 2, "TrainConfig.lr must be a number",
           str(config))  # fmt: skip
    config.write_text(json.dumps(["lr", 0.1]))
    _exits(_train_args(synth_data, tmp_path / "c", "--config", str(config)), capsys, 2, str(config))
    for bad in ({"amp": "yes"}, {"device": 0}, {"lr_milestones": "15"}, {"seed": 1.5}):
        with pytest.raises(TypeError, match=f"TrainConfig.{next(iter(bad))} must be"):
            TrainConfig(**bad)
    # a checkpoint whose spec holds a kwarg of the wrong type
    from uni6d_tv.engine import CHECKPOINT_FORMAT, save_checkpoint

    checkpoint = tmp_path / "bad.pt"
    save_checkpoint({"format": CHECKPOINT_FORMAT, "model": {}, "metadata": {},
                     "model_spec": {"arch": "uni6d_resnet18_fpn", "kwargs": {"num_classes": "3"}}}, checkpoint)  # fmt: skip
    _exits(["predict", "--checkpoint", str(checkpoint), "--data", str(synth_data), "--split", "train_synt",
            "--out", str(tmp_path / "p"), "--device", "cpu"], capsys, 2, str(checkpoint))  # fmt: skip


# --- item 13: small and large images -------------------------------------------------------------


def test_a_frame_too_thin_for_the_resize_is_refused_by_name():
    import torch

    import uni6d_tv

    model = uni6d_tv.uni6d_resnet18_fpn(num_classes=3, weights_backbone=None, fpn_channels=16, min_size=64, max_size=128)
    model.eval()
    for height, width in ((2, 2000), (1, 129)):
        K = torch.tensor([[50.0, 0, width / 2], [0, 50.0, height / 2], [0, 0, 1]])
        frame = uni6d_tv.encode_rgbd(torch.rand(height, width, 3), torch.ones(height, width), K)
        with pytest.raises(ValueError, match=rf"a frame of {height}x{width} pixels .* shorter side must be at least"):
            with torch.no_grad():
                model([frame])
    K = torch.tensor([[50.0, 0, 64], [0, 50.0, 0.5], [0, 0, 1]])
    with torch.no_grad():
        model([uni6d_tv.encode_rgbd(torch.rand(1, 128, 3), torch.ones(1, 128), K)])  # one pixel across stays


def _png_header(path, width, height):
    """A PNG that claims ``width`` x ``height`` pixels in a few bytes (its pixel data is cut off)."""
    import struct
    import zlib

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 64)))
    return path


def test_an_image_claiming_too_many_pixels_is_refused_before_decoding(tmp_path, capsys):
    import torch

    from uni6d_tv.datasets.files import MAX_IMAGE_PIXELS, read_image, read_image_size
    from uni6d_tv.engine.predict import read_rgbd

    large = _png_header(tmp_path / "large.png", 7000, 7000)
    assert 7000 * 7000 > MAX_IMAGE_PIXELS
    for read in (lambda: read_image(large, "BOP colour image", color=True), lambda: read_image_size(large, "image"),
                 lambda: read_image(large, "BOP depth image", depth=True)):  # fmt: skip
        with pytest.raises(ValueError, match=r"large\.png: its header claims 7000x7000 pixels"):
            read()
    # past PIL's own limit, which refuses to give the size
    huge = _png_header(tmp_path / "huge.png", 20000, 20000)
    with pytest.raises(ValueError, match=r"huge\.png: its header claims an image over PIL's limit .*400000000"):
        read_image(huge, "BOP colour image", color=True)
    depth = _write_png(tmp_path / "depth.png", 16)
    K = torch.tensor([[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]])
    with pytest.raises(ValueError, match="header claims 7000x7000"):
        read_rgbd(large, depth, K, depth_scale=0.001)


def test_a_background_image_claiming_too_many_pixels_is_refused(scene, tmp_path):
    from uni6d_tv import transforms as T

    huge = _png_header(tmp_path / "huge.png", 7000, 7000)
    with pytest.raises(ValueError, match=r"background image .*huge\.png: its header claims 7000x7000"):
        T.RandomBackground([huge], p=1)(scene.frame, scene.target)


# --- item 14: JSON and arguments ------------------------------------------------------------------


def test_json_with_infinity_or_deep_nesting_is_one_clear_error(tmp_path):
    from uni6d_tv.datasets import read_bop_test_targets
    from uni6d_tv.datasets.files import read_json

    path = tmp_path / "test_targets_bop19.json"
    path.write_text('[{"scene_id": Infinity, "im_id": 0}]')
    with pytest.raises(ValueError, match=r"test_targets_bop19\.json: Infinity is not a JSON number"):
        read_bop_test_targets(path)
    path.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(ValueError, match=r"test_targets_bop19\.json: nested too deeply"):
        read_json(path, "BOP test targets file")
    path.write_bytes(b'{"a": "\xff"}')
    with pytest.raises(ValueError, match="not UTF-8"):
        read_json(path)


def test_arguments_are_checked_before_they_allocate_or_reach_torch(synth_data, tmp_path, capsys):
    import torch

    from test_cli_engine import _train_args

    _exits(_train_args(synth_data, tmp_path / "a", "--num-points", "1000000000"), capsys, 2, "num_model_points")
    if not torch.cuda.is_available():
        argv = _train_args(synth_data, tmp_path / "b")
        argv[argv.index("--device") + 1] = "cuda"
        _exits(argv, capsys, 2, "CUDA is not available")


def test_a_path_that_is_a_folder_or_a_device_is_named_so(synth_data, tmp_path, capsys):
    common = ["predict", "--data", str(synth_data), "--split", "train_synt", "--out", str(tmp_path / "p"),
              "--device", "cpu"]  # fmt: skip
    _exits([*common, "--checkpoint", str(tmp_path)], capsys, 2, f"checkpoint {tmp_path} is a folder, not a file")
    _exits([*common, "--checkpoint", "/dev/null"], capsys, 2, "checkpoint /dev/null is not a regular file")
    _exits(["score", "--results", str(tmp_path), "--data", str(synth_data), "--split", "train_synt"], capsys, 2,
           "is a folder, not a file")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda ckpt: ckpt.update(metadata=["class names"]), "metadata that is not a dict"),
        (lambda ckpt: ckpt["model"].update({"roi_heads.object_points": ckpt["model"]["roi_heads.object_points"][:, :0]}),
         "roi_heads.object_points of shape (3, 0, 3)"),
    ],
    ids=["list-metadata", "no-model-points"],
)
def test_a_checkpoint_with_bad_metadata_or_no_model_points_is_one_line(synth_data, tmp_path, capsys, edit, message):
    import torch

    from uni6d_tv.engine import save_checkpoint

    path = _tiny_checkpoint(tmp_path / "run" / "last.pt")
    checkpoint = torch.load(path, weights_only=True)
    edit(checkpoint)
    save_checkpoint(checkpoint, path)
    _exits(["predict", "--checkpoint", str(path), "--data", str(synth_data), "--split", "train_synt", "--out",
            str(tmp_path / "p"), "--device", "cpu", "--no-progress"], capsys, 2, message)  # fmt: skip
