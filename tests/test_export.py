"""Export: a trace that holds at any frame size, ONNX matching eager, torch.compile, the state dict.

The models are test_model's small ResNet-18 Uni6D at 64x80 (``min_size=64``): a frame of
another size is resized inside the graph, and a score threshold between the frames' scores
gives them different detection counts.
"""

import io
import json
import warnings

import pytest
import torch

from test_model import SCENE_A, SCENE_B, render_scene, small_model
from uni6d_tv.export import ABC_POSE_OUTPUTS, DETECTION_OUTPUTS, TensorOutputs


@pytest.fixture(scope="module")
def frames():
    """A frame at the exported 64x80 and one at 96x112, which the model resizes to 64x75."""
    exported = render_scene(SCENE_A)[0].as_subclass(torch.Tensor)
    other = render_scene(SCENE_B, height=96, width=112, focal=150.0)[0].as_subclass(torch.Tensor)
    return exported, other


def _scores(model, frame):
    with torch.no_grad():
        return model([frame])[0]["scores"]


@pytest.fixture(scope="module")
def model(frames):
    """An eval model whose score threshold keeps a different number of detections per frame."""
    model = small_model(box_score_thresh=0.0).eval()
    exported, other = (_scores(model, f) for f in frames)
    for count in range(1, len(other) - 1):
        # halfway between two scores of the other frame, far from both in float32 terms
        threshold = (other[count - 1] + other[count]).item() / 2
        gaps = torch.cat((exported, other)).sub(threshold).abs().min().item()
        kept = int((exported > threshold).sum())
        if kept not in (0, count, len(exported)) and gaps > 1e-4:
            model.roi_heads.score_thresh = threshold
            return model
    pytest.fail("no score threshold gives the two frames different detection counts")


def _counts(model, frames):
    return [_scores(model, f).shape[0] for f in frames]


def _assert_outputs_close(got, expected, names):
    assert len(got) == len(expected) == len(names)
    for name, g, e in zip(names, got, expected):
        g = torch.as_tensor(g)
        assert g.shape == e.shape, name
        tolerance = {"boxes": 1e-3, "masks": 1e-3}.get(name, 1e-5)
        torch.testing.assert_close(g.to(e.dtype), e, rtol=0, atol=tolerance, msg=name)


def test_the_two_frames_have_different_detection_counts(model, frames):
    exported, other = _counts(model, frames)
    assert 0 < exported and 0 < other and exported != other


def test_trace_holds_at_another_size(model, frames):
    exported, other = frames
    wrapper = TensorOutputs(model).eval()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        traced = torch.jit.trace(wrapper, (exported,), check_trace=False)
        for frame in (exported, other):
            _assert_outputs_close(traced(frame), wrapper(frame), wrapper.output_names)


