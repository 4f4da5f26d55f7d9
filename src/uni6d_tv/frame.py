"""The projection-safe input frame and the network's channel layout.

``encode_rgbd`` turns one RGB image, a metric depth map and intrinsics into an
:class:`~uni6d_tv.tv_tensors.RGBDFrame`: eight channels that are each a per-pixel *value*,
independent of where the pixel sits (``FRAME_LAYOUT``; its class
:class:`~uni6d_tv.tv_tensors.FrameLayout` holds the one table of the channels, and both are
exported here too). Spatial augmentations and the model's resizing move these values around
but never change what they mean, so the pose labels stay valid. The model then derives its network input from the frame (``ChannelConfig``): RGB-D plus
any of UV, XY, the sinusoidal PE of (u, v) and depth normals.

Convention: metres; OpenCV camera frame; pixel ``(u, v) = (column, row)`` with integer pixel
centres (see :mod:`uni6d_tv.geometry`).
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import asdict, dataclass
from typing import Any, Callable, Dict, Iterable, NamedTuple, Optional, Tuple

import numpy as np
import torch
from torch import Tensor

from .geometry import backproject, check_intrinsics, depth_normals, pixel_grid, sinusoidal_position_encoding
from .tv_tensors import FRAME_LAYOUT, FrameLayout, RGBDFrame

__all__ = ["FrameLayout", "FRAME_LAYOUT", "ChannelConfig", "encode_rgbd", "network_input", "frame_points"]

# ChannelConfig's limits: more PE channels than this add near-duplicate frequencies at the cost
# of a wider first convolution; no camera has a side beyond MAX_REFERENCE_SIZE pixels
MAX_PE_DIM = 512
MAX_REFERENCE_SIZE = 100_000

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class ChannelConfig:
    """Which channels the network sees, in order, with their normalisation.

    The network input is RGB and depth, then (each optional, in this order) UV, XY, the
    ``pe_dim`` sinusoidal channels of (u, v) and the three normal components. The model reads
    this object to size its first convolution and its per-channel ``image_mean`` /
    ``image_std``, so the two always match.

    Normalisation (``(value - mean) / std``): RGB uses ImageNet statistics; depth
    ``depth_mean`` / ``depth_std`` metres; u and v the mean and std of a uniform spread over
    ``reference_size`` (width, height) pixels; x and y mean 0, std ``xy_std`` metres; PE and
    normals are already in [-1, 1] and use mean 0, std 1.

    Args:
        uv (bool): add the original pixel coordinates.
        xy (bool): add the inverse-projected coordinates.
        pe_dim (int): number of sinusoidal PE channels (multiple of 4, at most ``MAX_PE_DIM``
            = 512); 0 disables PE.
        normals (bool): add camera-facing depth normals.
        reference_size (tuple[int, int]): (width, height) the UV normalisation assumes, whole
            pixels in ``[1, 100000]``.
        depth_mean (float): depth normalisation mean, metres (finite).
        depth_std (float): depth normalisation std, metres (finite, > 0).
        xy_std (float): XY normalisation std, metres (finite, > 0).

    Raises:
        TypeError: a field of the wrong type (e.g. ``pe_dim=16.0``, ``uv="yes"``).
        ValueError: a field out of its range.
    """

    uv: bool = True
    xy: bool = True
    pe_dim: int = 16
    normals: bool = True
    reference_size: Tuple[int, int] = (640, 480)
    depth_mean: float = 1.0
    depth_std: float = 0.5
    xy_std: float = 0.3

    def __post_init__(self):
        for name in ("uv", "xy", "normals"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise TypeError(f"ChannelConfig.{name} must be a bool, got {type(getattr(self, name)).__name__}")
            object.__setattr__(self, name, bool(getattr(self, name)))
        pe_dim = self.pe_dim
        if isinstance(pe_dim, bool) or not isinstance(pe_dim, numbers.Integral):
            raise TypeError(f"ChannelConfig.pe_dim must be an int, got {type(pe_dim).__name__} {pe_dim!r}")
        if not 0 <= pe_dim <= MAX_PE_DIM or pe_dim % 4:
            raise ValueError(
                f"pe_dim must be 0 (off) or a positive multiple of 4 up to {MAX_PE_DIM}, got {pe_dim}"
            )
        object.__setattr__(self, "pe_dim", int(pe_dim))
        object.__setattr__(self, "reference_size", _reference_size(self.reference_size))
        for name in ("depth_std", "xy_std"):
            object.__setattr__(self, name, _positive_number(getattr(self, name), f"ChannelConfig.{name}", "metres"))
        mean = self.depth_mean
        if isinstance(mean, bool) or not isinstance(mean, numbers.Real):
            raise TypeError(f"ChannelConfig.depth_mean must be a number (metres), got {type(mean).__name__} {mean!r}")
        if not math.isfinite(mean):
            raise ValueError(f"ChannelConfig.depth_mean must be a finite number (metres), got {mean}")
        object.__setattr__(self, "depth_mean", float(mean))

    # --- construction from short specs, as the ablations name them ---------------------------
    _SPEC_PARTS = ("uv", "xy", "pe", "nrm")

    @classmethod
    def parse(cls, spec: str, **kwargs: Any) -> "ChannelConfig":
        """Build a config from ``"rgbd"``, ``"all"`` or ``"rgbd+uv+xy+pe+nrm"`` style specs.

        Raises:
            TypeError: ``spec`` is not a string.
            ValueError: an unknown spec.
        """
        if not isinstance(spec, str):
            raise TypeError(f"channel spec must be a string like 'rgbd+uv+pe' or 'all', got {type(spec).__name__}")
        parts = [p.strip().lower() for p in spec.split("+") if p.strip()]
        if parts == ["all"]:
            parts = ["rgbd", *cls._SPEC_PARTS]
        if not parts or parts[0] != "rgbd" or any(p not in cls._SPEC_PARTS for p in parts[1:]):
            raise ValueError(
                f"channel spec {spec!r} is not 'all' or 'rgbd' followed by any of "
                f"{['+' + p for p in cls._SPEC_PARTS]}, e.g. 'rgbd+uv+pe'"
            )
        chosen = set(parts[1:])
        pe_dim = kwargs.pop("pe_dim", cls.pe_dim)
        if "pe" not in chosen:
            pe_dim = 0
        return cls(uv="uv" in chosen, xy="xy" in chosen, pe_dim=pe_dim, normals="nrm" in chosen, **kwargs)

    @classmethod
    def from_frames(cls, frames: Iterable[Tensor], spec: str = "all", **kwargs: Any) -> "ChannelConfig":
        """The ``spec`` channels normalised with the statistics of training frames.

        ``depth_mean`` / ``depth_std`` are those of the measured (non-zero) depth, ``xy_std``
        that of x and y at those pixels, rounded to the millimetre; ``reference_size`` is the
        frames' (width, height) when they all share it. ``kwargs`` override any field. The
        model's RT head also takes its translation scale from these statistics.

        Args:
            frames (iterable of Tensor): ``[8, H, W]`` ``encode_rgbd`` frames.
            spec (str): channel spec, as :meth:`parse`.

        Raises:
            ValueError: if no frame has measured depth.
        """
        depth_sum = depth_sq = xy_sq = count = 0.0
        sizes = set()
        for frame in frames:
            _check_frame(frame)
            plain = frame.as_subclass(Tensor).to(torch.float64)
            sizes.add((plain.shape[-1], plain.shape[-2]))
            valid = plain[FRAME_LAYOUT.depth] > 0
            depth = plain[FRAME_LAYOUT.depth][valid]
            depth_sum += float(depth.sum())
            depth_sq += float((depth**2).sum())
            xy_sq += float((plain[FRAME_LAYOUT.xy][:, valid] ** 2).sum())
            count += depth.numel()
        if count == 0:
            raise ValueError("ChannelConfig.from_frames needs frames with measured (non-zero) depth")
        mean = depth_sum / count
        statistics: Dict[str, Any] = {
            "depth_mean": round(mean, 3),
            "depth_std": round(max(math.sqrt(max(depth_sq / count - mean**2, 0.0)), 1e-3), 3),
            "xy_std": round(max(math.sqrt(xy_sq / (2 * count)), 1e-3), 3),
        }
        if len(sizes) == 1:
            statistics["reference_size"] = sizes.pop()
        return cls.parse(spec, **{**statistics, **kwargs})

    @property
    def spec(self) -> str:
        flags = (self.uv, self.xy, self.pe_dim > 0, self.normals)
        return "+".join(["rgbd"] + [p for p, on in zip(self._SPEC_PARTS, flags) if on])

    # --- the layout: the groups of _CHANNEL_GROUPS this config turns on ---------------------
    def _groups(self) -> Tuple["_ChannelGroup", ...]:
        return tuple(group for group in _CHANNEL_GROUPS if group.enabled(self))

    @property
    def names(self) -> Tuple[str, ...]:
        return tuple(name for group in self._groups() for name in group.names(self))

    @property
    def num_channels(self) -> int:
        return len(self.names)

    def uv_statistics(self) -> Tuple[Tuple[float, float], Tuple[float, float]]:
        """``((u_mean, v_mean), (u_std, v_std))`` of a uniform spread over ``reference_size`` pixels."""
        width, height = self.reference_size
        return ((width - 1) / 2, (height - 1) / 2), (width / math.sqrt(12), height / math.sqrt(12))

    @property
    def image_mean(self) -> Tuple[float, ...]:
        return tuple(value for group in self._groups() for value in group.mean(self))

    @property
    def image_std(self) -> Tuple[float, ...]:
        return tuple(value for group in self._groups() for value in group.std(self))

    def to_dict(self) -> Dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "ChannelConfig":
        return cls(**d)

    def describe(self) -> str:
        return f"{self.num_channels} channels ({self.spec}): {', '.join(self.names)}"


class _ChannelGroup(NamedTuple):
    """One group of network-input channels: when it is on, its channel names, its
    normalisation and how it is produced from the frame."""

    enabled: Callable[[ChannelConfig], bool]
    names: Callable[[ChannelConfig], Tuple[str, ...]]
    mean: Callable[[ChannelConfig], Tuple[float, ...]]
    std: Callable[[ChannelConfig], Tuple[float, ...]]
    # (frames [..., 8, H, W], config) -> the group's channels [..., n, H, W], unnormalised
    produce: Callable[[Tensor, ChannelConfig], Tensor]


def _pe_names(config: ChannelConfig) -> Tuple[str, ...]:
    return tuple(
        name
        for coord in ("u", "v")
        for i in range(config.pe_dim // 4)
        for name in (f"pe_{coord}_sin{i}", f"pe_{coord}_cos{i}")
    )


def _constant_along(values: Tensor, dim: int) -> bool:
    """Whether ``values`` is the same along ``dim`` (exactly), e.g. a frame's u down each column."""
    return torch.equal(values, values.narrow(dim, 0, 1).expand_as(values))


