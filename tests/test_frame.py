"""The input frame (encode_rgbd), its channel layout and the derived network channels."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from conftest import make_scene, random_intrinsics
from hypothesis import given, settings
from hypothesis import strategies as st
from torchvision import tv_tensors

from uni6d_tv.frame import FRAME_LAYOUT, ChannelConfig, encode_rgbd, frame_points, network_input
from uni6d_tv.geometry import backproject, depth_normals, pixel_grid
from uni6d_tv.tv_tensors import ObjectCoordinates, RGBDFrame

L = FRAME_LAYOUT
K_VGA = [[572.4, 0.0, 325.3], [0.0, 573.6, 242.0], [0.0, 0.0, 1.0]]


def _images(height=6, width=8, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randint(0, 256, (height, width, 3), generator=g, dtype=torch.uint8)
    depth = 0.5 + torch.rand(height, width, generator=g)
    return rgb, depth


# --- encode_rgbd ------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(height=st.integers(4, 40), width=st.integers(4, 50), seed=st.integers(0, 2**16), skew=st.floats(-3, 3))
def test_frame_channels_follow_their_formulas(height, width, seed, skew):
    g = torch.Generator().manual_seed(seed)
    K = random_intrinsics(height, width, g)
    K[0, 1] = skew
    rgb, depth = _images(height, width, seed)
    frame = encode_rgbd(rgb.numpy(), depth, K)
    assert isinstance(frame, RGBDFrame) and isinstance(frame, tv_tensors.Image)
    assert frame.shape == (8, height, width) and frame.dtype == torch.float32
    plain = frame.as_subclass(torch.Tensor)
    u, v = pixel_grid(height, width)
    assert torch.allclose(plain[L.rgb], rgb.permute(2, 0, 1).float() / 255)
    assert torch.equal(plain[L.depth], depth)
    assert torch.equal(plain[L.uv.start], u) and torch.equal(plain[L.uv.start + 1], v)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d = depth.double()
    y = (v - cy) * d / fy
    x = (u - cx - skew * (v - cy) / fy) * d / fx
    assert torch.allclose(plain[L.xy.start].double(), x, atol=1e-6)
    assert torch.allclose(plain[L.xy.start + 1].double(), y, atol=1e-6)
    assert torch.equal(frame_points(plain), torch.stack((plain[6], plain[7], plain[3])))


def test_encode_accepts_common_layouts():
    rgb, depth = _images()
    reference = encode_rgbd(rgb, depth, torch.tensor(K_VGA))
    for rgb_in, depth_in in [
        (rgb.permute(2, 0, 1), depth[None]),
        (rgb.numpy(), depth.numpy()),
        (rgb.permute(2, 0, 1).float() / 255, depth.double()),
    ]:
        assert torch.allclose(encode_rgbd(rgb_in, depth_in, K_VGA), reference)
    millimetres = (depth * 1000).round().to(torch.int32).numpy().astype(np.uint16)
    scaled = encode_rgbd(rgb, millimetres, K_VGA, depth_scale=0.001)
    assert torch.allclose(scaled[L.depth], depth, atol=6e-4)


@pytest.mark.parametrize(
    "change, error, message",
    [
        (dict(depth=lambda d: d * 1000), ValueError, "millimetres"),
        (dict(K=lambda K: K[:2]), ValueError, "3x3"),
        (dict(K=lambda K: torch.stack([K, K])), ValueError, "single 3x3"),
        (dict(K=lambda K: K * torch.tensor([[0.0, 1, 1], [1, 1, 1], [1, 1, 1]])), ValueError, "positive focal"),
        (dict(K=lambda K: K * torch.tensor([[1.0, 1, 1], [1, -1, 1], [1, 1, 1]])), ValueError, "positive focal"),
        (dict(rgb=lambda r: r[:, :-1]), ValueError, "same size"),
        (dict(depth=lambda d: d[:-1]), ValueError, "same size"),
        (dict(depth=lambda d: (d * 1000).to(torch.int32)), ValueError, "depth_scale"),
        (dict(depth=lambda d: -d), ValueError, "non-negative"),
        (dict(depth=lambda d: torch.zeros_like(d)), ValueError, "no valid pixel"),
        (dict(depth=lambda d: d[None, None]), ValueError, r"\[H, W\]"),
        (dict(rgb=lambda r: r[..., :2]), ValueError, "3 channels"),
        (dict(rgb=lambda r: r.float()), ValueError, r"\[0, 1\]"),
        (dict(rgb=lambda r: r.to(torch.int32)), ValueError, "uint8"),
        (dict(rgb=lambda r: object()), TypeError, "rgb must be a tensor or array"),
    ],
)
def test_bad_input_gets_a_clear_error(change, error, message):
    rgb, depth = _images()
    args = dict(rgb=rgb, depth=depth, K=torch.tensor(K_VGA))
    for key, fn in change.items():
        args[key] = fn(args[key])
    with pytest.raises(error, match=message):
        encode_rgbd(args["rgb"], args["depth"], args["K"])


@pytest.mark.parametrize("skew", [0.0, 2.5])
def test_encode_equals_the_backprojection_of_every_pixel_bit_for_bit(skew):
    """encode_rgbd backprojects one row of u and one column of v, broadcast: the very bits of the
    per-pixel backprojection on the full pixel grid."""
    rgb, depth = _images(30, 40, seed=3)
    depth[::7, ::5] = 0.0
    K = torch.tensor(K_VGA, dtype=torch.float64)
    K[0, 1] = skew
    frame = encode_rgbd(rgb, depth, K).as_subclass(torch.Tensor)
    u, v = pixel_grid(30, 40, dtype=torch.float64)
    u, v = u.contiguous(), v.contiguous()
    xyz = backproject(depth.to(torch.float64), u, v, K).to(torch.float32)
    expected = torch.cat((rgb.permute(2, 0, 1).float() / 255.0, depth[None], u[None].float(), v[None].float(), xyz[:2]))
    assert torch.equal(frame.view(torch.int32), expected.view(torch.int32))


@pytest.mark.parametrize("measured", [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0, 4.0]], ids=["odd", "even"])
def test_the_depth_unit_check_reads_the_lower_median_of_the_measured_pixels(measured):
    """Missing pixels (0) are left out of the median, which is the lower one of an even count, as
    torch.median gives: 2.0 here, whatever the number of holes."""
    rgb, _ = _images(4, 6)
    depth = torch.zeros(4, 6)
    depth.view(-1)[: len(measured)] = torch.tensor(measured)
    encode_rgbd(rgb, depth, K_VGA, max_depth=2.0)  # at the limit: accepted
    with pytest.raises(ValueError, match=r"depth median 2 is beyond max_depth=1.99"):
        encode_rgbd(rgb, depth, K_VGA, max_depth=1.99)
    with pytest.raises(ValueError, match=r"depth median 2 m is below min_depth=2.01"):
        encode_rgbd(rgb, depth, K_VGA, min_depth=2.01)


def test_non_finite_depth_is_missing_with_a_warning():
    rgb, depth = _images()
    depth[1, 2], depth[3, 4], depth[0, 0] = math.nan, math.inf, -math.inf
    with pytest.warns(UserWarning, match=r"3 NaN/inf pixels; they are treated as missing"):
        frame = encode_rgbd(rgb, depth, K_VGA)
    plain = frame.as_subclass(torch.Tensor)
    assert torch.isfinite(plain).all()
    for r, c in [(1, 2), (3, 4), (0, 0)]:
        assert plain[L.depth, r, c] == 0 and plain[L.xy.start, r, c] == 0 and plain[L.xy.start + 1, r, c] == 0
        assert plain[L.uv.start, r, c] == c and plain[L.uv.start + 1, r, c] == r


def test_tv_tensor_types_check_their_shapes():
    with pytest.raises(ValueError, match="encode_rgbd"):
        RGBDFrame(torch.zeros(3, 4, 5))
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, H, W\]"):
        ObjectCoordinates(torch.zeros(2, 4, 5))
    assert RGBDFrame(torch.zeros(2, 8, 4, 5)).shape == (2, 8, 4, 5)


# --- channel configs and the network input ---------------------------------------------------------

COMBINATIONS = [
    "+".join(["rgbd", *parts])
    for n in range(5)
    for parts in itertools.combinations(("uv", "xy", "pe", "nrm"), n)
]


@pytest.mark.parametrize("spec", COMBINATIONS)
def test_every_channel_combination_is_selectable(spec):
    config = ChannelConfig.parse(spec, pe_dim=8)
    assert config.spec == spec
    expected = 4 + 2 * ("+uv" in spec) + 2 * ("+xy" in spec) + 8 * ("+pe" in spec) + 3 * ("+nrm" in spec)
    assert config.num_channels == expected == len(config.names) == len(config.image_mean) == len(config.image_std)
    assert len(set(config.names)) == expected
    scene = make_scene(24, 32, seed=1, num_objects=1)
    out = network_input(scene.frame.as_subclass(torch.Tensor), config)
    assert out.shape == (expected, 24, 32)
    assert torch.isfinite(out).all()
    assert ChannelConfig.from_dict(config.to_dict()) == config
    assert config.describe().startswith(f"{expected} channels ({spec})")


def test_parse_all_and_bad_specs():
    assert ChannelConfig.parse("all") == ChannelConfig()
    for bad in ("uv", "rgbd+foo", "", "rgbd+uv+rgbd"):
        with pytest.raises(ValueError, match="channel spec"):
            ChannelConfig.parse(bad)
    for pe_dim in (-4, 6):
        with pytest.raises(ValueError, match="multiple of 4"):
            ChannelConfig(pe_dim=pe_dim)


def test_from_frames_takes_the_measured_depth_statistics():
    frames = [make_scene(48, 64, seed=seed, hole_fraction=0.1).frame for seed in (0, 1)]
    config = ChannelConfig.from_frames(frames, "rgbd+uv")
    plain = torch.stack([f.as_subclass(torch.Tensor) for f in frames]).double()
    valid = plain[:, FRAME_LAYOUT.depth] > 0  # the holes (depth 0) do not count
    depth = plain[:, FRAME_LAYOUT.depth][valid]
    xy = plain[:, FRAME_LAYOUT.xy].permute(1, 0, 2, 3)[:, valid]
    assert config.spec == "rgbd+uv" and config.reference_size == (64, 48)
    assert config.depth_mean == pytest.approx(depth.mean().item(), abs=5e-4)
    assert config.depth_std == pytest.approx(depth.std().item(), abs=5e-4)
    assert config.xy_std == pytest.approx(xy.pow(2).mean().sqrt().item(), abs=5e-4)
    assert ChannelConfig.from_frames(frames, xy_std=0.5).xy_std == 0.5  # keywords override
    sizes = ChannelConfig.from_frames([frames[0], make_scene(32, 40).frame])
    assert sizes.reference_size == ChannelConfig().reference_size  # no common size: the default
    empty = frames[0].clone()
    empty[FRAME_LAYOUT.depth] = 0
    with pytest.raises(ValueError, match="measured"):
        ChannelConfig.from_frames([empty])
    with pytest.raises(ValueError, match="channels"):
        ChannelConfig.from_frames([frames[0][:4]])


@pytest.mark.parametrize("pe_dim", [4, 8, 16])
def test_each_encoding_matches_its_formula(pe_dim):
    scene = make_scene(20, 28, seed=2, num_objects=1)
    frame = scene.frame.as_subclass(torch.Tensor)
    config = ChannelConfig(pe_dim=pe_dim)
    out = network_input(frame, config)
    channel = {name: out[i] for i, name in enumerate(config.names)}
    u, v = frame[L.uv.start], frame[L.uv.start + 1]
    assert torch.equal(channel["u"], u) and torch.equal(channel["v"], v)
    assert torch.equal(channel["x"], frame[L.xy.start]) and torch.equal(channel["y"], frame[L.xy.start + 1])
    assert torch.equal(channel["depth"], frame[L.depth])
    for i in range(pe_dim // 4):
        scale = 10000 ** (4 * i / pe_dim)
        for coord_name, coord in (("u", u), ("v", v)):
            assert torch.allclose(channel[f"pe_{coord_name}_sin{i}"], torch.sin(coord / scale), atol=1e-5)
            assert torch.allclose(channel[f"pe_{coord_name}_cos{i}"], torch.cos(coord / scale), atol=1e-5)
    # channel 2i is sin and 2i+1 cos, the u half first
    first_pe = config.names.index("pe_u_sin0")
    assert torch.allclose(out[first_pe + 1], torch.cos(u), atol=1e-6)
    assert torch.allclose(out[first_pe + pe_dim // 2], torch.sin(v), atol=1e-6)
    normals = torch.stack([channel["normal_x"], channel["normal_y"], channel["normal_z"]])
    assert torch.equal(normals, depth_normals(frame_points(frame)))


def test_network_input_is_batched_and_stays_on_the_input_device():
    frames = torch.stack([make_scene(20, 24, seed=s, num_objects=1).frame.as_subclass(torch.Tensor) for s in range(3)])
    config = ChannelConfig()
    batched = network_input(frames, config)
    assert batched.shape == (3, config.num_channels, 20, 24)
    for i in range(3):
        assert torch.allclose(batched[i], network_input(frames[i], config))
    for dtype in (torch.float32, torch.float64):
        out = network_input(frames.to(dtype), config)
        assert out.dtype == dtype and out.device == frames.device
    with pytest.raises(ValueError, match="encode_rgbd"):
        network_input(frames[:, :4], config)


@pytest.mark.parametrize("spec", ["all", "rgbd", "rgbd+pe+nrm"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_network_input_normalized_is_the_normalised_input_bit_for_bit(spec, dtype):
    """Each group normalised before the concatenation: the bits of normalising the whole input after it."""
    frames = torch.stack([make_scene(20, 24, seed=s, num_objects=1).frame.as_subclass(torch.Tensor) for s in range(2)])
    frames = frames.to(dtype)
    config = ChannelConfig.parse(spec, pe_dim=8, depth_mean=0.9, depth_std=0.3)
    mean = torch.tensor(config.image_mean, dtype=dtype)[:, None, None]
    std = torch.tensor(config.image_std, dtype=dtype)[:, None, None]
    expected = (network_input(frames, config) - mean) / std
    assert torch.equal(network_input(frames, config, normalized=True), expected)
    assert not torch.equal(network_input(frames, config), expected)


def test_image_mean_and_std_follow_the_config():
    config = ChannelConfig(reference_size=(640, 480), depth_mean=1.2, depth_std=0.4, xy_std=0.25, pe_dim=4)
    mean, std = dict(zip(config.names, config.image_mean)), dict(zip(config.names, config.image_std))
    assert mean["depth"] == 1.2 and std["depth"] == 0.4
    assert mean["u"] == pytest.approx(319.5) and std["u"] == pytest.approx(640 / math.sqrt(12))
    assert mean["v"] == pytest.approx(239.5) and std["v"] == pytest.approx(480 / math.sqrt(12))
    assert std["x"] == std["y"] == 0.25 and mean["x"] == mean["y"] == 0
    assert all(mean[n] == 0 and std[n] == 1 for n in config.names if n.startswith(("pe_", "normal_")))
