"""What makes a synthetic image look like a real camera's: :class:`Realism`.

A :class:`~uni6d_tv.synth.scene.SceneConfig` with a ``realism`` renders its scenes with
several coloured lights, ambient light and Blinn-Phong highlights (:func:`sample_lighting`,
:func:`shade`), untextured distractor objects and objects resting in their stable poses
(:mod:`~uni6d_tv.synth.scene`), then passes the image through a camera (:func:`camera_effects`):
defocus and motion blur, white balance, brightness, contrast and saturation jitter, shot and
read noise.

Convention: colours are RGB floats in [0, 1]; normals, view and light directions are
unit vectors in the camera frame (OpenCV: x right, y down, z forward), a light direction
pointing from the surface towards the light and a view direction from the surface towards the
camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import cv2
import numpy as np

__all__ = ["Realism", "Lighting", "sample_lighting", "shade", "camera_effects"]


def _check_range(name: str, value, low: float = 0.0, high: float = np.inf) -> None:
    if len(value) != 2 or not low <= value[0] <= value[1] <= high:
        raise ValueError(f"{name} must be a (min, max) range with {low} <= min <= max <= {high}, got {value}")


@dataclass(frozen=True)
class Realism:
    """Ranges of the realistic effects, each drawn per image.

    Args:
        lights (tuple[int, int]): inclusive range of directional lights.
        ambient (tuple[float, float]): ambient light level.
        light_level (tuple[float, float]): the lights' summed intensity.
        light_tint (float): largest deviation of a light's colour from white, per channel.
        specular (tuple[float, float]): strength of the Blinn-Phong highlights.
        shininess (tuple[float, float]): their exponent (larger: smaller, sharper highlights).
        distractors (tuple[int, int]): inclusive range of unannotated distractor objects on
            the plane (they occlude, and are not labelled).
        stable_poses (bool): rest the objects in the stable poses of their convex hull (the
            faces they can lie on, by how likely), instead of on a face of their bounding box.
        blur (tuple[float, float]): standard deviation of the defocus blur, pixels.
        motion_blur (tuple[float, float]): length of the motion blur, pixels.
        shot_noise (tuple[float, float]): standard deviation of the signal-dependent noise at
            full intensity (it scales with the square root of the intensity).
        read_noise (tuple[float, float]): standard deviation of the signal-independent noise.
        brightness (float): largest relative change of the exposure.
        contrast (float): largest relative change of the contrast about mid-grey.
        saturation (float): largest relative change of the saturation.
        white_balance (float): largest relative change of each channel's gain.

    Raises:
        ValueError: a range that is not ``(min, max)`` with ``min <= max`` in its bounds.
    """

    lights: Tuple[int, int] = (1, 3)
    ambient: Tuple[float, float] = (0.15, 0.4)
    light_level: Tuple[float, float] = (0.55, 0.95)
    light_tint: float = 0.12
    specular: Tuple[float, float] = (0.0, 0.35)
    shininess: Tuple[float, float] = (10.0, 80.0)
    distractors: Tuple[int, int] = (0, 3)
    stable_poses: bool = True
    blur: Tuple[float, float] = (0.0, 1.0)
    motion_blur: Tuple[float, float] = (0.0, 3.0)
    shot_noise: Tuple[float, float] = (0.0, 0.03)
    read_noise: Tuple[float, float] = (0.002, 0.01)
    brightness: float = 0.25
    contrast: float = 0.2
    saturation: float = 0.3
    white_balance: float = 0.1

    def __post_init__(self):
        if not (isinstance(self.lights[0], int) and 1 <= self.lights[0] <= self.lights[1]):
            raise ValueError(f"lights must be an integer (min, max) range with 1 <= min <= max, got {self.lights}")
        if not (isinstance(self.distractors[0], int) and 0 <= self.distractors[0] <= self.distractors[1]):
            raise ValueError(
                f"distractors must be an integer (min, max) range with 0 <= min <= max, got {self.distractors}"
            )
        for name in ("ambient", "light_level", "specular", "shininess", "blur", "motion_blur", "shot_noise"):
            _check_range(name, getattr(self, name))
        _check_range("read_noise", self.read_noise)
        for name in ("light_tint", "brightness", "contrast", "saturation", "white_balance"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {getattr(self, name)}")


@dataclass
class Lighting:
    """One image's lights.

    Attributes:
        directions (ndarray): ``[L, 3]`` unit vectors towards the lights, camera frame.
        colors (ndarray): ``[L, 3]`` RGB intensity of each light.
        ambient (ndarray): ``[3]`` RGB ambient level.
        specular (float): strength of the highlights.
        shininess (float): their exponent.
    """

    directions: np.ndarray
    colors: np.ndarray
    ambient: np.ndarray
    specular: float
    shininess: float


def sample_lighting(rng: np.random.Generator, realism: Realism) -> Lighting:
    """Draw an image's lights: mostly from above and behind the camera, as in a room."""
    count = int(rng.integers(realism.lights[0], realism.lights[1] + 1))
    directions = np.array([0.0, -0.5, -1.0]) + rng.normal(0.0, 1.0, (count, 3)) * np.array([0.8, 0.6, 0.4])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    share = rng.dirichlet(np.full(count, 2.0)) * rng.uniform(*realism.light_level)
    tint = 1.0 + rng.uniform(-realism.light_tint, realism.light_tint, (count, 3))
    ambient = rng.uniform(*realism.ambient) * (1.0 + rng.uniform(-realism.light_tint, realism.light_tint, 3))
    return Lighting(
        directions=directions.astype(np.float32),
        colors=(share[:, None] * tint).astype(np.float32),
        ambient=ambient.astype(np.float32),
        specular=float(rng.uniform(*realism.specular)),
        shininess=float(rng.uniform(*realism.shininess)),
    )