def _pe(frames: Tensor, config: ChannelConfig) -> Tensor:
    u, v = frames[..., FRAME_LAYOUT.uv, :, :].unbind(-3)
    eager = not (torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling())
    if eager and _constant_along(u, -2) and _constant_along(v, -1):
        # a frame that was not rotated or warped has u the same down each column and v along
        # each row, so the encoding of one row of u and one column of v, broadcast, is the same
        # values for a fraction of the sin / cos evaluations (a traced graph keeps the full one)
        half = config.pe_dim // 2
        u_row, v_column = u.narrow(-2, 0, 1), v.narrow(-1, 0, 1)
        pe_u = sinusoidal_position_encoding(u_row, u_row, config.pe_dim)[..., :half, :, :]
        pe_v = sinusoidal_position_encoding(v_column, v_column, config.pe_dim)[..., half:, :, :]
        shape = (*u.shape[:-2], half, *u.shape[-2:])
        return torch.cat((pe_u.expand(shape), pe_v.expand(shape)), dim=-3)
    return sinusoidal_position_encoding(u, v, config.pe_dim)


_DEPTH = slice(FRAME_LAYOUT.depth, FRAME_LAYOUT.depth + 1)

#: The network input's channel groups, in order: what ``ChannelConfig.names``, its
#: ``image_mean`` / ``image_std`` and :func:`network_input` all read. RGB uses ImageNet
#: statistics; PE and normals are already in [-1, 1] (mean 0, std 1).
_CHANNEL_GROUPS: Tuple[_ChannelGroup, ...] = (
    _ChannelGroup(  # rgb
        enabled=lambda c: True,
        names=lambda c: FRAME_LAYOUT.names[FRAME_LAYOUT.rgb],
        mean=lambda c: IMAGENET_MEAN,
        std=lambda c: IMAGENET_STD,
        produce=lambda frames, c: frames[..., FRAME_LAYOUT.rgb, :, :],
    ),
    _ChannelGroup(  # depth
        enabled=lambda c: True,
        names=lambda c: FRAME_LAYOUT.names[_DEPTH],
        mean=lambda c: (c.depth_mean,),
        std=lambda c: (c.depth_std,),
        produce=lambda frames, c: frames[..., _DEPTH, :, :],
    ),
    _ChannelGroup(  # uv
        enabled=lambda c: c.uv,
        names=lambda c: FRAME_LAYOUT.names[FRAME_LAYOUT.uv],
        mean=lambda c: c.uv_statistics()[0],
        std=lambda c: c.uv_statistics()[1],
        produce=lambda frames, c: frames[..., FRAME_LAYOUT.uv, :, :],
    ),
    _ChannelGroup(  # xy
        enabled=lambda c: c.xy,
        names=lambda c: FRAME_LAYOUT.names[FRAME_LAYOUT.xy],
        mean=lambda c: (0.0, 0.0),
        std=lambda c: (c.xy_std, c.xy_std),
        produce=lambda frames, c: frames[..., FRAME_LAYOUT.xy, :, :],
    ),
    _ChannelGroup(  # sinusoidal PE of (u, v)
        enabled=lambda c: c.pe_dim > 0,
        names=_pe_names,
        mean=lambda c: (0.0,) * c.pe_dim,
        std=lambda c: (1.0,) * c.pe_dim,
        produce=_pe,
    ),
    _ChannelGroup(  # depth normals
        enabled=lambda c: c.normals,
        names=lambda c: ("normal_x", "normal_y", "normal_z"),
        mean=lambda c: (0.0,) * 3,
        std=lambda c: (1.0,) * 3,
        produce=lambda frames, c: depth_normals(frame_points(frames)),
    ),
)


