"""Turn a random scene into an RGB-D image with clean labels, then add sensor noise.

The labels (instance masks, object coordinates, clean depth) come straight from the ray caster;
the depth noise is applied afterwards, to the depth image only.

Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``; pixel ``(u, v) = (column,
row)`` with integer pixel centres.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Sequence, Tuple

import numpy as np

from ..renderer import RaycastRenderer, RenderResult, pixel_rays
from .objects import SynthObject, procedural_objects
from .realism import camera_effects, sample_lighting, shade
from .scene import Scene, SceneConfig, sample_scene
from .sensor import DepthNoise
from .shading import BACKGROUNDS, Appearance, lambert

__all__ = ["SyntheticImage", "ImageSynthesizer", "image_rng"]

_PLANE_TEXTURE_SIZE = 256

# distractor ids are the procedural shapes' ids (1-6) above this offset plus the largest object id
_DISTRACTOR_ID_OFFSET = 1000


def image_rng(seed: int, index: int) -> np.random.Generator:
    """The random generator of image ``index`` of a run seeded ``seed``: independent of which
    process renders it, or in which order."""
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(index,)))


@dataclass
class SyntheticImage:
    """One rendered image and its labels.

    Attributes:
        rgb (ndarray): ``[H, W, 3]`` uint8.
        depth (ndarray): ``[H, W]`` float32 sensor depth with noise and dropouts, metres.
        depth_clean (ndarray): ``[H, W]`` float32 noise-free depth of objects and plane, metres.
        scene (Scene): the objects' poses, K and the plane.
        render (RenderResult): the ray caster's labels (instance ids index ``scene.obj_ids``).
    """

    rgb: np.ndarray
    depth: np.ndarray
    depth_clean: np.ndarray
    scene: Scene
    render: RenderResult


class ImageSynthesizer:
    """Render random scenes of a set of objects.

    Args:
        objects (Sequence[SynthObject]): the objects (distinct ids).
        size (tuple[int, int]): ``(width, height)`` in pixels.
        seed (int): the run's seed; image ``i`` depends only on ``(seed, i)``.
        scene_config (SceneConfig): scene sampling ranges.
        depth_noise (DepthNoise): the sensor model applied to the clean depth.
    """

    def __init__(
        self,
        objects: Sequence[SynthObject],
        size: Tuple[int, int],
        *,
        seed: int = 0,
        scene_config: SceneConfig = SceneConfig(),
        depth_noise: DepthNoise = DepthNoise(),
    ):
        ids = [obj.obj_id for obj in objects]
        if not ids or len(set(ids)) != len(ids):
            raise ValueError(f"objects must be a non-empty list with distinct ids, got ids {ids}")
        self.objects = list(objects)
        self.width, self.height = size
        self.seed = seed
        self.scene_config = scene_config
        self.depth_noise = depth_noise
        realism = scene_config.realism
        self._distractors = _distractor_objects(max(ids)) if realism is not None and realism.distractors[1] > 0 else []
        if realism is not None and realism.stable_poses:
            for obj in self.objects + self._distractors:
                obj.stable_poses()  # once here, before any worker receives the objects
        self._appearance = {obj.obj_id: obj.appearance for obj in self.objects}
        self._distractor_triangles = {obj.obj_id: np.asarray(obj.mesh.triangles) for obj in self._distractors}
        self._background = BACKGROUNDS[scene_config.background]
        self.renderer = RaycastRenderer({obj.obj_id: obj.mesh for obj in self.objects + self._distractors})
        self._u = np.arange(self.width, dtype=np.float64)
        self._v = np.arange(self.height, dtype=np.float64)

    def __call__(self, index: int) -> SyntheticImage:
        rng = image_rng(self.seed, index)
        config = self.scene_config
        scene = sample_scene(rng, self.objects, self.width, self.height, config, distractors=self._distractors)
        render = self.renderer.render(
            scene.obj_ids + scene.distractor_ids,
            np.concatenate((scene.rotations, scene.distractor_rotations)),
            np.concatenate((scene.translations, scene.distractor_translations)),
            scene.K,
            self.width,
            self.height,
        )
        realism = config.realism
        if realism is None:
            light = np.array([0.0, -0.5, -1.0]) + rng.normal(0.0, 1.0, 3) * np.array([0.6, 0.6, 0.3])
            light /= np.linalg.norm(light)
            ambient, diffuse = rng.uniform(0.3, 0.55), rng.uniform(0.45, 0.8)
            tint = rng.uniform(0.85, 1.0, 3).astype(np.float32)
            plane_level = ambient + diffuse * max(float(scene.plane_normal @ light), 0.0)

            def shade_plane(albedo, rows, cols):
                return np.clip(albedo * np.float32(plane_level), 0.0, 1.0)

            def shade_object(albedo, normals, rows, cols):
                return lambert(albedo, normals, light, ambient, diffuse)

        else:
            lighting = sample_lighting(rng, realism)
            views = _view_directions(scene.K, self.width, self.height)
            plane_normal = scene.plane_normal.astype(np.float32)

            def shade_plane(albedo, rows, cols):
                return shade(albedo, np.broadcast_to(plane_normal, albedo.shape), views[rows, cols], lighting)

            def shade_object(albedo, normals, rows, cols):
                return shade(albedo, normals, views[rows, cols], lighting)

        rgb = np.empty((self.height, self.width, 3), dtype=np.float32)
        depth_clean = self._render_plane(rng, scene, rgb, shade_plane)
        background = depth_clean == 0
        if background.any():
            rgb[background] = self._background(rng, self.height, self.width)[background]
        rows, cols = np.nonzero(render.instance >= 0)
        depth_clean[rows, cols] = render.depth[rows, cols]
        instance = render.instance[rows, cols]
        for index_in_scene, obj_id in enumerate(scene.obj_ids + scene.distractor_ids):
            pick = instance == index_in_scene
            if pick.any():
                r, c = rows[pick], cols[pick]
                appearance = self._appearance.get(obj_id)
                if appearance is None:
                    appearance = _distractor_appearance(rng, self._distractor_triangles[obj_id])
                albedo = appearance.albedo(render.face_index[r, c], render.barycentrics[r, c])
                rgb[r, c] = shade_object(albedo, render.normals[r, c], r, c)
        if realism is None:
            grain = rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(rng.uniform(0.0, 0.02) * 255)
            rgb = np.clip(rgb * (tint * 255) + grain + 0.5, 0.0, 255.0).astype(np.uint8)
        else:
            rgb = np.clip(camera_effects(rgb, rng, realism) * 255 + 0.5, 0.0, 255.0).astype(np.uint8)
        depth = self.depth_noise.apply(depth_clean, rng, scene.K)
        if scene.distractor_ids:
            render = _without_distractors(render, len(scene.obj_ids))
        return SyntheticImage(rgb=rgb, depth=depth, depth_clean=depth_clean, scene=scene, render=render)

    def _render_plane(self, rng, scene: Scene, rgb, shade_plane) -> np.ndarray:
        """Shade the textured ground plane into ``rgb`` in place with ``shade_plane(albedo, rows,
        cols)``; return its depth (0 off the plane or beyond the sensor's range)."""
        # the ray z K^-1 [u, v, 1] meets the plane n . (x - p) = 0 at z = (n . p) / (n^T K^-1 [u, v, 1]),
        # whose denominator is affine in (u, v)
        K_inv = np.linalg.inv(scene.K)
        a, b, c = scene.plane_normal @ K_inv
        denominator = (a * self._u[None, :] + b * self._v[:, None] + c).astype(np.float32)
        with np.errstate(divide="ignore"):
            z = np.float32(scene.plane_point @ scene.plane_normal) / denominator
        on_plane = (z > 0) & (z <= self.depth_noise.max_depth)
        depth = np.where(on_plane, z, 0.0).astype(np.float32)
        rows, cols = np.nonzero(on_plane)
        # world point R_wc^T (z K^-1 [u, v, 1] - t_wc), also affine in (u, v) before the factor z
        R_wc, t_wc = scene.world_to_camera[:3, :3], scene.world_to_camera[:3, 3]
        to_world = (R_wc.T @ K_inv)[:2].astype(np.float32)
        offset = (R_wc.T @ t_wc)[:2].astype(np.float32)
        zs = z[rows, cols]
        period = np.float32(rng.uniform(0.3, 1.0))  # metres per texture tile
        texture = self._background(rng, _PLANE_TEXTURE_SIZE, _PLANE_TEXTURE_SIZE)
        texels = []
        for axis in range(2):
            world = zs * (to_world[axis, 0] * cols + to_world[axis, 1] * rows + to_world[axis, 2]) - offset[axis]
            texels.append((np.mod(world / period, 1.0) * _PLANE_TEXTURE_SIZE).astype(np.int64).clip(0, _PLANE_TEXTURE_SIZE - 1))
        rgb[rows, cols] = shade_plane(texture[texels[1], texels[0]], rows, cols)
        return depth


def _distractor_objects(max_id: int) -> list:
    """The procedural shapes as distractors, with ids above every object's; not the sphere,
    whose stable poses (any point) take seconds to find in every worker process."""
    shapes = [obj for obj in procedural_objects() if obj.name != "sphere"]
    return [replace(obj, obj_id=max_id + _DISTRACTOR_ID_OFFSET + obj.obj_id) for obj in shapes]


def _distractor_appearance(rng: np.random.Generator, triangles: np.ndarray) -> Appearance:
    """A fresh two-tone pattern in a random colour on ``[F, 3, 3]`` triangles, so that distractors
    never look like one object."""
    size = float(np.linalg.norm(np.ptp(triangles.reshape(-1, 3), axis=0)))
    color = rng.integers(0, 256, 3).astype(np.uint8)
    seed, cycles = int(rng.integers(2**31)), rng.uniform(1.0, 4.0)
    return Appearance.procedural(triangles, color, seed=seed, size=size, cycles=cycles)


def _view_directions(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """``[H, W, 3]`` float32 unit vectors from each pixel's surface point towards the camera."""
    vs, us = np.mgrid[0:height, 0:width]
    rays = pixel_rays(K, us.ravel(), vs.ravel()).reshape(height, width, 3)
    return (-rays / np.linalg.norm(rays, axis=2, keepdims=True)).astype(np.float32)


def _without_distractors(render: RenderResult, count: int) -> RenderResult:
    """The labels of the first ``count`` (annotated) objects only: distractor pixels become background
    in every label, but keep their depth (they are in the scene)."""
    extra = render.instance >= count
    return RenderResult(
        depth=render.depth,
        instance=np.where(extra, -1, render.instance).astype(render.instance.dtype),
        obj_coords=np.where(extra[..., None], 0.0, render.obj_coords).astype(np.float32),
        face_index=np.where(extra, -1, render.face_index).astype(np.int32),
        barycentrics=np.where(extra[..., None], 0.0, render.barycentrics).astype(np.float32),
        normals=np.where(extra[..., None], 0.0, render.normals).astype(np.float32),
        silhouettes=render.silhouettes[:count],
    )
