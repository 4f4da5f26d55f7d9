"""Object-coordinate targets rendered at the ground-truth poses, when a dataset has none.

YCB-Video ships a ``vertmap`` per frame; BOP datasets and one's own data do not. Then the
models are ray cast at the ground-truth poses with :class:`uni6d_tv.renderer.RaycastRenderer`
and each pixel takes the object-frame point of the surface it sees.

Convention: metres, object frame; ``R @ abc + t`` is the pixel's camera point.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import trimesh

__all__ = ["ObjectCoordinateRenderer"]


class ObjectCoordinateRenderer:
    """Render per-pixel object coordinates of the visible objects at given poses.

    The ray-casting structures are built on first use and dropped when pickled, so a dataset
    holding one can be sent to ``DataLoader`` worker processes (each builds its own).

    Args:
        meshes (Mapping[int, trimesh.Trimesh]): object id -> mesh, object frame, metres.
    """

    def __init__(self, meshes: Mapping[int, trimesh.Trimesh]):
        if not meshes:
            raise ValueError("rendering object coordinates needs object meshes, got none")
        self.meshes = dict(meshes)
        self._renderer = None

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    def __call__(
        self,
        obj_ids: Sequence[int],
        rotations: np.ndarray,
        translations: np.ndarray,
        K: np.ndarray,
        masks: np.ndarray,
    ) -> np.ndarray:
        """Object coordinates of each instance, inside its own mask.

        A pixel gets instance ``j``'s surface point only where the render sees instance ``j``
        *and* ``masks[j]`` covers it, so the map agrees with the dataset's masks: occluders that
        are not annotated (hands, clutter) stay background.

        Args:
            obj_ids (Sequence[int]): ``N`` object ids (keys of ``meshes``).
            rotations (ndarray): ``[N, 3, 3]`` object-to-camera rotations.
            translations (ndarray): ``[N, 3]`` metres.
            K (ndarray): ``[3, 3]`` intrinsics.
            masks (ndarray): ``[N, H, W]`` bool masks of the instances.

        Returns:
            ndarray: ``[H, W, 3]`` float32 object coordinates, 0 elsewhere.
        """
        if self._renderer is None:
            from ..renderer import RaycastRenderer

            self._renderer = RaycastRenderer(self.meshes)
        height, width = masks.shape[-2:]
        out = self._renderer.render(obj_ids, rotations, translations, K, width, height)
        indices = np.arange(len(obj_ids), dtype=np.int16)[:, None, None]
        own = ((out.instance[None] == indices) & masks).any(axis=0)
        return np.where(own[..., None], out.obj_coords, 0.0).astype(np.float32)