def _reference_size(size: Any) -> Tuple[int, int]:
    """``size`` as ``(width, height)`` ints in ``[1, MAX_REFERENCE_SIZE]``, or a clear error."""
    if isinstance(size, (str, bytes)) or not isinstance(size, Iterable):
        raise TypeError(f"ChannelConfig.reference_size must be (width, height) in pixels, got {size!r}")
    values = tuple(size)
    if len(values) != 2 or not all(isinstance(s, numbers.Real) and not isinstance(s, bool) for s in values):
        raise TypeError(f"ChannelConfig.reference_size must be (width, height) in pixels, got {size!r}")
    if not all(math.isfinite(s) and float(s).is_integer() and 1 <= s <= MAX_REFERENCE_SIZE for s in values):
        raise ValueError(
            f"ChannelConfig.reference_size must be whole pixel counts (width, height) in [1, {MAX_REFERENCE_SIZE}], "
            f"got {values}"
        )
    return int(values[0]), int(values[1])


def _check_frame(frames: Tensor) -> None:
    if frames.ndim < 3 or frames.shape[-3] != FRAME_LAYOUT.num_channels:
        raise ValueError(
            f"expected an encode_rgbd frame [..., {FRAME_LAYOUT.num_channels}, H, W] with channels "
            f"{', '.join(FRAME_LAYOUT.names)}; got shape {tuple(frames.shape)}. "
            "Build the image with uni6d_tv.encode_rgbd(rgb, depth, K)."
        )


