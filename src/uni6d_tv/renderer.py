"""A CPU ray-casting renderer for meshes at known poses: depth, instance ids, object coordinates.

Each object keeps one static BVH in its own frame, built once. A frame is rendered by casting,
for every object, only the pixels inside its projected bounding box, with the rays moved into
that object's frame (so a new pose never rebuilds anything), and merging the per-object hits
with a z-buffer. The BVH is Embree's (through ``embreex``) when installed, else trimesh's own
numpy ray engine (slower, same results).

Convention: metres; OpenCV camera frame (x right, y down, z forward); a pose maps object to
camera, ``x_cam = R x_obj + t``; pixel ``(u, v) = (column, row)`` with integer pixel centres, so
the ray of pixel ``(u, v)`` passes through ``K^-1 [u, v, 1]``. Depth is the camera ``z`` of the
hit point, not the length of the ray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence, Tuple

import numpy as np
import trimesh

__all__ = ["RaycastRenderer", "RenderResult", "pixel_rays", "has_embree"]

try:
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh as _EmbreeTriangleMesh
except ImportError:  # the optional "render" extra
    rtcore_scene = None


def has_embree() -> bool:
    """Whether the Embree ray caster (``embreex``) is installed."""
    return rtcore_scene is not None


@dataclass
class RenderResult:
    """The per-pixel result of :meth:`RaycastRenderer.render`, numpy arrays.

    Convention: see the module docstring. Pixels that see no object hold the "none" value.

    Attributes:
        depth (ndarray): ``[H, W]`` float32 camera ``z`` of the nearest hit (metres), 0 = none.
        instance (ndarray): ``[H, W]`` int16 index into the rendered ``obj_ids`` of the visible
            object, -1 = none.
        obj_coords (ndarray): ``[H, W, 3]`` float32 object-frame coordinates (metres) of the
            visible surface point, 0 where none.
        face_index (ndarray): ``[H, W]`` int32 index of the hit face in the visible object's
            mesh, -1 = none.
        barycentrics (ndarray): ``[H, W, 3]`` float32 barycentric weights of the hit point on
            that face (its vertices in ``mesh.faces`` order), 0 where none.
        normals (ndarray): ``[H, W, 3]`` float32 unit face normals in the camera frame, turned
            to face the camera, 0 where none.
        silhouettes (ndarray): ``[N, H, W]`` bool, each object's own full (unoccluded) mask.
    """

    depth: np.ndarray
    instance: np.ndarray
    obj_coords: np.ndarray
    face_index: np.ndarray
    barycentrics: np.ndarray
    normals: np.ndarray
    silhouettes: np.ndarray


def pixel_rays(K: np.ndarray, us: np.ndarray, vs: np.ndarray, rotation: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame ray directions ``K^-1 [u, v, 1]`` of pixels (their camera ``z`` is 1).

    Args:
        K (ndarray): ``[3, 3]`` intrinsics.
        us (ndarray): ``[M]`` pixel columns.
        vs (ndarray): ``[M]`` pixel rows.
        rotation (ndarray, optional): ``[3, 3]`` object-to-camera rotation ``R``; the
            directions are then returned in the object frame, ``R^T K^-1 [u, v, 1]``.

    Returns:
        ndarray: ``[M, 3]`` float64 directions; a point at depth ``z`` on the ray is ``z * dir``.
    """
    M = np.linalg.inv(np.asarray(K, dtype=np.float64))
    if rotation is not None:
        M = rotation.T @ M
    # outer products, not a tall [M, 3] x [3, 3] matmul: BLAS threads those, which is far slower
    # when generator processes already keep every core busy
    return np.outer(us, M[:, 0]) + np.outer(vs, M[:, 1]) + M[:, 2]


