"""The first convolution with its response to the position-only input channels cached at inference.

The UV and PE network channels are a function of the pixel's place alone as long as the frame
is not cropped, flipped or rescaled before the model, which is the case at inference: every
frame of one size then carries the same values there. A convolution is linear in its input,
``conv(x) = conv_image(x_image) + conv_position(x_position)``, so the second term can be
computed once and added. An exact comparison of each image's position channels with a cached
input (a memory compare, far cheaper than the convolution) decides whether a cached term
applies; otherwise that image's term is computed and cached. Images of a batch are looked up
one by one, so a batch of frames of different sizes, zero-padded to one size (and so carrying
different position channels), is served as well as one frame.
"""

import threading
from typing import Any, Dict, List, NamedTuple, Sequence, Tuple

import numpy as np
import torch
from torch import nn, Tensor

from ..frame import ChannelConfig

__all__ = ["position_channel_indices", "PositionCachedConv2d"]


def position_channel_indices(channels: ChannelConfig) -> Tuple[int, ...]:
    """The network channels that depend only on the pixel's original position: UV and PE.

    Args:
        channels (ChannelConfig): the network input.

    Returns:
        tuple[int, ...]: their indices in ``channels.names``, ascending.
    """
    return tuple(i for i, name in enumerate(channels.names) if name in ("u", "v") or name.startswith("pe_"))


def _runs(indices: Sequence[int]) -> Tuple[slice, ...]:
    """Ascending indices as the fewest slices, so each image's channels are compared as contiguous blocks."""
    runs, start = [], None
    for k, index in enumerate(indices):
        if start is None:
            start = index
        if k + 1 == len(indices) or indices[k + 1] != index + 1:
            runs.append(slice(start, index + 1))
            start = None
    return tuple(runs)


# the dtypes that NumPy holds as they are, so that its compare sees the same values
_NUMPY_DTYPES = (torch.float32, torch.float64, torch.float16)


def _equal(a: Tensor, b: Tensor) -> bool:
    """``torch.equal`` of two tensors of one shape and dtype. On the CPU it runs as NumPy's
    vectorised compare, which is several times faster than ``torch.equal``'s element loop over
    the position channels of every frame (NaN differs from NaN in both)."""
    if a.device.type == "cpu" and b.device.type == "cpu" and a.dtype == b.dtype and a.dtype in _NUMPY_DTYPES:
        return bool(np.array_equal(a.detach().numpy(), b.detach().numpy()))
    return torch.equal(a, b)


class _Entry(NamedTuple):
    """One image's cached position channels ``[P, H, W]`` with the key of the inputs it fits (shape,
    dtype, device, autocast), the position filters they were convolved with ``[O, P, k, k]``,
    and their response ``[1, O, H', W']``."""

    key: Tuple
    position_input: Tensor
    position_weight: Tensor
    response: Tensor