def frame_points(frames: Tensor) -> Tensor:
    """Camera points ``(x, y, depth)`` carried by frames.

    Args:
        frames (Tensor): ``[..., 8, H, W]`` frames.

    Returns:
        Tensor: ``[..., 3, H, W]`` camera points in metres, ``(0, 0, 0)`` where depth is missing.
    """
    _check_frame(frames)
    return torch.cat((frames[..., FRAME_LAYOUT.xy, :, :], frames[..., FRAME_LAYOUT.depth : FRAME_LAYOUT.depth + 1, :, :]), dim=-3)


def network_input(frames: Tensor, config: ChannelConfig, *, normalized: bool = False) -> Tensor:
    """Derive the configured network channels from frames, unnormalised unless ``normalized``.

    Runs on the frames' device, so PE and normals cost GPU time when the model is on a GPU.

    Args:
        frames (Tensor): ``[..., 8, H, W]`` frames (see ``FRAME_LAYOUT``).
        config (ChannelConfig): the channels to produce.
        normalized (bool): each channel as ``(value - mean) / std`` with ``config.image_mean`` /
            ``config.image_std``, as the model's transform feeds them to the network. Each group of
            channels is normalised before the groups are concatenated, so the result is written
            once; groups of mean 0 and std 1 (PE, normals) are left as they are.

    Returns:
        Tensor: ``[..., config.num_channels, H, W]`` in the order of ``config.names``.
    """
    _check_frame(frames)
    groups = []
    for group in config._groups():
        values = group.produce(frames, config)
        mean, std = group.mean(config), group.std(config)
        if normalized and any((m, s) != (0.0, 1.0) for m, s in zip(mean, std)):
            mean = torch.as_tensor(mean, dtype=values.dtype, device=values.device)[:, None, None]
            std = torch.as_tensor(std, dtype=values.dtype, device=values.device)[:, None, None]
            values = values.sub(mean).div_(std)
        groups.append(values)
    return torch.cat(groups, dim=-3)


