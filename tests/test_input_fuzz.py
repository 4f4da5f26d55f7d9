"""Randomised bad input (hypothesis) for encode_rgbd, ChannelConfig and the model's training forward.

Every example must end in a ``ValueError`` / ``TypeError`` with a message, or in a result that
is valid: a finite float32 frame, a config with finite normalisation, finite losses. Never
another exception, a crash or a NaN. 300 examples in all, on tiny images.
"""

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import event, given, settings, strategies as st

from conftest import FEW_PROPOSALS, make_scene
from uni6d_tv.frame import ChannelConfig, encode_rgbd
from uni6d_tv.models import uni6d_resnet18_fpn

NUM_CLASSES = 21  # make_scene draws labels 1..20
SPECIAL = [math.nan, math.inf, -math.inf, 1e30, -1e30, 1e-30, 0.0, -1.0, 1e6, 0.5]

special_floats = st.sampled_from(SPECIAL) | st.floats(allow_nan=True, allow_infinity=True)
junk = st.sampled_from(["0.5", "", None, [1, 2], b"x", True, object()])


def assert_clear_error(error: Exception) -> None:
    assert isinstance(error, (ValueError, TypeError)), f"{type(error).__name__}: {error}"
    assert str(error).strip(), f"{type(error).__name__} without a message"


# --- encode_rgbd -------------------------------------------------------------------------------


@st.composite
def rgbd_inputs(draw):
    height, width = draw(st.integers(1, 10)), draw(st.integers(1, 10))
    if draw(st.booleans()):
        rgb = np.asarray(draw(st.lists(st.integers(0, 255), min_size=3 * height * width, max_size=3 * height * width)))
        rgb = rgb.astype(np.uint8).reshape(height, width, 3)
    else:
        rgb = np.full((3, height, width), draw(st.floats(0, 1)), dtype=np.float32)
        if draw(st.booleans()):
            with np.errstate(over="ignore"):  # 1e300 becomes inf in float32: still a bad input
                rgb[draw(st.integers(0, 2)), 0, 0] = draw(special_floats)
    depth = np.full((height, width), draw(st.sampled_from([0.8, 800.0, 8e5])), dtype=np.float64)
    if draw(st.booleans()):
        depth[draw(st.integers(0, height - 1)), draw(st.integers(0, width - 1))] = draw(special_floats)
    if draw(st.booleans()):
        with np.errstate(invalid="ignore", over="ignore"):  # NaN and huge values wrap: still a depth image
            depth = depth.astype(np.uint16)
    K = np.array([[width, 0.0, (width - 1) / 2], [0.0, width, (height - 1) / 2], [0.0, 0.0, 1.0]])
    for _ in range(draw(st.integers(0, 2))):
        K[draw(st.integers(0, 2)), draw(st.integers(0, 2))] = draw(special_floats)
    kwargs = {}
    for name in ("depth_scale", "min_depth", "max_depth"):
        if draw(st.booleans()):
            kwargs[name] = draw(special_floats | junk | st.sampled_from([1e-3, 1e-6, 1e-4]))
    return rgb, depth, K, kwargs


@settings(max_examples=100, deadline=None)
@given(rgbd_inputs())
def test_encode_rgbd_fuzz(inputs):
    rgb, depth, K, kwargs = inputs
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # NaN depth is missing depth, with a warning
        try:
            frame = encode_rgbd(rgb, depth, K, **kwargs)
        except Exception as error:  # noqa: BLE001 - the assertion tells which
            assert_clear_error(error)
            return
    plain = frame.as_subclass(torch.Tensor)
    assert plain.dtype == torch.float32 and plain.shape == (8, *depth.shape)
    assert torch.isfinite(plain).all(), "encode_rgbd returned a frame with NaN or inf"


# --- ChannelConfig -----------------------------------------------------------------------------

field_values = {
    "uv": st.booleans() | junk,
    "xy": st.booleans() | junk,
    "normals": st.booleans() | junk,
    "pe_dim": st.integers(-8, 10**6) | special_floats | junk,
    "reference_size": st.tuples(st.integers(-5, 10**7), st.integers(-5, 10**7))
    | st.tuples(special_floats, special_floats)
    | junk,
    "depth_mean": special_floats | junk,
    "depth_std": special_floats | junk,
    "xy_std": special_floats | junk,
}


@settings(max_examples=80, deadline=None)
@given(st.fixed_dictionaries({}, optional=field_values))
def test_channel_config_fuzz(kwargs):
    try:
        config = ChannelConfig(**kwargs)
    except Exception as error:  # noqa: BLE001
        assert_clear_error(error)
        return
    assert config.num_channels == len(config.image_mean) == len(config.image_std)
    assert all(math.isfinite(m) for m in config.image_mean)
    assert all(math.isfinite(s) and s > 0 for s in config.image_std)
    assert ChannelConfig.from_dict(config.to_dict()) == config


