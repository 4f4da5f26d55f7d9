"""conv1's cached response to the position channels: equal to the plain convolution, and only where exact."""

import copy
import io
import pickle
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import uni6d_tv.frame as frame_module
from conftest import FEW_PROPOSALS, make_scene
from uni6d_tv.frame import FRAME_LAYOUT, ChannelConfig, network_input
from uni6d_tv.geometry import sinusoidal_position_encoding
from uni6d_tv.models import PositionCachedConv2d, uni6d_resnet18_fpn
from uni6d_tv.models.position_conv import _equal, position_channel_indices

CHANNELS = ChannelConfig(pe_dim=8)


def _frame(seed=0, height=48, width=64):
    return make_scene(height=height, width=width, seed=seed).frame


def _network_input(*frames):
    """The normalised network input of frames, batched, as conv1 sees it."""
    mean = torch.tensor(CHANNELS.image_mean)[:, None, None]
    std = torch.tensor(CHANNELS.image_std)[:, None, None]
    return torch.stack([(network_input(f.as_subclass(torch.Tensor), CHANNELS) - mean) / std for f in frames])


def _conv(**kwargs):
    torch.manual_seed(0)
    conv = PositionCachedConv2d(
        CHANNELS.num_channels, 16, 7, 2, 3, bias=False, position_channels=position_channel_indices(CHANNELS), **kwargs
    )
    return conv.eval()


def _plain(conv, x):
    return F.conv2d(x, conv.weight, conv.bias, conv.stride, conv.padding)


class _CountingInputs:
    """Records the input channel count of every convolution the module runs."""

    def __init__(self, conv):
        self.seen = []
        original = conv._conv_forward

        def counting(x, weight, bias):
            self.seen.append(x.shape[1])
            return original(x, weight, bias)

        conv._conv_forward = counting


def test_position_channels_are_uv_and_pe():
    names = CHANNELS.names
    assert [names[i] for i in position_channel_indices(CHANNELS)] == ["u", "v"] + [n for n in names if n.startswith("pe_")]
    assert position_channel_indices(ChannelConfig.parse("rgbd+xy+nrm")) == ()


@pytest.mark.parametrize("bias", [False, True])
def test_cached_path_equals_the_plain_convolution(bias):
    conv = PositionCachedConv2d(
        CHANNELS.num_channels, 16, 7, 2, 3, bias=bias, position_channels=position_channel_indices(CHANNELS)
    ).eval()
    counter = _CountingInputs(conv)
    first, second = _network_input(_frame(0)), _network_input(_frame(1))  # other images, the same pixel grid
    with torch.no_grad():
        outputs = [conv(x) for x in (first, second, first)]
    num_position = len(conv.position_channels)
    num_image = CHANNELS.num_channels - num_position
    # the position response once (on the first frame), then only the image channels
    assert counter.seen == [num_position, num_image, num_image, num_image]
    for x, out in zip((first, second, first), outputs):
        torch.testing.assert_close(out, _plain(conv, x), rtol=1e-5, atol=1e-5)


def test_the_image_channels_reach_the_convolution_as_indexing_gives_them():
    """The image channels are copied as slices, not gathered by a list index: the same values."""
    conv = _conv()
    seen = []
    original = conv._conv_forward
    conv._conv_forward = lambda x, weight, bias: (seen.append(x), original(x, weight, bias))[1]
    x = _network_input(_frame(0))
    with torch.no_grad():
        conv(x)
    assert torch.equal(seen[-1], x[:, conv.image_channels])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
def test_the_cache_compare_is_torch_equal(dtype):
    """NumPy's compare (float dtypes on the CPU) decides as torch.equal does, NaN and signed zeros included."""
    a = torch.randn(3, 5, 7).to(dtype)
    moved, nan, zero, minus_zero = a.clone(), a.clone(), a.clone(), a.clone()
    moved[1, 2, 3] += 1
    nan[0, 0, 0] = float("nan")
    zero[2, 4, 6], minus_zero[2, 4, 6] = 0.0, -0.0
    pairs = [(a, a.clone()), (a, moved), (nan, nan.clone()), (zero, minus_zero), (a[:, 1:], a.clone()[:, 1:])]
    for first, second in pairs:
        assert _equal(first, second) == torch.equal(first, second)
    assert [_equal(*pair) for pair in pairs] == [True, False, False, True, True]