def test_onnxruntime_matches_eager_at_another_size(model, frames, tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from uni6d_tv.export import compare_onnx, export_onnx

    path = export_onnx(model, tmp_path / "uni6d.onnx", example_frame=frames[0])
    for frame in frames:
        differences = compare_onnx(path, model, frame)
        assert set(differences) == set(DETECTION_OUTPUTS + ABC_POSE_OUTPUTS)
        assert differences["boxes"] < 1e-3 and differences["masks"] < 1e-3, differences
        assert max(differences[k] for k in ("scores", "rotations", "translations", "quaternions")) < 1e-5
        # the abc poses of an untrained model hang on mask probabilities at the 0.5 threshold,
        # where a last-bit difference moves a cell in or out: their parity is tested on true
        # detections (test_abc_pose_recovers_the_true_pose_and_onnxruntime_matches_eager)
        assert differences["pose_fallback_abc"] == 0
        assert differences["labels"] == 0


@pytest.fixture(scope="module")
def exported_at_64x80(tmp_path_factory):
    """A model keeping every detection, exported at 64x80, and its ONNX file."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from uni6d_tv.export import export_onnx

    model = small_model(box_score_thresh=0.0).eval()
    frame = render_scene(SCENE_A)[0].as_subclass(torch.Tensor)
    return model, export_onnx(model, tmp_path_factory.mktemp("onnx") / "uni6d.onnx", example_frame=frame)


@pytest.mark.parametrize("height, width", [(480, 640), (240, 320), (600, 800), (720, 1280)])
def test_onnxruntime_matches_eager_at_common_frame_sizes(exported_at_64x80, height, width):
    """At 480x640 and 240x320 the model's scale (64/480, 64/240) is inexact: onnxruntime's
    nearest Resize picked other depth and geometry pixels than eager did (issue 24)."""
    from uni6d_tv.export import compare_onnx

    model, path = exported_at_64x80
    frame = render_scene(SCENE_B, height=height, width=width, focal=1.3 * width)[0].as_subclass(torch.Tensor)
    with torch.no_grad():
        assert len(model([frame])[0]["boxes"]) > 0
    differences = compare_onnx(path, model, frame)
    assert differences["labels"] == 0 and differences["boxes"] < 0.5, differences
    assert max(differences[k] for k in ("scores", "rotations", "translations", "quaternions")) < 1e-4, differences


class _AbcPose(torch.nn.Module):
    """:func:`abc_pose` of given detections, as a graph of tensors."""

    def forward(self, frame, boxes, masks, obj_coords, rotations, translations):
        from uni6d_tv.export import abc_pose

        detections = dict(boxes=boxes, masks=masks, obj_coords=obj_coords, rotations=rotations, translations=translations)
        return abc_pose(frame, detections)


def _true_detections(scene, size, grid=14):
    """A scene's frame and its ground truth as detections: pasted masks and object coordinates
    sampled on each box's grid; the RT poses (the fallback) set to the identity at 1 m."""
    from uni6d_tv.pose import sample_roi_grid

    frame, target = render_scene(scene, height=size[0], width=size[1], focal=1.3 * size[1])
    count = len(target["boxes"])
    coords = sample_roi_grid(target["obj_coords"][None], torch.zeros(count, dtype=torch.int64), target["boxes"], grid)
    return (frame.as_subclass(torch.Tensor), target["boxes"], target["masks"][:, None].float(), coords,
            torch.eye(3).expand(count, 3, 3).contiguous(), torch.tensor([[0.0, 0.0, 1.0]]).expand(count, 3).contiguous()), target  # fmt: skip


def test_abc_pose_recovers_the_true_pose_and_onnxruntime_matches_eager(tmp_path):
    """The graph's abc fit at other frame sizes and detection counts; its parity with
    fit_rigid_irls on the same correspondences is test_pose's."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import onnxruntime

    from test_pose import _angle_deg

    inputs, _ = _true_detections(SCENE_B, (64, 80))
    path = tmp_path / "abc.onnx"
    names = ["frame", "boxes", "masks", "obj_coords", "rotations", "translations"]
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(_AbcPose(), inputs, str(path), dynamo=False, opset_version=17, input_names=names,
                          output_names=["R", "t", "fallback"],
                          dynamic_axes={"frame": {1: "h", 2: "w"}, "boxes": {0: "n"}, "masks": {0: "n", 2: "h", 3: "w"},
                                        "obj_coords": {0: "n"}, "rotations": {0: "n"}, "translations": {0: "n"}})  # fmt: skip
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for size in ((240, 320), (480, 640)):
        inputs, target = _true_detections(SCENE_A, size)
        with torch.no_grad():
            R, t, fallback = _AbcPose()(*inputs)
        assert not fallback.any() and len(R) == 2
        assert _angle_deg(R, target["rotations"]).max() < 0.5
        assert (t - target["translations"]).norm(dim=-1).max() < 1e-3
        got = session.run(None, dict(zip(names, (x.numpy() for x in inputs))))
        assert _angle_deg(torch.from_numpy(got[0]), R).max() < 0.01
        assert (torch.from_numpy(got[1]) - t).norm(dim=-1).max() < 1e-5
        assert torch.equal(torch.from_numpy(got[2]), fallback)
    # too few masked cells: the RT pose, flagged
    inputs[2].zero_()
    R, t, fallback = _AbcPose()(*inputs)
    assert fallback.all() and torch.equal(R, inputs[4]) and torch.equal(t, inputs[5])


def test_obj_coords_are_an_output_when_the_model_returns_them(model, frames):
    model.return_obj_coords = True
    try:
        wrapper = TensorOutputs(model).eval()
        assert wrapper.output_names == DETECTION_OUTPUTS + ABC_POSE_OUTPUTS + ("obj_coords",)
        assert TensorOutputs(model, abc_pose=False).output_names == DETECTION_OUTPUTS + ("obj_coords",)
        with torch.no_grad():
            outputs = dict(zip(wrapper.output_names, wrapper(frames[1])))
        assert outputs["obj_coords"].shape[:2] == (outputs["boxes"].shape[0], 3)
    finally:
        model.return_obj_coords = False


def test_state_dict_holds_only_tensors():
    """torch.jit.trace and torch.onnx.export refuse any other state-dict entry."""
    model = small_model()
    state = model.state_dict()
    assert all(isinstance(v, torch.Tensor) for v in state.values())
    saved = json.loads(bytes(state["_extra_state"].tolist()).decode("utf-8"))
    assert saved == model.channels.to_dict() | {"reference_size": list(model.channels.reference_size)}


def test_loads_the_dict_extra_state_of_0_2_0_checkpoints():
    model = small_model()
    buffer = io.BytesIO()
    state = model.state_dict()
    state["_extra_state"] = {"channels": model.channels.to_dict()}  # how 0.2.0 saved it
    torch.save(state, buffer)
    buffer.seek(0)
    other = small_model(seed=1)
    other.load_state_dict(torch.load(buffer, weights_only=True))
    torch.testing.assert_close(other.state_dict()["backbone.body.conv1.weight"], state["backbone.body.conv1.weight"])
    state["_extra_state"] = {"channels": dict(model.channels.to_dict(), pe_dim=4)}
    with pytest.raises(ValueError, match="ChannelConfig"):
        small_model().load_state_dict(state)


def _innermost_library_frame(error):
    """``path:line`` of the innermost uni6d_tv or torchvision frame of an error and its causes."""
    import traceback

    frames = []
    while error is not None:
        # by the packages' own folders: a checkout may itself sit in a folder named uni6d_tv
        packages = ("/uni6d_tv/", "/torchvision/")
        frames += [f for f in traceback.extract_tb(error.__traceback__) if any(
            p in f.filename.replace("\\", "/").split("site-packages")[-1] for p in packages
        )]  # fmt: skip
        error = error.__cause__ or error.__context__
    assert frames, "no uni6d_tv or torchvision frame in the traceback"
    innermost = frames[-1]
    return f"{innermost.filename}:{innermost.lineno}"


@pytest.fixture(scope="module")
def rt_wrapper_and_frame():
    model = small_model(box_score_thresh=0.0, pose_source="rt").eval()
    return TensorOutputs(model).eval(), render_scene(SCENE_A)[0].as_subclass(torch.Tensor)


def test_torch_export_first_fails_in_torchvision(rt_wrapper_and_frame):
    """The package's own code traces: torch.export first stops at torchvision's data-dependent
    guard in the RPN's NMS (0.6.0 stopped at the frame check's ``if bad.any()``, issue 24)."""
    wrapper, frame = rt_wrapper_and_frame
    with torch.no_grad(), pytest.raises(Exception) as failed:
        torch.export.export(wrapper, (frame,))
    assert "torchvision/ops/boxes.py" in _innermost_library_frame(failed.value)


def test_onnx_dynamo_export_first_fails_in_torchvision(rt_wrapper_and_frame, tmp_path):
    pytest.importorskip("onnxscript", reason="torch.onnx.export(dynamo=True) needs onnxscript (the export extra)")
    wrapper, frame = rt_wrapper_and_frame
    with torch.no_grad(), pytest.raises(Exception) as failed:
        torch.onnx.export(wrapper, (frame,), str(tmp_path / "uni6d.onnx"), dynamo=True, fallback=False)
    assert "torchvision/ops/boxes.py" in _innermost_library_frame(failed.value)


def test_the_frame_check_is_an_assertion_of_an_exported_graph():
    """While torch.export traces, the frame's bounds become a runtime assertion of the graph."""
    from uni6d_tv.frame import ChannelConfig, encode_rgbd
    from uni6d_tv.models.validation import check_images

    class Checked(torch.nn.Module):
        def forward(self, frame):
            check_images([frame], channels=ChannelConfig())
            return frame.sum()

    K = [[10.0, 0.0, 4.5], [0.0, 10.0, 3.5], [0.0, 0.0, 1.0]]
    frame = encode_rgbd(torch.rand(3, 8, 10), torch.full((8, 10), 0.5), K).as_subclass(torch.Tensor)
    exported = torch.export.export(Checked(), (frame,)).module()
    torch.testing.assert_close(exported(frame), frame.sum())
    frame[3, 2, 2] = float("nan")
    with pytest.raises(RuntimeError, match="assertion"):
        exported(frame)