# --- encode_rgbd -------------------------------------------------------------------------------


def _as_tensor(x: Any, name: str) -> Tensor:
    if isinstance(x, Tensor):
        return x.detach().as_subclass(Tensor)
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    try:
        return torch.as_tensor(x)
    except Exception as exc:  # noqa: BLE001 - re-raised with the argument's name
        raise TypeError(f"{name} must be a tensor or array, got {type(x).__name__}") from exc


def _rgb_chw(rgb: Any) -> Tensor:
    rgb = _as_tensor(rgb, "rgb")
    if rgb.ndim == 3 and rgb.shape[0] == 3:
        chw = rgb
    elif rgb.ndim == 3 and rgb.shape[-1] == 3:
        chw = rgb.permute(2, 0, 1)
    else:
        raise ValueError(f"rgb must have 3 channels as [3, H, W] or [H, W, 3], got shape {tuple(rgb.shape)}")
    if chw.dtype == torch.uint8:
        return chw.to(torch.float32) / 255.0
    if not chw.is_floating_point():
        raise ValueError(f"rgb must be uint8 (0-255) or float (0-1), got dtype {chw.dtype}")
    chw = chw.to(torch.float32)
    if not torch.isfinite(chw).all():
        bad = int((~torch.isfinite(chw)).sum())
        raise ValueError(f"float rgb must hold finite values in [0, 1], got {bad} NaN/inf values")
    if chw.numel() and (chw.min() < 0 or chw.max() > 1.0 + 1e-3):
        raise ValueError(
            f"float rgb must lie in [0, 1], got values in [{chw.min():.3g}, {chw.max():.3g}]; "
            "pass uint8 images or divide by 255"
        )
    return chw