def shade(albedo: np.ndarray, normals: np.ndarray, views: np.ndarray, lighting: Lighting) -> np.ndarray:
    """Blinn-Phong: ``albedo (ambient + sum_l c_l max(0, n.l)) + specular sum_l c_l max(0, n.h_l)^shininess``.

    Args:
        albedo (ndarray): ``[M, 3]`` surface colour in [0, 1].
        normals (ndarray): ``[M, 3]`` unit normals facing the camera.
        views (ndarray): ``[M, 3]`` unit vectors from the surface towards the camera.
        lighting (Lighting): the lights.

    Returns:
        ndarray: ``[M, 3]`` float32 RGB, clipped to [0, 1].
    """
    diffuse = np.clip(normals @ lighting.directions.T, 0.0, None)  # [M, L]
    halfway = views[:, None, :] + lighting.directions[None]
    halfway /= np.maximum(np.linalg.norm(halfway, axis=2, keepdims=True), 1e-9)
    highlight = np.clip(np.einsum("mc,mlc->ml", normals, halfway), 0.0, None) ** lighting.shininess * (diffuse > 0)
    color = albedo * (lighting.ambient + diffuse @ lighting.colors) + lighting.specular * (highlight @ lighting.colors)
    return np.clip(color, 0.0, 1.0).astype(np.float32)


def _motion_kernel(length: float, angle: float) -> np.ndarray:
    size = max(int(np.ceil(length)) | 1, 1)
    kernel = np.zeros((size, size), dtype=np.float32)
    centre = (size - 1) / 2
    dx, dy = np.cos(angle) * length / 2, np.sin(angle) * length / 2
    start, end = (int(round(centre - dx)), int(round(centre - dy))), (int(round(centre + dx)), int(round(centre + dy)))
    cv2.line(kernel, start, end, 1.0, 1)
    return kernel / kernel.sum()


def camera_effects(rgb: np.ndarray, rng: np.random.Generator, realism: Realism) -> np.ndarray:
    """Pass a rendered image through a camera: blur, white balance and exposure, noise.

    Args:
        rgb (ndarray): ``[H, W, 3]`` float32 in [0, 1].
        rng (np.random.Generator): the only source of randomness.
        realism (Realism): the ranges.

    Returns:
        ndarray: ``[H, W, 3]`` float32 in [0, 1].
    """
    sigma = rng.uniform(*realism.blur)
    if sigma > 0.05:
        rgb = cv2.GaussianBlur(rgb, (0, 0), sigmaX=sigma)
    length = rng.uniform(*realism.motion_blur)
    if length >= 1.5:
        rgb = cv2.filter2D(rgb, -1, _motion_kernel(length, rng.uniform(0, np.pi)), borderType=cv2.BORDER_REFLECT)
    gains = 1.0 + rng.uniform(-realism.white_balance, realism.white_balance, 3)
    rgb = rgb * (gains * (1.0 + rng.uniform(-realism.brightness, realism.brightness))).astype(np.float32)
    grey = rgb.mean(axis=2, keepdims=True)
    rgb = grey + (rgb - grey) * np.float32(1.0 + rng.uniform(-realism.saturation, realism.saturation))
    rgb = 0.5 + (rgb - 0.5) * np.float32(1.0 + rng.uniform(-realism.contrast, realism.contrast))
    rgb = np.clip(rgb, 0.0, 1.0)
    shot, read = rng.uniform(*realism.shot_noise), rng.uniform(*realism.read_noise)
    noise = rng.standard_normal(rgb.shape, dtype=np.float32) * np.sqrt(shot**2 * rgb + read**2).astype(np.float32)
    return np.clip(rgb + noise, 0.0, 1.0).astype(np.float32)
