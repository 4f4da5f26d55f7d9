"""A depth sensor's errors, applied to clean rendered depth: :class:`DepthNoise`.

The model is physical and has few parameters, each one effect of a structured-light
(PrimeSense-type) RGB-D camera:

* axial Gaussian noise growing with depth, ``sigma(z) = sigma_base + sigma_quadratic (z - 0.4)^2``
  (the form Nguyen et al. (2012) measured for the Kinect);
* dropouts at depth discontinuities, where the projected pattern is occluded or smeared: a
  pixel at distance ``d`` pixels from a depth jump loses its depth with probability
  ``edge_dropout * exp(-d^2 / (2 edge_width^2))``;
* dropouts at grazing angles, where the pattern is stretched out of recognition: with
  probability ``grazing_dropout * (1 - cos / grazing_cos)`` when the cosine between the surface
  normal and the viewing ray is below ``grazing_cos``;
* holes: blobs about ``hole_size`` pixels across covering ``hole_fraction`` of the image (dark,
  shiny or absorbing surfaces), and isolated random dropouts;
* quantisation of the depth values to steps of ``depth_step``;
* a misalignment of the depth image against the RGB image (an imperfect registration):
  the depth image is shifted by a whole number of pixels, at most ``misalignment`` away.

:meth:`DepthNoise.structured_light` holds the parameters fitted to real YCB-Video frames
(``benchmarks/fit_sensor_model.py``, which also reports how well the fit matches).

Convention: depth is the camera ``z`` in metres, 0 = missing; pixel ``(u, v) = (column, row)``
with integer pixel centres; ``K`` is the OpenCV intrinsics matrix.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, Optional

import cv2
import numpy as np
import torch

from ..geometry import depth_normals

__all__ = ["DEPTH_SENSORS", "DepthNoise"]

#: The names :meth:`DepthNoise.preset` knows.
DEPTH_SENSORS = ("structured_light", "simple", "none")

# the added effects and the parameters that only matter with them: an effect that is off is
# left out of settings(), so the record of a run without them reads as before they existed
_EFFECTS = {
    "edge_width": (),
    "grazing_dropout": ("grazing_cos",),
    "hole_fraction": ("hole_size",),
    "depth_step": (),
    "misalignment": (),
}


@dataclass(frozen=True)
class DepthNoise:
    """A structured-light depth sensor's errors (see the module docstring for the model).

    Args:
        sigma_base (float): noise standard deviation at 0.4 m, metres.
        sigma_quadratic (float): its growth with squared distance beyond 0.4 m, metres / m^2.
        edge_threshold (float): depth jump (metres) to a 4-neighbour that makes a pixel an edge pixel.
        edge_dropout (float): probability that an edge pixel loses its depth.
        random_dropout (float): probability that any pixel loses its depth.
        max_depth (float): depth range of the sensor, metres.
        edge_width (float): width (pixels, the standard deviation of its Gaussian falloff) of
            the band of edge dropouts about a jump; 0: only the edge pixels themselves.
        grazing_cos (float): cosine of incidence below which dropouts start.
        grazing_dropout (float): dropout probability at a tangent view (cosine 0); 0: off.
        hole_fraction (float): fraction of the image covered by holes; 0: off.
        hole_size (float): typical hole diameter, pixels.
        depth_step (float): quantisation step of the depth values, metres; 0: off.
        misalignment (float): largest shift of the depth image against the RGB image, pixels; 0: off.

    Raises:
        ValueError: a probability outside [0, 1], or a negative length or noise level.
    """

    sigma_base: float = 0.0012
    sigma_quadratic: float = 0.0019
    edge_threshold: float = 0.02
    edge_dropout: float = 0.5
    random_dropout: float = 0.002
    max_depth: float = 4.0
    edge_width: float = 0.0
    grazing_cos: float = 0.0
    grazing_dropout: float = 0.0
    hole_fraction: float = 0.0
    hole_size: float = 6.0
    depth_step: float = 0.0
    misalignment: float = 0.0

    def __post_init__(self):
        for name in ("edge_dropout", "random_dropout", "grazing_cos", "grazing_dropout", "hole_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability in [0, 1], got {getattr(self, name)}")
        for name in ("sigma_base", "sigma_quadratic", "edge_threshold", "edge_width", "depth_step", "misalignment"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not (self.max_depth > 0 and self.hole_size >= 1.0):
            raise ValueError(
                f"max_depth must be positive and hole_size at least 1 pixel, got {self.max_depth}, {self.hole_size}"
            )
        if self.grazing_dropout > 0 and self.grazing_cos <= 0:
            raise ValueError(
                f"grazing_dropout {self.grazing_dropout} needs a positive grazing_cos, got {self.grazing_cos}"
            )

    @classmethod
    def preset(cls, name: str) -> "DepthNoise":
        """The sensor model named ``name``, one of :data:`DEPTH_SENSORS`: ``"structured_light"``
        (:meth:`structured_light`), ``"simple"`` (the defaults: noise growing with depth and
        dropouts at depth edges only) or ``"none"`` (:meth:`none`).

        Raises:
            ValueError: for another name.
        """
        if name not in DEPTH_SENSORS:
            raise ValueError(f"depth sensor must be one of {list(DEPTH_SENSORS)}, got {name!r}")
        return {"structured_light": cls.structured_light, "simple": cls, "none": cls.none}[name]()

    @classmethod
    def none(cls, max_depth: float = 4.0) -> "DepthNoise":
        """No noise and no dropouts (only the range limit)."""
        return cls(sigma_base=0.0, sigma_quadratic=0.0, edge_dropout=0.0, random_dropout=0.0, max_depth=max_depth)

    @classmethod
    def structured_light(cls) -> "DepthNoise":
        """The model fitted to real YCB-Video frames (an Asus Xtion structured-light camera), by
        ``benchmarks/fit_sensor_model.py``."""
        return cls(
            sigma_base=0.00103,
            sigma_quadratic=0.00416,
            edge_threshold=0.02,
            edge_dropout=0.5,
            random_dropout=0.002,
            edge_width=3.0,
            grazing_cos=0.45,
            grazing_dropout=0.8,
            hole_fraction=0.0045,
            hole_size=2.8,
            depth_step=0.001,
            misalignment=2.0,
        )

    def settings(self) -> Dict[str, float]:
        """The parameters as a JSON-ready dict, without those of the effects that are off."""
        values = asdict(self)
        for effect, companions in _EFFECTS.items():
            if values[effect] == 0:
                for name in (effect, *companions):
                    values.pop(name)
        return values

    def apply(self, depth: np.ndarray, rng: np.random.Generator, K: Optional[np.ndarray] = None) -> np.ndarray:
        """Noisy copy of clean depth.

        Args:
            depth (ndarray): ``[H, W]`` clean depth, metres, 0 = missing.
            rng (np.random.Generator): the only source of randomness.
            K (ndarray, optional): ``[3, 3]`` intrinsics, needed for the grazing-angle dropouts.

        Returns:
            ndarray: ``[H, W]`` float32 sensor depth, metres, 0 = missing.

        Raises:
            ValueError: ``depth`` is not 2-D, or grazing dropouts are on and ``K`` is missing.
        """
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"depth must be an [H, W] image, got shape {depth.shape}")
        if self.grazing_dropout > 0 and K is None:
            raise ValueError("grazing-angle dropouts need the intrinsics K ([3, 3]) of the depth image")
        if self.misalignment > 0:
            depth = _shift(depth, _draw_shift(rng, self.misalignment))
        valid = (depth > 0) & (depth <= self.max_depth)
        noisy = np.where(valid, depth, 0.0).astype(np.float32)
        sigma = self.sigma_base + self.sigma_quadratic * (noisy - 0.4) ** 2
        noisy = noisy + (rng.standard_normal(depth.shape, dtype=np.float32) * sigma) * valid
        if self.depth_step > 0:
            noisy = (np.round(noisy / self.depth_step) * self.depth_step).astype(np.float32)
        edge = _jump(depth) > self.edge_threshold
        drop = rng.random(depth.shape, dtype=np.float32)
        if self.edge_width > 0:
            distance = cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, 3)
            dropout = self.edge_dropout * np.exp(-0.5 * (distance / np.float32(self.edge_width)) ** 2)
        else:
            dropout = self.edge_dropout * edge
        if self.grazing_dropout > 0:
            cosine = _incidence_cosine(depth, np.asarray(K, dtype=np.float64))
            grazing = self.grazing_dropout * np.clip(1.0 - cosine / self.grazing_cos, 0.0, 1.0) * (cosine > 0)
            dropout = np.maximum(dropout, grazing)
        dropped = (drop < dropout) | (drop > 1.0 - self.random_dropout)
        if self.hole_fraction > 0:
            dropped |= _holes(rng, depth.shape, self.hole_fraction, self.hole_size)
        return np.where(valid & ~dropped & (noisy > 0), noisy, 0.0).astype(np.float32)


def _jump(depth: np.ndarray) -> np.ndarray:
    """``[H, W]`` largest absolute depth difference to a 4-neighbour."""
    padded = np.pad(depth, 1, mode="edge")
    jump = np.zeros(depth.shape, dtype=np.float32)
    for dv, du in ((0, 1), (2, 1), (1, 0), (1, 2)):
        neighbour = padded[dv : dv + depth.shape[0], du : du + depth.shape[1]]
        jump = np.maximum(jump, np.abs(neighbour - depth))
    return jump


def _draw_shift(rng: np.random.Generator, radius: float) -> tuple:
    """A whole-pixel ``(du, dv)`` drawn uniformly from the disc of ``radius`` pixels."""
    angle, length = rng.uniform(0.0, 2 * np.pi), radius * np.sqrt(rng.random())
    return int(np.round(length * np.cos(angle))), int(np.round(length * np.sin(angle)))


def _shift(image: np.ndarray, offset: tuple) -> np.ndarray:
    """``image`` moved by ``(du, dv)`` pixels (right, down); uncovered pixels are 0 (missing)."""
    du, dv = offset
    height, width = image.shape
    out = np.zeros_like(image)
    out[max(dv, 0) : height + min(dv, 0), max(du, 0) : width + min(du, 0)] = image[
        max(-dv, 0) : height + min(-dv, 0), max(-du, 0) : width + min(-du, 0)
    ]
    return out


def _incidence_cosine(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``[H, W]`` cosine between the surface normal and the viewing ray; 0 where undefined."""
    height, width = depth.shape
    K_inv = np.linalg.inv(K)
    vs, us = np.mgrid[0:height, 0:width].astype(np.float64)
    rays = np.stack([K_inv[i, 0] * us + K_inv[i, 1] * vs + K_inv[i, 2] for i in range(3)]).astype(np.float32)
    points = torch.from_numpy(rays * depth[None])
    normals = depth_normals(points, torch.from_numpy(depth > 0)).numpy()
    return np.abs((normals * rays).sum(axis=0)) / np.linalg.norm(rays, axis=0)


def _holes(rng: np.random.Generator, shape: tuple, fraction: float, size: float) -> np.ndarray:
    """``[H, W]`` bool blobs about ``size`` pixels across covering ``fraction`` of the image."""
    height, width = shape
    grid = rng.random((int(np.ceil(height / size)) + 1, int(np.ceil(width / size)) + 1), dtype=np.float32)
    field = cv2.resize(grid, (width, height), interpolation=cv2.INTER_LINEAR)
    return field > np.quantile(field, 1.0 - fraction)