@pytest.mark.slow
def test_compiled_model_matches_eager(frames):
    """torch.compile captures the whole model (TorchDynamo, with the eager backend: inductor's
    code generation adds minutes of CPU, see BENCHMARKS.md, and is torch's to test)."""
    torch._dynamo.reset()
    # the RT head's poses: ICP's nearest neighbours can flip on the last bit that conv1's
    # cache changes (below), which no tolerance of the network's own outputs covers
    model = small_model(pose_source="rt").eval()
    compiled = torch.compile(model, backend="eager")
    with torch.no_grad():
        expected, got = model([frames[1]])[0], compiled([frames[1]])[0]
    assert got.keys() == expected.keys()
    # eager adds conv1's cached response to the position channels; the compiled graph runs the
    # plain convolution (the cache is skipped while compiling), which rounds differently
    for key in expected:
        torch.testing.assert_close(got[key], expected[key], rtol=1e-5, atol=1e-4, msg=key)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A small untrained checkpoint that keeps every detection."""
    from conftest import FEW_PROPOSALS
    from uni6d_tv.engine.checkpoint import CHECKPOINT_FORMAT, save_checkpoint
    from uni6d_tv.engine.model_spec import ModelSpec

    spec = ModelSpec(
        "uni6d_resnet18_fpn",
        {"num_classes": 3, "weights_backbone": None, "min_size": 48, "max_size": 64, "channels": "rgbd+uv+pe",
         "object_points": torch.rand(3, 8, 3) * 0.05, "num_model_points": 8, "representation_size": 32,
         "mask_head_layers": [8], "box_score_thresh": 0.0, "box_detections_per_img": 4, **FEW_PROPOSALS},
    )  # fmt: skip
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("checkpoint") / "last.pt"
    save_checkpoint({"format": CHECKPOINT_FORMAT, "model_spec": spec.to_dict(), "model": spec.build().state_dict()},
                    path)  # fmt: skip
    return path


def _export(checkpoint, out, *options):
    from uni6d_tv.cli import main

    return main(["export", "--checkpoint", str(checkpoint), "--format", "onnx", "--out", str(out),
                 "--size", "48", "64", *options])  # fmt: skip


def test_export_command_writes_a_checked_onnx_file(checkpoint, tmp_path, capsys):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    out = tmp_path / "uni6d.onnx"
    status = _export(checkpoint, out)
    printed = capsys.readouterr().out
    assert status == 0, printed
    assert out.is_file() and [p.name for p in tmp_path.iterdir()] == ["uni6d.onnx"]
    # checked at the traced size and at an inexact scale of it
    assert "traced at 48x64" in printed and "(48x64)" in printed and "(37x49)" in printed
    assert printed.count("max |difference|") == 2 * len(DETECTION_OUTPUTS + ABC_POSE_OUTPUTS)
    assert "> tolerance" not in printed and f"written to {out}" in printed


def test_export_command_refuses_to_replace_a_file_without_overwrite(checkpoint, tmp_path, capsys):
    """0.6.0 replaced any existing --out (issue 23)."""
    with pytest.raises(SystemExit, match="2"):
        _export(checkpoint, tmp_path / "uni6d.onnx", "--atol", "-1")
    assert "--atol must be a tolerance >= 0" in capsys.readouterr().err
    out = tmp_path / "uni6d.onnx"
    out.write_bytes(b"an earlier export")
    with pytest.raises(SystemExit) as refused:
        _export(checkpoint, out)
    assert refused.value.code == 2
    assert "--overwrite" in capsys.readouterr().err
    assert out.read_bytes() == b"an earlier export"


def test_export_command_never_replaces_the_checkpoint(checkpoint, tmp_path, capsys):
    """0.6.0 wrote the graph over the checkpoint it exported when --out named it (issue 23)."""
    before = checkpoint.read_bytes()
    link = tmp_path / "same.pt"
    link.symlink_to(checkpoint)
    for out, options in ((checkpoint, ()), (link, ("--overwrite",))):
        with pytest.raises(SystemExit) as refused:
            _export(checkpoint, out, *options)
        assert refused.value.code == 2
        assert "is the checkpoint being exported" in capsys.readouterr().err
    assert checkpoint.read_bytes() == before


def test_a_failed_export_check_writes_nothing(checkpoint, tmp_path, capsys, monkeypatch):
    """A mismatch leaves no file, and an existing --out as it was (0.6.0 left the failed graph, issue 23)."""
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import uni6d_tv.export

    def mismatch(path, model, frame):
        return dict.fromkeys(TensorOutputs(model).output_names, 0.0) | {"boxes": 17.0}

    monkeypatch.setattr(uni6d_tv.export, "compare_onnx", mismatch)
    out = tmp_path / "uni6d.onnx"
    assert _export(checkpoint, out) == 1
    assert list(tmp_path.iterdir()) == []
    assert "boxes on a synthetic frame at --size (48x64) differs from eager by 17" in capsys.readouterr().out
    out.write_bytes(b"an earlier export")
    assert _export(checkpoint, out, "--overwrite") == 1
    assert out.read_bytes() == b"an earlier export" and [p.name for p in tmp_path.iterdir()] == ["uni6d.onnx"]


def test_the_exported_abc_pose_is_the_eager_abc_source(model, frames):
    """export.abc_pose on the model's outputs gives what the model's own "abc" source gives:
    the same grid, the same mask weights (as the pasted masks have them), the same fallback."""
    from uni6d_tv.export import abc_pose
    from test_pose import _angle_deg

    saved = (model.pose_source, model.return_obj_coords)
    model.pose_source, model.return_obj_coords = "abc", True
    try:
        with torch.no_grad():
            outputs = model(list(frames))
    finally:
        model.roi_heads.requested_pose_source, model.return_obj_coords = None, saved[1]
    checked, angles, shifts = 0, [], []
    for frame, out in zip(frames, outputs):
        detections = {**out, "rotations": out["rotations_rt"], "translations": out["translations_rt"]}
        with torch.no_grad():
            R, t, fallback = abc_pose(frame, detections)
        assert torch.equal(fallback, out["pose_fallback"])
        angles.append(_angle_deg(R, out["rotations"]))
        shifts.append((t - out["translations"]).norm(dim=-1))
        checked += int((~fallback).sum())
    assert checked > 0
    angles, shifts = torch.cat(angles), torch.cat(shifts)
    # an untrained head's coordinates make ill-conditioned fits, where Horn's power iteration
    # and the SVD may part a little; the rest agree to rounding
    assert (angles < 0.01).float().mean() >= 0.75 and angles.max() < 1.0
    assert (shifts < 1e-4).float().mean() >= 0.75 and shifts.max() < 0.005