def _rotate(points: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``points @ R.T`` for ``[M, 3]`` points, without BLAS (see :func:`pixel_rays`)."""
    return np.einsum("ij,mj->mi", R, points)


class _ObjectBVH:
    """One mesh's static ray-casting structure and the face data needed to resolve hits."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.vertices = np.asarray(mesh.vertices, dtype=np.float64)
        self.faces = np.asarray(mesh.faces, dtype=np.int64)
        self.triangles = self.vertices[self.faces]
        self.face_normals = np.asarray(mesh.face_normals, dtype=np.float64)
        lo, hi = mesh.bounds
        self.corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        if has_embree():
            # Embree is float32: centre the vertices so the precision follows the object's size
            self._origin = self.vertices.mean(axis=0)
            self._scene = rtcore_scene.EmbreeScene()
            _EmbreeTriangleMesh(
                scene=self._scene,
                vertices=(self.vertices - self._origin).astype(np.float32),
                indices=self.faces.astype(np.int32),
            )
        else:
            try:
                import rtree  # noqa: F401 - trimesh's own ray engine needs it
            except ImportError as exc:
                raise ImportError(
                    "RaycastRenderer needs a ray caster: install embreex (pip install 'uni6d-tv[render]') "
                    "or rtree for trimesh's slower numpy ray engine"
                ) from exc
            self._intersector = trimesh.ray.ray_triangle.RayMeshIntersector(
                trimesh.Trimesh(self.vertices, self.faces, process=False)
            )

    def first_hits(self, origin: np.ndarray, directions: np.ndarray) -> Tuple[np.ndarray, ...]:
        """First hit of rays sharing one origin, all in the object frame.

        Returns:
            tuple: ``ray`` ``[m]`` indices of the rays that hit, ``face`` ``[m]`` their faces,
            ``location`` ``[m, 3]`` float64 hit points, ``barycentric`` ``[m, 3]`` their weights.
        """
        if has_embree():
            origins = np.broadcast_to((origin - self._origin).astype(np.float32), directions.shape)
            hit = self._scene.run(np.ascontiguousarray(origins), directions.astype(np.float32), output=1)
            ray = np.flatnonzero(hit["primID"] >= 0)
            face = hit["primID"][ray].astype(np.int64)
            b1 = hit["u"][ray].astype(np.float64)[:, None]
            b2 = hit["v"][ray].astype(np.float64)[:, None]
            tri = self.triangles[face]
            location = tri[:, 0] + b1 * (tri[:, 1] - tri[:, 0]) + b2 * (tri[:, 2] - tri[:, 0])
            return ray, face, location, np.concatenate((1.0 - b1 - b2, b1, b2), axis=1)
        origins = np.broadcast_to(origin, directions.shape)
        location, ray, face = self._intersector.intersects_location(origins, directions, multiple_hits=False)
        return ray, face, location, trimesh.triangles.points_to_barycentric(self.triangles[face], location)


class RaycastRenderer:
    """Render depth, instance ids and object coordinates of meshes at given poses.

    Args:
        meshes (Mapping[int, trimesh.Trimesh]): object id -> mesh in its object frame, metres.
            Each mesh gets one static BVH, built here.

    Convention: see the module docstring.

    Example:
        >>> r = RaycastRenderer({1: mesh})
        >>> out = r.render([1], R[None], t[None], K, 640, 480)
        >>> out.depth.shape, out.instance.shape, out.obj_coords.shape
        ((480, 640), (480, 640), (480, 640, 3))
    """

    def __init__(self, meshes: Mapping[int, trimesh.Trimesh]):
        if not isinstance(meshes, Mapping) or not meshes:
            raise ValueError("meshes must be a non-empty mapping of object id -> trimesh.Trimesh")
        self._bvh = {}
        for obj_id, mesh in meshes.items():
            if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
                raise ValueError(f"mesh of object {obj_id} must be a trimesh.Trimesh with faces, got {mesh!r}")
            self._bvh[int(obj_id)] = _ObjectBVH(mesh)

    @property
    def obj_ids(self) -> Tuple[int, ...]:
        return tuple(self._bvh)

    @property
    def backend(self) -> str:
        """``"embree"`` or ``"trimesh"``: the ray caster in use."""
        return "embree" if has_embree() else "trimesh"

    def _pixel_box(self, bvh: _ObjectBVH, R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int):
        """Pixel ranges ``(u0, u1, v0, v1)`` (inclusive start, exclusive end) that can see the object."""
        corners = bvh.corners @ R.T + t
        if (corners[:, 2] <= 1e-9).all():
            return None
        if (corners[:, 2] <= 1e-9).any():
            # the box crosses the camera plane: its projection is unbounded
            return 0, width, 0, height
        projected = corners @ K.T
        uv = projected[:, :2] / projected[:, 2:]
        u0 = max(int(np.floor(uv[:, 0].min())), 0)
        v0 = max(int(np.floor(uv[:, 1].min())), 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 1, width)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 1, height)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, u1, v0, v1

    def render(
        self,
        obj_ids: Sequence[int],
        rotations: np.ndarray,
        translations: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
    ) -> RenderResult:
        """Render objects at poses.

        Args:
            obj_ids (Sequence[int]): ``N`` object ids (repeats allowed: several instances).
            rotations (ndarray): ``[N, 3, 3]`` object-to-camera rotations.
            translations (ndarray): ``[N, 3]`` object-to-camera translations, metres.
            K (ndarray): ``[3, 3]`` intrinsics.
            width (int): image width in pixels.
            height (int): image height in pixels.

        Returns:
            RenderResult: the nearest hit over all objects per pixel, and each object's
            full silhouette.

        Raises:
            ValueError: on unknown object ids, wrong shapes or an invalid image size / K.
        """
        obj_ids = [int(i) for i in obj_ids]
        rotations = np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3) if len(obj_ids) else np.zeros((0, 3, 3))
        translations = np.asarray(translations, dtype=np.float64).reshape(-1, 3) if len(obj_ids) else np.zeros((0, 3))
        K = np.asarray(K, dtype=np.float64)
        self._check_inputs(obj_ids, rotations, translations, K, width, height)

        depth = np.full((height, width), np.inf)
        instance = np.full((height, width), -1, dtype=np.int16)
        obj_coords = np.zeros((height, width, 3), dtype=np.float32)
        face_index = np.full((height, width), -1, dtype=np.int32)
        barycentrics = np.zeros((height, width, 3), dtype=np.float32)
        normals = np.zeros((height, width, 3), dtype=np.float32)
        silhouettes = np.zeros((len(obj_ids), height, width), dtype=bool)

        for index, (obj_id, R, t) in enumerate(zip(obj_ids, rotations, translations)):
            bvh = self._bvh[obj_id]
            box = self._pixel_box(bvh, R, t, K, width, height)
            if box is None:
                continue
            u0, u1, v0, v1 = box
            vs, us = np.mgrid[v0:v1, u0:u1]
            us, vs = us.ravel(), vs.ravel()
            # rays into the object frame: origin R^T (0 - t), direction R^T d
            origin = -R.T @ t
            ray, face, location, weights = bvh.first_hits(origin, pixel_rays(K, us, vs, rotation=R))
            z = location @ R[2] + t[2]
            in_front = z > 0
            u_hit, v_hit = us[ray[in_front]], vs[ray[in_front]]
            silhouettes[index, v_hit, u_hit] = True
            nearer = z[in_front] < depth[v_hit, u_hit]
            keep = np.flatnonzero(in_front)[nearer]
            u_hit, v_hit = u_hit[nearer], v_hit[nearer]
            face, location, weights, z = face[keep], location[keep], weights[keep], z[keep]
            depth[v_hit, u_hit] = z
            instance[v_hit, u_hit] = index
            obj_coords[v_hit, u_hit] = location
            face_index[v_hit, u_hit] = face
            barycentrics[v_hit, u_hit] = weights
            normal = bvh.face_normals[face]
            # n_cam . x_cam = n . (x - origin) in the object frame: positive faces away
            facing_away = np.einsum("mj,mj->m", normal, location - origin) > 0
            normals[v_hit, u_hit] = _rotate(np.where(facing_away[:, None], -normal, normal), R)

        depth[~np.isfinite(depth)] = 0.0
        return RenderResult(
            depth=depth.astype(np.float32),
            instance=instance,
            obj_coords=obj_coords,
            face_index=face_index,
            barycentrics=barycentrics,
            normals=normals,
            silhouettes=silhouettes,
        )

    def _check_inputs(self, obj_ids, rotations, translations, K, width, height) -> None:
        unknown = sorted(set(obj_ids) - set(self._bvh))
        if unknown:
            raise ValueError(f"unknown object ids {unknown}; the renderer holds {sorted(self._bvh)}")
        if rotations.shape != (len(obj_ids), 3, 3) or translations.shape != (len(obj_ids), 3):
            raise ValueError(
                f"expected rotations [N, 3, 3] and translations [N, 3] for N={len(obj_ids)} objects, "
                f"got {rotations.shape} and {translations.shape}"
            )
        if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"K must be a finite 3x3 intrinsics matrix with positive focal lengths, got {K.tolist()}")
        if int(width) != width or int(height) != height or width <= 0 or height <= 0:
            raise ValueError(f"width and height must be positive integers, got {width}x{height}")
