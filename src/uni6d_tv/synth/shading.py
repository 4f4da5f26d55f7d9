"""Surface colours, Lambert shading and random backgrounds.

Convention: colours are RGB, uint8 when stored and float in [0, 1] when shaded; normals and
light directions are unit vectors in the camera frame (OpenCV: x right, y down, z forward), the
light direction pointing from the surface towards the light.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

# the pattern's blend sharpness: tanh(6 s) turns the smooth sum of cosines into two tones with
# soft edges, which read as markings rather than as shading
_PATTERN_GAIN = 6.0

__all__ = [
    "Appearance",
    "sample_bilinear",
    "lambert",
    "smooth_noise",
    "noise_image",
    "desaturated_image",
    "surface_image",
    "BACKGROUNDS",
]


@dataclass
class Appearance:
    """How an object's surface is coloured: a flat colour, per-vertex colours, a UV texture, a
    procedural pattern or an affine colour gradient of the object-frame position.

    Build one with :meth:`flat`, :meth:`vertex_colored`, :meth:`textured`, :meth:`procedural`
    or :meth:`gradient`.

    Attributes:
        kind (str): ``"flat"``, ``"vertex"``, ``"texture"``, ``"procedural"`` or ``"gradient"``.
        color (ndarray, optional): ``[3]`` uint8, for ``"flat"``.
        face_colors (ndarray, optional): ``[F, 3, 3]`` uint8 colour of each face's three
            vertices, for ``"vertex"``.
        texture (ndarray, optional): ``[h, w, 3]`` uint8 image, for ``"texture"``.
        face_uv (ndarray, optional): ``[F, 3, 2]`` float32 UV of each face's three vertices,
            for ``"texture"``; ``(0, 0)`` is the image's bottom-left corner (OBJ convention).
        face_points (ndarray, optional): ``[F, 3, 3]`` float32 object-frame position (metres)
            of each face's three vertices, for ``"procedural"`` and ``"gradient"``.
        wave_vectors (ndarray, optional): ``[K, 3]`` float32 spatial frequencies (cycles per
            metre) of the pattern's cosines, for ``"procedural"``.
        phases (ndarray, optional): ``[K]`` float32 phases of those cosines (radians).
        palette (ndarray, optional): ``[2, 3]`` uint8 dark and light colour the pattern
            blends, for ``"procedural"``.
        color_matrix (ndarray, optional): ``[3, 3]`` float32, RGB change per metre of
            object-frame position, for ``"gradient"``.
        color_offset (ndarray, optional): ``[3]`` float32 RGB at the object-frame origin, for
            ``"gradient"``.
    """

    kind: str
    color: Optional[np.ndarray] = None
    face_colors: Optional[np.ndarray] = None
    texture: Optional[np.ndarray] = None
    face_uv: Optional[np.ndarray] = None
    face_points: Optional[np.ndarray] = None
    wave_vectors: Optional[np.ndarray] = None
    phases: Optional[np.ndarray] = None
    palette: Optional[np.ndarray] = None
    color_matrix: Optional[np.ndarray] = None
    color_offset: Optional[np.ndarray] = None

    @classmethod
    def flat(cls, color) -> "Appearance":
        return cls("flat", color=np.asarray(color, dtype=np.uint8).reshape(3))

    @classmethod
    def vertex_colored(cls, face_colors: np.ndarray) -> "Appearance":
        face_colors = np.asarray(face_colors, dtype=np.uint8)
        if face_colors.ndim != 3 or face_colors.shape[1:] != (3, 3):
            raise ValueError(f"face_colors must be [F, 3, 3] uint8, got shape {face_colors.shape}")
        return cls("vertex", face_colors=face_colors)

    @classmethod
    def textured(cls, texture: np.ndarray, face_uv: np.ndarray) -> "Appearance":
        if texture.ndim != 3 or texture.shape[2] != 3 or texture.dtype != np.uint8:
            raise ValueError(f"texture must be an [h, w, 3] uint8 image, got {texture.dtype} {texture.shape}")
        if face_uv.ndim != 3 or face_uv.shape[1:] != (3, 2):
            raise ValueError(f"face_uv must be [F, 3, 2], got shape {face_uv.shape}")
        return cls("texture", texture=texture, face_uv=np.asarray(face_uv, dtype=np.float32))

    @classmethod
    def procedural(
        cls, face_points: np.ndarray, color, *, seed: int, size: float, cycles: float = 1.0, waves: int = 3
    ) -> "Appearance":
        """A smooth two-tone pattern of the object-frame position, so the object's sides differ.

        The light tone is ``color`` lightened, the dark tone ``color`` darkened, so the hue
        still names the class; the blend weight is ``0.5 + 0.5 tanh(6 s)`` where ``s`` is the
        mean of ``waves`` cosines of ``x_obj`` along random directions, each with ``cycles``
        periods over ``size`` metres. Low ``cycles`` give a few large patches per object.

        Args:
            face_points (ndarray): ``[F, 3, 3]`` object-frame vertex positions of each face, metres.
            color: the object's RGB colour (3 uint8).
            seed (int): the pattern's seed, e.g. the object id: the same seed, the same pattern.
            size (float): the object's size, metres (e.g. its bounding-box diagonal).
            cycles (float): periods of each cosine over ``size``.
            waves (int): cosines summed.
        """
        face_points = np.asarray(face_points, dtype=np.float32)
        if face_points.ndim != 3 or face_points.shape[1:] != (3, 3):
            raise ValueError(f"face_points must be [F, 3, 3], got shape {face_points.shape}")
        if size <= 0 or cycles <= 0 or waves < 1:
            raise ValueError(f"size and cycles must be positive and waves >= 1, got {size}, {cycles}, {waves}")
        rng = np.random.default_rng(seed)
        directions = rng.standard_normal((waves, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        color = np.asarray(color, dtype=np.float32).reshape(3)
        palette = np.stack((0.3 * color, color + 0.45 * (255.0 - color)))
        return cls(
            "procedural",
            face_points=face_points,
            wave_vectors=(directions * (cycles / size)).astype(np.float32),
            phases=rng.uniform(0.0, 2 * np.pi, waves).astype(np.float32),
            palette=np.round(palette).astype(np.uint8),
        )

    @classmethod
    def gradient(
        cls, face_points: np.ndarray, color, *, seed: int, bounds: np.ndarray, strength: float
    ) -> "Appearance":
        """Colour as a seeded affine function of the object-frame position: every point of the
        surface has its own colour, which changes slowly and never repeats.

        The three colour channels follow three object-frame axes, in a seeded order and sign,
        each spanning its full range over the object's bounding box; ``strength`` of that ramp
        is blended with ``color`` (``1 - strength``), so the hue still leans to the class.
        Lambert shading scales the colour, but the ratios between channels, and so the
        position, survive it.

        Args:
            face_points (ndarray): ``[F, 3, 3]`` object-frame vertex positions of each face, metres.
            color: the object's RGB colour (3 uint8).
            seed (int): the axis order and signs' seed, e.g. the object id.
            bounds (ndarray): ``[2, 3]`` the object's bounding box (min and max corner), metres.
            strength (float): weight of the positional ramp, in ``(0, 1]``.
        """
        face_points = np.asarray(face_points, dtype=np.float32)
        if face_points.ndim != 3 or face_points.shape[1:] != (3, 3):
            raise ValueError(f"face_points must be [F, 3, 3], got shape {face_points.shape}")
        low, high = np.asarray(bounds, dtype=np.float64).reshape(2, 3)
        if not (high > low).all() or not 0 < strength <= 1:
            raise ValueError(
                f"bounds must be [min, max] with max > min and 0 < strength <= 1, got {bounds}, {strength}"
            )
        rng = np.random.default_rng(seed)
        # channel k ramps from 0 to 1 along axis order[k] (or back, by its sign) over the box
        axes = np.eye(3)[rng.permutation(3)] * rng.choice((-1.0, 1.0), 3)[:, None]
        ramp = axes / (high - low)[None]
        base = np.asarray(color, dtype=np.float64).reshape(3) / 255.0
        offset = (1 - strength) * base + strength * (0.5 - ramp @ ((low + high) / 2))
        return cls(
            "gradient",
            face_points=face_points,
            color_matrix=(strength * ramp).astype(np.float32),
            color_offset=offset.astype(np.float32),
        )

    def albedo(self, face_index: np.ndarray, barycentrics: np.ndarray) -> np.ndarray:
        """Surface colour at hit points.

        Args:
            face_index (ndarray): ``[M]`` hit faces.
            barycentrics (ndarray): ``[M, 3]`` hit weights on those faces.

        Returns:
            ndarray: ``[M, 3]`` float32 RGB in [0, 1].
        """
        if self.kind == "flat":
            return np.broadcast_to(self.color.astype(np.float32) / 255.0, (len(face_index), 3))
        if self.kind == "vertex":
            corners = self.face_colors[face_index].astype(np.float32)
            return np.einsum("mk,mkc->mc", barycentrics, corners) / 255.0
        if self.kind == "procedural":
            return self.pattern_color(np.einsum("mk,mkc->mc", barycentrics, self.face_points[face_index]))
        if self.kind == "gradient":
            points = np.einsum("mk,mkc->mc", barycentrics, self.face_points[face_index])
            return np.clip(self.color_offset + points @ self.color_matrix.T, 0.0, 1.0)
        uv = np.einsum("mk,mkc->mc", barycentrics, self.face_uv[face_index])
        return sample_bilinear(self.texture, uv)

    def pattern_color(self, points: np.ndarray) -> np.ndarray:
        """A ``"procedural"`` appearance's colour at object-frame points.

        Args:
            points (ndarray): ``[M, 3]`` object-frame points, metres.

        Returns:
            ndarray: ``[M, 3]`` float32 RGB in [0, 1].
        """
        if self.kind != "procedural":
            raise ValueError(f"pattern_color needs a 'procedural' appearance, this one is {self.kind!r}")
        phase = 2 * np.pi * np.asarray(points, dtype=np.float32) @ self.wave_vectors.T + self.phases
        waves = np.cos(phase).mean(axis=1)
        weight = (0.5 + 0.5 * np.tanh(_PATTERN_GAIN * waves))[:, None].astype(np.float32)
        dark, light = self.palette.astype(np.float32) / 255.0
        return dark + (light - dark) * weight

    def vertex_colors(self, faces: np.ndarray, num_vertices: int) -> np.ndarray:
        """``[V, 3]`` uint8 colour per vertex (textures sampled at the vertices' UVs), for export."""
        corners = np.repeat(np.eye(3, dtype=np.float32)[None], len(faces), axis=0)
        colors = np.zeros((num_vertices, 3), dtype=np.uint8)
        flat_faces = np.arange(len(faces)).repeat(3)
        colors[faces.ravel()] = np.round(self.albedo(flat_faces, corners.reshape(-1, 3)) * 255).astype(np.uint8)
        return colors


def sample_bilinear(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture look-up, wrapping like a repeating texture.

    Args:
        texture (ndarray): ``[h, w, 3]`` uint8 image.
        uv (ndarray): ``[M, 2]`` texture coordinates.

    Returns:
        ndarray: ``[M, 3]`` float32 RGB in [0, 1].

    Convention: ``(0, 0)`` is the image's bottom-left corner and ``(1, 1)`` its top-right one
    (OBJ); texel ``(row, col)`` has its centre at ``u = (col + 0.5) / w``,
    ``v = 1 - (row + 0.5) / h``.
    """
    height, width = texture.shape[:2]
    x = np.mod(uv[:, 0], 1.0) * width - 0.5
    y = (1.0 - np.mod(uv[:, 1], 1.0)) * height - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0).astype(np.float32)[:, None], (y - y0).astype(np.float32)[:, None]
    c0, r0 = x0.astype(np.int64) % width, y0.astype(np.int64) % height
    c1, r1 = (c0 + 1) % width, (r0 + 1) % height
    def texel(rows, cols):
        return texture[rows, cols].astype(np.float32)

    # a + (b - a) f, exact where neighbouring texels are equal
    top_left, bottom_left = texel(r0, c0), texel(r1, c0)
    top = top_left + (texel(r0, c1) - top_left) * fx
    bottom = bottom_left + (texel(r1, c1) - bottom_left) * fx
    return (top + (bottom - top) * fy) / np.float32(255.0)


def lambert(
    albedo: np.ndarray, normals: np.ndarray, light_direction: np.ndarray, ambient: float, diffuse: float
) -> np.ndarray:
    """Lambert shading ``albedo * (ambient + diffuse * max(0, n . l))``, clipped to [0, 1].

    Args:
        albedo (ndarray): ``[M, 3]`` float RGB in [0, 1].
        normals (ndarray): ``[M, 3]`` unit normals (camera frame).
        light_direction (ndarray): ``[3]`` unit vector towards the light (camera frame).
        ambient (float): ambient light level.
        diffuse (float): directional light level.

    Returns:
        ndarray: ``[M, 3]`` float32 shaded RGB.
    """
    cosine = np.clip(normals @ light_direction, 0.0, None)[:, None]
    return np.clip(albedo * (ambient + diffuse * cosine), 0.0, 1.0).astype(np.float32)


def smooth_noise(rng: np.random.Generator, height: int, width: int, cells=(3, 9, 27)) -> np.ndarray:
    """Multi-scale value noise: random grids of ``cells`` cells a side, upsampled and summed.

    Each grid's last row and column repeat its first, so the noise nearly tiles seamlessly.

    Returns:
        ndarray: ``[height, width]`` float32 in [0, 1].
    """
    total = np.zeros((height, width), dtype=np.float32)
    for octave, n in enumerate(cells):
        grid = rng.random((n + 1, n + 1), dtype=np.float32)
        grid[-1], grid[:, -1] = grid[0], grid[:, 0]
        total += cv2.resize(grid, (width, height), interpolation=cv2.INTER_CUBIC) / (2**octave)
    total -= total.min()
    return total / max(float(total.max()), 1e-6)


def noise_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random textured image: smooth noise blending two random colours, plus fine grain.

    Returns:
        ndarray: ``[height, width, 3]`` float32 RGB in [0, 1].
    """
    low, high = rng.random((2, 3), dtype=np.float32)
    blend = smooth_noise(rng, height, width)[..., None]
    grain = rng.standard_normal((height, width, 1), dtype=np.float32) * np.float32(0.03)
    return np.clip(low + (high - low) * blend + grain, 0.0, 1.0)


def desaturated_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random background unlike the objects' patterns: nearly grey, and finer grained.

    Grey-level value noise on grids of 9, 27 and 81 cells (finer than the objects' few
    patches), tinted towards a random colour by at most 25 %, plus fine grain.

    Returns:
        ndarray: ``[height, width, 3]`` float32 RGB in [0, 1].
    """
    low, high = np.sort(rng.uniform(0.15, 0.85, 2)).astype(np.float32)
    grey = (low + (high - low) * smooth_noise(rng, height, width, cells=(9, 27, 81)))[..., None]
    tint = rng.random(3, dtype=np.float32)
    saturation = np.float32(rng.uniform(0.0, 0.25))
    grain = rng.standard_normal((height, width, 1), dtype=np.float32) * np.float32(0.04)
    return np.clip(grey * (1 - saturation + saturation * 2 * tint) + grain, 0.0, 1.0)


# muted colours of room surfaces: wood, stone, fabric, paint (RGB in [0, 1])
_SURFACE_COLORS = np.array(
    [[0.55, 0.38, 0.22], [0.72, 0.56, 0.38], [0.35, 0.24, 0.15], [0.62, 0.62, 0.6], [0.82, 0.8, 0.75],
     [0.3, 0.32, 0.35], [0.45, 0.5, 0.42], [0.4, 0.3, 0.35], [0.9, 0.88, 0.82], [0.2, 0.2, 0.22]],
    dtype=np.float32,
)  # fmt: skip


def surface_image(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    """A random room surface: wood grain, tiles, woven fabric or painted plaster, in muted colours.

    Returns:
        ndarray: ``[height, width, 3]`` float32 RGB in [0, 1].
    """
    base = _SURFACE_COLORS[rng.integers(len(_SURFACE_COLORS))] * np.float32(rng.uniform(0.8, 1.15))
    other = _SURFACE_COLORS[rng.integers(len(_SURFACE_COLORS))]
    vs, us = np.mgrid[0:height, 0:width].astype(np.float32)
    scale = np.float32(max(height, width))
    kind = rng.integers(4)
    if kind == 0:  # wood: rings along one axis, warped by smooth noise
        angle = rng.uniform(0, np.pi)
        along = (np.cos(angle) * us + np.sin(angle) * vs) / scale
        warp = smooth_noise(rng, height, width, cells=(2, 5))
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (rng.uniform(8, 25) * along + 3.0 * warp))
        value = 0.75 + 0.25 * rings**3
    elif kind == 1:  # tiles: a grid with darker grout and a shade per tile
        size = rng.uniform(0.08, 0.25) * scale
        grout = np.minimum(np.mod(us, size), np.mod(vs, size)) < max(1.0, 0.04 * size)
        tiles = rng.uniform(0.85, 1.05, (int(height / size) + 2, int(width / size) + 2)).astype(np.float32)
        value = tiles[(vs // size).astype(np.int64), (us // size).astype(np.int64)] * np.where(grout, 0.55, 1.0)
    elif kind == 2:  # woven fabric: two fine crossing threads
        period = rng.uniform(3.0, 8.0)
        weave = np.sin(2 * np.pi * us / period) * np.sin(2 * np.pi * vs / period)
        value = 0.85 + 0.1 * weave + 0.08 * smooth_noise(rng, height, width, cells=(4, 16))
    else:  # painted plaster: low, smooth relief
        value = 0.85 + 0.15 * smooth_noise(rng, height, width, cells=(6, 24, 96))
    blend = np.float32(rng.uniform(0.0, 0.3)) * smooth_noise(rng, height, width, cells=(2, 4))[..., None]
    color = base * (1 - blend) + other * blend
    grain = rng.standard_normal((height, width, 1), dtype=np.float32) * np.float32(0.02)
    return np.clip(color * value[..., None].astype(np.float32) + grain, 0.0, 1.0).astype(np.float32)


#: Background generators by name, for :class:`~uni6d_tv.synth.scene.SceneConfig`'s ``background``.
BACKGROUNDS = {"desaturated": desaturated_image, "noise": noise_image, "surfaces": surface_image}