def test_a_batch_of_frames_of_one_size_shares_the_response():
    conv = _conv()
    counter = _CountingInputs(conv)
    batch = _network_input(_frame(0), _frame(1), _frame(2))
    with torch.inference_mode():
        conv(batch)
        out = conv(batch)
    num_position = len(conv.position_channels)
    assert counter.seen == [num_position] + [CHANNELS.num_channels - num_position] * 2
    torch.testing.assert_close(out, _plain(conv, batch), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("change", ["flip", "crop_shift", "one_image_flipped"])
def test_flipped_or_cropped_frames_miss_the_cache(change):
    conv = _conv()
    frame = _frame(0)
    with torch.no_grad():
        conv(_network_input(frame))
        conv(_network_input(frame))  # the response is cached now
    counter = _CountingInputs(conv)
    if change == "flip":
        other = _network_input(frame.flip(-1))
    elif change == "crop_shift":
        # a crop of a larger frame, of the same size: u, v start at (8, 8), not (0, 0)
        other = _network_input(_frame(0, height=56, width=72)[:, 8:, 8:])
    else:
        other = _network_input(frame, frame.flip(-1))
    with torch.no_grad():
        out = conv(other)
    num_position = len(conv.position_channels)
    # a new response for the changed image (in a batch, the unchanged one's is the cached one)
    assert counter.seen == [num_position, CHANNELS.num_channels - num_position]
    torch.testing.assert_close(out, _plain(conv, other), rtol=1e-5, atol=1e-5)


def _padded_batch(*inputs):
    """Network inputs ``[C, H, W]`` of different sizes zero-padded to one, as the model's transform batches them."""
    height, width = max(x.shape[-2] for x in inputs), max(x.shape[-1] for x in inputs)
    batch = inputs[0].new_zeros(len(inputs), inputs[0].shape[0], height, width)
    for padded, x in zip(batch, inputs):
        padded[:, : x.shape[-2], : x.shape[-1]].copy_(x)
    return batch


def test_a_padded_batch_of_frames_of_different_sizes_is_served_per_image():
    conv = _conv()
    counter = _CountingInputs(conv)
    batch = _padded_batch(_network_input(_frame(0, 48, 64))[0], _network_input(_frame(1, 40, 56))[0])
    with torch.inference_mode():
        first = conv(batch)
        second = conv(batch)
    num_position = len(conv.position_channels)
    # one response per image on the first call, none on the second
    assert counter.seen == [num_position, num_position, CHANNELS.num_channels - num_position, CHANNELS.num_channels - num_position]
    assert len(conv._cache) == 2
    for out in (first, second):
        torch.testing.assert_close(out, _plain(conv, batch), rtol=1e-5, atol=1e-5)


def test_the_output_does_not_depend_on_the_cache():
    """Bit for bit: a cold and a warm cache give the same output (concurrent calls agree with sequential ones)."""
    frames = [_network_input(_frame(0)), _network_input(_frame(1)), _network_input(_frame(0).flip(-1))]
    with torch.no_grad():
        cold = [_conv()(x) for x in frames]
        warm = _conv()
        warm_outputs = [warm(x) for x in frames + frames]
    for out, expected in zip(warm_outputs, cold + cold):
        torch.testing.assert_close(out, expected, rtol=0, atol=0)


@pytest.mark.parametrize("how", ["no_grad_copy", "data", "load_state_dict", "optimizer_step"])
def test_changed_weights_invalidate_the_cache(how):
    conv = _conv()
    x = _network_input(_frame(0))
    with torch.no_grad():
        conv(x)
        before = conv(x)
    new_weight = 0.05 * torch.randn_like(conv.weight)  # kaiming's scale for 27 x 7 x 7 inputs
    if how == "no_grad_copy":
        with torch.no_grad():
            conv.weight.copy_(new_weight)
    elif how == "data":
        conv.weight.data.copy_(new_weight)  # .data bypasses the version counter
    elif how == "load_state_dict":
        conv.load_state_dict({"weight": new_weight})
    else:
        conv.train()
        conv(x).sum().backward()
        torch.optim.SGD(conv.parameters(), lr=1e-3).step()
        conv.eval()
    with torch.no_grad():
        out = conv(x)
    assert (out - before).abs().max() > 1e-2  # the weights did change
    torch.testing.assert_close(out, _plain(conv, x), rtol=1e-5, atol=1e-5)


def test_training_and_autograd_use_the_plain_convolution():
    conv = _conv()
    counter = _CountingInputs(conv)
    x = _network_input(_frame(0))
    conv(x)  # eval, but autograd records
    conv.train()
    with torch.no_grad():
        conv(x)
        conv(x)
    assert counter.seen == [CHANNELS.num_channels] * 3 and not conv._cache


def test_autocast_bf16_keeps_its_own_entry():
    conv = _conv()
    x = _network_input(_frame(0))
    with torch.no_grad():
        conv(x), conv(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            conv(x)
            out = conv(x)
    assert out.dtype == torch.bfloat16 and len(conv._cache) == 2
    torch.testing.assert_close(out.float(), _plain(conv, x), rtol=0.05, atol=0.05)


def test_cache_is_bounded():
    conv = _conv(max_entries=2)
    with torch.no_grad():
        for size in ((32, 48), (40, 48), (48, 64)):
            conv(_network_input(_frame(0, *size)))
    assert [entry.key[0][1:] for entry in conv._cache] == [(40, 48), (48, 64)]


def test_copies_and_threads():
    conv = _conv()
    x = _network_input(_frame(0))
    with torch.no_grad():
        conv(x)
        conv(x)
        for clone in (copy.deepcopy(conv), pickle.loads(pickle.dumps(conv))):
            assert not clone._cache
            torch.testing.assert_close(clone(x), _plain(conv, x), rtol=1e-5, atol=1e-5)
    frames = [_network_input(_frame(0, *size)) for size in ((48, 64), (32, 48)) * 4]

    def run(inp):
        with torch.no_grad():
            return conv(inp)

    with ThreadPoolExecutor(4) as pool:
        for inp, out in zip(frames, pool.map(run, frames)):
            torch.testing.assert_close(out, _plain(conv, inp), rtol=1e-5, atol=1e-5)


def test_invalid_position_channels():
    with pytest.raises(ValueError, match="position_channels"):
        PositionCachedConv2d(4, 8, 3, position_channels=[4])
    with pytest.raises(ValueError, match="position_channels"):
        PositionCachedConv2d(4, 8, 3, position_channels=[0, 1, 2, 3])


def _model():
    torch.manual_seed(0)
    return uni6d_resnet18_fpn(
        weights_backbone=None, num_classes=3, channels=CHANNELS, min_size=48, max_size=64, **FEW_PROPOSALS
    ).eval()


def test_model_predictions_equal_those_of_the_plain_convolution():
    model = _model()
    conv = model.backbone.body.conv1
    assert isinstance(conv, PositionCachedConv2d)
    frames = [_frame(0), _frame(1)]
    with torch.no_grad():
        cached = [model([f])[0] for f in frames + frames]
        plain = nn.Conv2d(conv.in_channels, conv.out_channels, 7, 2, 3, bias=False)
        plain.weight = conv.weight
        model.backbone.body.conv1 = plain
        reference = [model([f])[0] for f in frames + frames]
    assert conv._cache and conv._cache[0].response is not None
    for got, expected in zip(cached, reference):
        assert got.keys() == expected.keys()
        for key in got:
            torch.testing.assert_close(got[key], expected[key], rtol=1e-4, atol=1e-4)


def test_model_serves_a_batch_of_frames_of_different_sizes_from_the_cache():
    model = _model()
    conv = model.backbone.body.conv1
    frames = [_frame(0, 48, 64), _frame(1, 48, 56)]  # resized to different sizes, padded to one
    with torch.no_grad():
        model(frames)
        counter = _CountingInputs(conv)
        cached = model(frames)
        plain = nn.Conv2d(conv.in_channels, conv.out_channels, 7, 2, 3, bias=False)
        plain.weight = conv.weight
        model.backbone.body.conv1 = plain
        reference = model(frames)
    assert counter.seen == [CHANNELS.num_channels - len(conv.position_channels)]  # the image channels only
    for got, expected in zip(cached, reference):
        for key in got:
            torch.testing.assert_close(got[key], expected[key], rtol=1e-4, atol=1e-4)


def test_state_dict_is_that_of_the_plain_convolution():
    model = _model()
    # a checkpoint of a model whose conv1 was a plain nn.Conv2d, as before the cache
    old = _model()
    conv = old.backbone.body.conv1
    plain = nn.Conv2d(conv.in_channels, conv.out_channels, 7, 2, 3, bias=False)
    with torch.no_grad():
        plain.weight.copy_(torch.randn_like(plain.weight))
    old.backbone.body.conv1 = plain
    buffer = io.BytesIO()
    torch.save(old.state_dict(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    assert list(state) == list(model.state_dict())
    model.load_state_dict(state)
    torch.testing.assert_close(model.backbone.body.conv1.weight, plain.weight, rtol=0, atol=0)
    frame = _frame(0)
    with torch.no_grad():
        for _ in range(2):
            out = model([frame])[0]
        expected = old([frame])[0]
    torch.testing.assert_close(out["boxes"], expected["boxes"], rtol=1e-4, atol=1e-4)


def _straightforward_pe(frames):
    """The PE channels computed on every pixel, as without the broadcast fast path."""
    u, v = frames[..., FRAME_LAYOUT.uv, :, :].unbind(-3)
    return sinusoidal_position_encoding(u, v, CHANNELS.pe_dim)


def _pe_channels(frames):
    names = CHANNELS.names
    first = names.index("pe_u_sin0")
    return network_input(frames, CHANNELS)[..., first : first + CHANNELS.pe_dim, :, :]


@pytest.mark.parametrize("change", ["none", "flip", "crop", "batch", "transposed", "one_pixel_moved"])
def test_network_input_pe_equals_the_per_pixel_encoding(change, monkeypatch):
    """The PE of a frame whose u is constant down each column and v along each row is encoded on one
    row and column and broadcast; any other frame per pixel; both equal the per-pixel encoding."""
    frame = _frame(0, height=40, width=56).as_subclass(torch.Tensor)
    if change == "flip":
        frame = frame.flip(-1)
    elif change == "crop":
        frame = frame[:, 5:, 7:]
    elif change == "batch":
        frame = torch.stack([frame, frame.flip(-2)])
    elif change == "transposed":  # u now varies down the columns: no broadcast applies
        frame = frame.transpose(-1, -2).contiguous()
    elif change == "one_pixel_moved":
        frame = frame.clone()
        frame[FRAME_LAYOUT.uv.start, 3, 4] += 0.5
    encoded_shapes = []
    original = frame_module.sinusoidal_position_encoding

    def recording(u, v, dim):
        encoded_shapes.append(tuple(u.shape[-2:]))
        return original(u, v, dim)

    monkeypatch.setattr(frame_module, "sinusoidal_position_encoding", recording)
    pe = _pe_channels(frame)
    torch.testing.assert_close(pe, _straightforward_pe(frame), rtol=1e-5, atol=1e-5)
    height, width = frame.shape[-2:]
    if change in ("transposed", "one_pixel_moved"):
        assert encoded_shapes == [(height, width)]
    else:
        assert encoded_shapes == [(1, width), (height, 1)]


@pytest.mark.filterwarnings("ignore::FutureWarning", "ignore::torch.jit.TracerWarning")
def test_network_input_pe_while_tracing_is_per_pixel():
    """A trace records the per-pixel encoding, so the graph is right for any frame, also a warped one."""
    frame = _frame(0).as_subclass(torch.Tensor)
    traced = torch.jit.trace(_pe_channels, (frame,), check_trace=False)
    sheared = frame.clone()
    sheared[FRAME_LAYOUT.uv.start] += 0.5 * torch.arange(frame.shape[1])[:, None]  # u now changes down a column
    torch.testing.assert_close(traced(sheared), _straightforward_pe(sheared), rtol=1e-5, atol=1e-5)