def _positive_number(value: Any, name: str, meaning: str) -> float:
    """``value`` as a float, or a TypeError / ValueError unless it is a finite positive real number."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number ({meaning}), got {type(value).__name__} {value!r}")
    value = float(value)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite positive number ({meaning}), got {value}")
    return value


def _depth_metres(depth: Any, depth_scale: Optional[float], min_depth: float, max_depth: float) -> Tensor:
    min_depth = _positive_number(min_depth, "min_depth", "the smallest plausible median depth, metres")
    max_depth = _positive_number(max_depth, "max_depth", "the largest plausible median depth, metres")
    if min_depth >= max_depth:
        raise ValueError(f"min_depth={min_depth} must be below max_depth={max_depth} (metres)")
    depth = _as_tensor(depth, "depth")
    if depth.ndim == 3 and depth.shape[0] == 1:
        depth = depth[0]
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W] or [1, H, W], got shape {tuple(depth.shape)}")
    if depth_scale is not None:
        depth_scale = _positive_number(depth_scale, "depth_scale", "metres per depth unit, e.g. 0.001")
        depth = depth.to(torch.float64) * depth_scale
    elif not depth.is_floating_point():
        raise ValueError(
            f"depth has integer dtype {depth.dtype}: pass depth_scale (metres per unit, e.g. 0.001 "
            "for millimetre PNGs, 1/10000 for YCB-Video) or convert to metres first"
        )
    depth = depth.to(torch.float32)
    finite = torch.isfinite(depth)
    if not finite.all():
        non_finite = ~finite
        warnings.warn(
            f"depth has {int(non_finite.sum())} NaN/inf pixels; they are treated as missing (0)",
            stacklevel=3,
        )
        depth = torch.where(non_finite, torch.zeros_like(depth), depth)
    if (depth < 0).any():
        raise ValueError(f"depth must be non-negative metres, got minimum {depth.min().item():.4g}")
    measured = depth > 0
    if not measured.any():
        raise ValueError("depth has no valid pixel (all zero, NaN or inf): expected metric depth > 0 somewhere")
    # the median of the measured pixels, with missing ones NaN: nanmedian skips them, and no
    # copy of the measured values is gathered first
    median = depth.masked_fill(~measured, float("nan")).nanmedian().item()
    if median > max_depth:
        raise ValueError(
            f"depth median {median:.4g} is beyond max_depth={max_depth} m: it looks like millimetres "
            "(or raw sensor units). Expected metres; pass depth_scale=0.001 for millimetres."
        )
    if median < min_depth:
        raise ValueError(
            f"depth median {median:.4g} m is below min_depth={min_depth} m: depth_scale (or the depth's unit) "
            "looks wrong. Expected metres; pass depth_scale=0.001 for millimetre images."
        )
    return depth


# the pinhole K encode_rgbd accepts, relative to the image size S = max(H, W)
_FOCAL_RANGE = (0.01, 100.0)  # fx, fy in [0.01 S, 100 S]: fields of view from ~178 to ~0.6 degrees
# |cx - (W - 1) / 2| <= 10 fx (and so for cy): the image centre's ray at most ~84 degrees off the
# optical axis. Relative to the focal length, so a crop's K (the principal point far outside it) passes
_MAX_PRINCIPAL_OFFSET = 10.0
_MAX_SKEW = 1.0  # |K[0, 1]| <= fx: image axes at least 45 degrees apart


def _check_plausible_intrinsics(K: Tensor, height: int, width: int) -> None:
    size = max(height, width)
    fx, fy, cx, cy, skew = (K[0, 0].item(), K[1, 1].item(), K[0, 2].item(), K[1, 2].item(), K[0, 1].item())
    low, high = _FOCAL_RANGE[0] * size, _FOCAL_RANGE[1] * size
    if not (low <= fx <= high and low <= fy <= high):
        raise ValueError(
            f"K's focal lengths fx={fx:.4g}, fy={fy:.4g} are implausible for a {width}x{height} image: expected "
            f"pixels in [{low:.4g}, {high:.4g}] ({_FOCAL_RANGE[0]} to {_FOCAL_RANGE[1]} times the longer side)"
        )
    centre_u, centre_v = (width - 1) / 2, (height - 1) / 2
    m = _MAX_PRINCIPAL_OFFSET
    if abs(cx - centre_u) > m * fx or abs(cy - centre_v) > m * fy:
        raise ValueError(
            f"K's principal point (cx, cy) = ({cx:.4g}, {cy:.4g}) is implausible for a {width}x{height} image: "
            f"expected it within {m:g} focal lengths of the image centre ({centre_u:g}, {centre_v:g}), "
            f"|cx - {centre_u:g}| <= {m * fx:.4g} and |cy - {centre_v:g}| <= {m * fy:.4g} pixels"
        )
    if abs(skew) > _MAX_SKEW * fx:
        raise ValueError(
            f"K's skew K[0, 1]={skew:.4g} is implausible: expected |skew| <= {_MAX_SKEW} fx = {_MAX_SKEW * fx:.4g}"
        )


def encode_rgbd(
    rgb: Any,
    depth: Any,
    K: Any,
    *,
    depth_scale: Optional[float] = None,
    min_depth: float = 0.01,
    max_depth: float = 20.0,
) -> RGBDFrame:
    """Encode one RGB-D image into the model's projection-safe input frame.

    Args:
        rgb (Tensor or ndarray): ``[3, H, W]`` or ``[H, W, 3]``, uint8 0-255 or float 0-1.
        depth (Tensor or ndarray): ``[H, W]`` (or ``[1, H, W]``) metres; or raw units with
            ``depth_scale``. 0, NaN and inf mean missing.
        K (Tensor, ndarray or nested list): ``[3, 3]`` intrinsics of this image.
        depth_scale (float, optional): metres per raw depth unit, for integer depth images.
        min_depth (float): the smallest plausible median depth (of the measured pixels) in
            metres, after ``depth_scale``; a smaller median is taken as a wrong ``depth_scale``
            or unit (e.g. ``1e-6`` for millimetres).
        max_depth (float): the largest plausible median depth in metres; a larger median is
            taken as depth in the wrong unit.

    The intrinsics must be a plausible pinhole camera for the image size ``S = max(H, W)``:
    focal lengths ``fx, fy`` in ``[0.01 S, 100 S]`` pixels (fields of view of about 178 down to
    0.6 degrees), a principal point within ten focal lengths of the image centre
    (``|cx - (W - 1) / 2| <= 10 fx`` and ``|cy - (H - 1) / 2| <= 10 fy``: the centre's ray at most
    84 degrees off the optical axis, which a crop's K also meets) and a skew ``|K[0, 1]| <= fx``
    (image axes at least 45 degrees apart).

    Returns:
        RGBDFrame: ``[8, H, W]`` float32 with the channels of ``FRAME_LAYOUT``.

    Raises:
        ValueError: wrong shapes, sizes that differ between rgb and depth, NaN or out-of-range
            RGB, invalid or implausible K, depth in an implausible unit, negative depth or depth
            with no valid pixel.
        TypeError: a ``depth_scale``, ``min_depth`` or ``max_depth`` that is not a number.
    """
    rgb = _rgb_chw(rgb)
    depth = _depth_metres(depth, depth_scale, min_depth, max_depth)
    K = check_intrinsics(_as_tensor(K, "K").to(torch.float64))
    if K.shape != (3, 3):
        raise ValueError(f"K must be a single 3x3 matrix, got shape {tuple(K.shape)}")
    if rgb.shape[-2:] != depth.shape:
        raise ValueError(
            f"rgb is {tuple(rgb.shape[-2:])} (H, W) but depth is {tuple(depth.shape)}: "
            "they must be registered images of the same size"
        )
    height, width = depth.shape
    _check_plausible_intrinsics(K, height, width)
    u, v = pixel_grid(height, width, dtype=torch.float64, device=depth.device)
    # u is the same down each column and v along each row, so backproject takes one row of u and
    # one column of v: broadcast, they give the same values with fewer operations on whole planes
    u, v = u[:1], v[:, :1]
    xy = backproject(depth.to(torch.float64), u, v, K)[:2].to(torch.float32)
    plane = (1, height, width)
    frame = torch.cat((rgb, depth[None], u.float().expand(plane), v.float().expand(plane), xy), dim=0)
    return RGBDFrame(frame)