@settings(max_examples=20, deadline=None)
@given(st.text(max_size=20) | junk | st.sampled_from(["rgbd+uv", "all", "rgbd+pe+nrm"]))
def test_channel_spec_fuzz(spec):
    try:
        config = ChannelConfig.parse(spec)
    except Exception as error:  # noqa: BLE001
        assert_clear_error(error)
        return
    assert config.spec.startswith("rgbd")


# --- the model's training forward --------------------------------------------------------------

_FIELDS = ["boxes", "labels", "masks", "rotations", "translations", "obj_coords"]
_OPERATIONS = ["set", "scale", "drop_row", "add_row", "dtype", "delete", "transpose", "not_a_tensor", "jitter", "jitter"]
_DTYPES = [torch.float64, torch.float16, torch.int32, torch.int64, torch.bool, torch.uint8]


@pytest.fixture(scope="module")
def model_and_sample():
    torch.manual_seed(0)
    model = uni6d_resnet18_fpn(
        num_classes=NUM_CLASSES,
        weights_backbone=None,
        object_points={c: 0.03 * torch.randn(20, 3) for c in range(1, NUM_CLASSES)},
        num_model_points=16,
        representation_size=32,
        mask_head_layers=(8,),
        min_size=48,
        max_size=64,
        **FEW_PROPOSALS,
    ).train()
    scene = make_scene(48, 64, seed=5, num_objects=2)
    return model, scene.frame, scene.target


def _corrupt(value, operation, number, pick):
    if not isinstance(value, torch.Tensor):
        return value  # an earlier corruption already replaced it
    plain = value.as_subclass(torch.Tensor)
    finite_whole = math.isfinite(number) and float(number).is_integer() and abs(number) < 2**31
    if operation == "set":
        # integer fields take whole numbers as int64 and any other value as float (a wrong dtype)
        dtype = plain.dtype if plain.is_floating_point() else torch.int64 if finite_whole else torch.float32
        out = plain.to(dtype).contiguous().clone()
        if out.numel():
            out.view(-1)[pick % out.numel()] = torch.tensor(number, dtype=torch.float64).to(dtype)  # may overflow to inf
        return out
    if operation == "scale":
        return plain * number if plain.is_floating_point() or not finite_whole else plain.long() * int(number)
    if operation == "jitter":  # a small shift (0.02 at most), which mostly keeps the field valid
        return plain + 0.01 * number if plain.is_floating_point() and math.isfinite(number) else plain
    if operation == "drop_row":
        return plain[1:]
    if operation == "add_row":
        return torch.cat([plain, plain[:1]])
    if operation == "dtype":
        return plain.to(_DTYPES[pick % len(_DTYPES)])
    if operation == "transpose":
        return plain.transpose(0, -1)
    return plain.tolist()


corruption = st.tuples(
    st.sampled_from(_OPERATIONS),
    st.sampled_from(_FIELDS + ["frame"]),
    special_floats | st.floats(-2, 2),  # small values often keep the sample valid
    st.integers(0, 10**6),
)
batch_change = st.sampled_from(["none", "none", "none", "two_targets", "no_targets", "targets_none", "two_images"])


@settings(max_examples=100, deadline=None)
@given(st.lists(corruption, max_size=3), batch_change)
def test_training_forward_fuzz(model_and_sample, corruptions, batch):
    model, frame, target = model_and_sample
    frames, targets = [frame.as_subclass(torch.Tensor)], [dict(target)]
    for operation, field, number, pick in corruptions:
        if field == "frame":
            frames[0] = _corrupt(frames[0], "set" if operation == "delete" else operation, number, pick)
        elif field == "labels" and operation == "set":
            labels = targets[0]["labels"]
            if isinstance(labels, torch.Tensor) and labels.numel():
                labels = labels.clone()
                labels.view(-1)[pick % labels.numel()] = pick % 30 - 5  # classes are 1..20
                targets[0]["labels"] = labels
        elif operation == "delete":
            targets[0].pop(field, None)
        elif field in targets[0]:
            targets[0][field] = _corrupt(targets[0][field], operation, number, pick)
    if batch == "two_targets":
        targets = targets * 2
    elif batch == "no_targets":
        targets = []
    elif batch == "targets_none":
        targets = None
    elif batch == "two_images":
        frames = frames * 2
    try:
        losses = model(frames, targets)
    except Exception as error:  # noqa: BLE001
        assert_clear_error(error)
        event(f"refused: {type(error).__name__}")
        return
    event("trained")
    bad = {k: float(v) for k, v in losses.items() if not torch.isfinite(v)}
    assert not bad, f"non-finite losses {bad} for {corruptions}, {batch}"