class PositionCachedConv2d(nn.Conv2d):
    """``nn.Conv2d`` that, at inference, adds a cached response to its position-only input channels.

    In training, with autograd recording, or while tracing, scripting or compiling, it is
    exactly ``nn.Conv2d``. Otherwise, for an input ``[B, C, H, W]``, it convolves the other
    channels of the batch and adds to each image the response to its position channels, taken
    from the cache when an earlier image of an input of the same shape, dtype, device and
    autocast state carried exactly (``torch.equal``) the same position channels and met exactly
    the same position filters; else computed on that image alone and cached. The output is
    therefore the same whatever the cache holds (equal to the plain convolution within float
    rounding). Comparing the filters (each entry keeps a copy of ``weight[:, position_channels]``)
    invalidates the cache on any change of the weights, including in-place changes through
    ``.data``, which do not bump the weight's version counter.

    The parameters and the state dict are ``nn.Conv2d``'s. The cache holds the responses of at
    most ``max_entries`` distinct images (least recently used dropped) and is guarded by a lock,
    so one eval model serves several threads.

    Args:
        in_channels, out_channels, kernel_size, stride, padding, dilation, bias: as
            ``nn.Conv2d`` (``groups`` 1 and ``padding_mode`` ``"zeros"``: the split is exact
            only for a convolution that is linear in each input channel separately).
        position_channels (sequence of int): the input channels that depend only on the pixel's
            position (see :func:`position_channel_indices`).
        max_entries (int): distinct images' responses kept (frames of one size share one).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: Any,
        stride: Any = 1,
        padding: Any = 0,
        dilation: Any = 1,
        bias: bool = True,
        *,
        position_channels: Sequence[int],
        max_entries: int = 2,
    ):
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, dilation, bias=bias)
        position = sorted(set(int(c) for c in position_channels))
        if not position or position[0] < 0 or position[-1] >= in_channels or len(position) == in_channels:
            raise ValueError(
                f"position_channels must be some, not all, of the {in_channels} input channels, got {list(position_channels)}"
            )
        if max_entries < 1:
            raise ValueError(f"max_entries must be >= 1, got {max_entries}")
        self.position_channels = position
        self.image_channels = [c for c in range(in_channels) if c not in set(position)]
        self.max_entries = max_entries
        self._position_runs = _runs(self.position_channels)
        self._image_runs = _runs(self.image_channels)
        self._init_cache()

    def _init_cache(self) -> None:
        self._cache: List[_Entry] = []  # least recently used first
        self._lock = threading.Lock()

    def clear_cache(self) -> None:
        """Drop every cached response."""
        with self._lock:
            self._cache.clear()

    # a lock cannot be pickled or deep-copied: copies start with an empty cache
    def __getstate__(self) -> Dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in ("_cache", "_lock")}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        super().__setstate__(state)
        self._init_cache()

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, position_channels={list(self.position_channels)}"

    def _cache_applies(self, x: Tensor) -> bool:
        return (
            not self.training
            and not torch.is_grad_enabled()
            and x.ndim == 4
            and not torch.jit.is_scripting()
            and not torch.jit.is_tracing()
            and not torch.compiler.is_compiling()
        )

    def _matches(self, image: Tensor, position_input: Tensor) -> bool:
        """Whether ``image`` ``[C, H, W]`` carries exactly ``position_input`` ``[P, H, W]``."""
        start = 0
        for run in self._position_runs:
            stop = start + run.stop - run.start
            if not _equal(image[run], position_input[start:stop]):
                return False
            start = stop
        return True

    def _response(self, image: Tensor, key: Tuple, position_weight: Tensor) -> Tensor:
        """The ``[1, O, H', W']`` response to the position channels of one image ``[C, H, W]``."""
        with self._lock:
            candidates = [e for e in reversed(self._cache) if e.key == key]  # most recent first
        for entry in candidates:
            if torch.equal(position_weight, entry.position_weight) and self._matches(image, entry.position_input):
                with self._lock:  # most recently used now, unless another thread dropped it meanwhile
                    index = next((i for i, e in enumerate(self._cache) if e is entry), None)
                    if index is not None:
                        self._cache.append(self._cache.pop(index))
                return entry.response
        position_input = image[self.position_channels]
        # computed exactly as a cached one is used, so that the output never depends on the cache
        response = self._conv_forward(position_input[None], position_weight, None)
        with self._lock:
            self._cache.append(_Entry(key, position_input, position_weight, response))
            del self._cache[: max(0, len(self._cache) - self.max_entries)]
        return response

    def forward(self, x: Tensor) -> Tensor:
        if not self._cache_applies(x):
            return super().forward(x)
        device = x.device.type
        autocast = torch.get_autocast_dtype(device) if torch.is_autocast_enabled(device) else None
        key = (tuple(x.shape[1:]), x.dtype, x.device, autocast)
        position_weight = self.weight[:, self.position_channels]
        responses = [self._response(image, key, position_weight) for image in x]
        # the image channels as slices, concatenated: a copy of whole planes, where indexing with
        # a list of channels gathers element by element
        image_input = torch.cat([x[:, run] for run in self._image_runs], dim=1)
        out = self._conv_forward(image_input, self.weight[:, self.image_channels], self.bias)
        if all(r is responses[0] for r in responses):
            return out.add_(responses[0])  # frames of one size share one response: broadcast it
        return out.add_(torch.cat(responses))
