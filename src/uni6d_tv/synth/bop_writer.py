"""Write synthetic images and their objects as a BOP dataset.

Layout (``<split>`` defaults to ``train_synt``; scenes hold up to ``images_per_scene`` images)::

    <out>/camera.json                      nominal intrinsics (BOP keys)
    <out>/synth_info.json                  how the data was generated (seed, sizes, objects)
    <out>/models/obj_XXXXXX.ply            meshes in millimetres, with vertex colours
    <out>/models/models_info.json          diameter, min_*, size_* (mm) and known symmetries
    <out>/<split>/SSSSSS/rgb/IIIIII.png
    <out>/<split>/SSSSSS/depth/IIIIII.png         uint16 sensor depth (noise, dropouts)
    <out>/<split>/SSSSSS/depth_clean/IIIIII.png   optional: uint16 noise-free depth (same scale)
    <out>/<split>/SSSSSS/mask/IIIIII_GGGGGG.png        full silhouette of annotation G
    <out>/<split>/SSSSSS/mask_visib/IIIIII_GGGGGG.png  its visible part
    <out>/<split>/SSSSSS/obj_coords/IIIIII.npz    optional: "obj_coords" [H, W, 3] float32
                                                  metres, "gt_index" [H, W] int16 (-1 = none)
    <out>/<split>/SSSSSS/scene_gt.json, scene_camera.json, scene_gt_info.json

BOP conventions: ``cam_K`` and ``cam_R_m2c`` are row-major, ``cam_t_m2c`` is millimetres,
``depth * depth_scale`` is millimetres (``depth_scale`` 0.1 here, so a PNG unit is 0.1 mm),
``bbox_*`` are ``[x, y, width, height]`` in pixels, ``[-1, -1, -1, -1]`` when empty. Masks
are 0/255, stored as 1-bit PNGs (OpenCV reads them as 0/255 uint8, PIL as bool). ``bbox_obj`` and ``px_count_all`` are measured on the silhouette inside the image.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Dict, List, Sequence

import cv2
import numpy as np
import trimesh

from .._temporary_files import write_text_atomically
from ..datasets.object_models import load_mesh, read_models_info
from .compose import SyntheticImage
from .objects import SynthObject

__all__ = [
    "DEPTH_SCALE",
    "DEFAULT_SPLIT",
    "write_models",
    "write_camera",
    "write_annotated_image",
    "make_scene_folders",
    "ImageWriter",
    "write_scene_json",
]

#: BOP ``depth_scale`` of the written depth PNGs: ``png value * DEPTH_SCALE`` = millimetres.
DEPTH_SCALE = 0.1
DEFAULT_SPLIT = "train_synt"

# chosen by writing these images every way: run-length coding is the fastest and smallest for
# RGB, zlib level 1 for depth, and 1-bit PNGs (read back as 0/255 by OpenCV, as bool by PIL) the
# fastest for masks
_PNG_RGB = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_RLE]
_PNG_DEPTH = [cv2.IMWRITE_PNG_COMPRESSION, 1]
_PNG_MASK = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_BILEVEL, 1]


def _png(path: Path, image: np.ndarray, params) -> None:
    if not cv2.imwrite(str(path), image, params):
        raise OSError(f"could not write {path}")


def write_models(out_dir: Path, objects: Sequence[SynthObject], *, replace: bool = False) -> Path:
    """Write ``models/obj_XXXXXX.ply`` (mm, vertex colours) and ``models/models_info.json``.

    Models already in the folder are kept: other splits of the dataset may show them. An
    object already there with the same geometry (vertices and faces) is left as it is; one
    with other geometry is refused unless ``replace``. Every object is checked before any file
    is written.

    Args:
        out_dir (Path): the dataset root.
        objects (Sequence[SynthObject]): the objects to write.
        replace (bool): replace the models of these ids when their geometry differs.

    Returns:
        Path: the models folder.

    Raises:
        ValueError: an object's id is in the folder with other geometry and ``replace`` is
            False, or the folder's ``models_info.json`` is malformed.
    """
    models_dir = Path(out_dir) / "models"
    info_path = models_dir / "models_info.json"
    info = {str(k): v for k, v in read_models_info(info_path).items()} if info_path.is_file() else {}
    meshes = {}
    for obj in objects:
        faces = np.asarray(obj.mesh.faces)
        colors = obj.appearance.vertex_colors(faces, len(obj.mesh.vertices))
        mesh_mm = trimesh.Trimesh(obj.mesh.vertices * 1000.0, faces, vertex_colors=colors, process=False)
        path = models_dir / f"obj_{obj.obj_id:06d}.ply"
        if str(obj.obj_id) in info and path.is_file():
            existing = load_mesh(path)
            same = existing.faces.shape == faces.shape and existing.vertices.shape == mesh_mm.vertices.shape
            same = same and bool((existing.faces == faces).all())
            same = same and np.allclose(existing.vertices, mesh_mm.vertices, rtol=0.0, atol=1e-3)
            if same:
                continue
            if not replace:
                raise ValueError(
                    f"object {obj.obj_id} ({obj.name}) differs from the model {path} already in the dataset, "
                    "which other splits may show: write into another --out, choose other --obj-ids, or pass "
                    "--overwrite to replace it"
                )
        meshes[path] = mesh_mm
        info[str(obj.obj_id)] = obj.models_info()
    models_dir.mkdir(parents=True, exist_ok=True)
    for path, mesh_mm in meshes.items():
        mesh_mm.export(path)
    merged = dict(sorted(info.items(), key=lambda item: int(item[0])))
    write_text_atomically(info_path, json.dumps(merged, indent=2), what="models_info.json")
    return models_dir


def write_camera(out_dir: Path, K: np.ndarray, width: int, height: int) -> None:
    """Write the dataset's nominal ``camera.json`` (BOP keys)."""
    camera = {
        "cx": float(K[0, 2]), "cy": float(K[1, 2]), "fx": float(K[0, 0]), "fy": float(K[1, 1]),
        "width": int(width), "height": int(height), "depth_scale": DEPTH_SCALE,
    }  # fmt: skip
    (Path(out_dir) / "camera.json").write_text(json.dumps(camera, indent=2))


def _bbox(mask: np.ndarray) -> List[int]:
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if len(rows) == 0:
        return [-1, -1, -1, -1]
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def _depth_png(depth: np.ndarray) -> np.ndarray:
    units = np.round(depth.astype(np.float64) * 1000.0 / DEPTH_SCALE)
    return np.clip(units, 0, np.iinfo(np.uint16).max).astype(np.uint16)


_FOLDERS = ("rgb", "depth", "mask", "mask_visib")


def write_annotated_image(
    scene_dir: Path,
    im_id: int,
    *,
    rgb: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    obj_ids: Sequence[int],
    rotations: np.ndarray,
    translations: np.ndarray,
    silhouettes: np.ndarray,
    visible: np.ndarray,
) -> Dict[str, object]:
    """Write one annotated RGB-D image into a BOP scene folder (its folders must exist).

    Args:
        scene_dir (Path): the scene folder, holding ``rgb/``, ``depth/``, ``mask/``, ``mask_visib/``.
        im_id (int): the image id.
        rgb (ndarray): ``[H, W, 3]`` uint8 RGB.
        depth (ndarray): ``[H, W]`` depth in metres, 0 where unmeasured.
        K (ndarray): ``[3, 3]`` intrinsics.
        obj_ids (Sequence[int]): the ``N`` annotated objects' ids.
        rotations (ndarray): ``[N, 3, 3]`` object-to-camera rotations.
        translations (ndarray): ``[N, 3]`` object-to-camera translations, metres.
        silhouettes (ndarray): ``[N, H, W]`` bool full (unoccluded) masks.
        visible (ndarray): ``[N, H, W]`` bool visible masks.

    Returns:
        dict: ``{"scene_id", "im_id", "scene_gt", "scene_camera", "scene_gt_info"}`` entries
        for :func:`write_scene_json` (``scene_camera`` has ``cam_K`` and ``depth_scale``).
    """
    name = f"{im_id:06d}"
    _png(scene_dir / "rgb" / f"{name}.png", np.ascontiguousarray(rgb[..., ::-1]), _PNG_RGB)
    _png(scene_dir / "depth" / f"{name}.png", _depth_png(depth), _PNG_DEPTH)
    gt, info = [], []
    for gt_index, obj_id in enumerate(obj_ids):
        silhouette, seen = silhouettes[gt_index], visible[gt_index]
        _png(scene_dir / "mask" / f"{name}_{gt_index:06d}.png", silhouette.astype(np.uint8) * 255, _PNG_MASK)
        _png(scene_dir / "mask_visib" / f"{name}_{gt_index:06d}.png", seen.astype(np.uint8) * 255, _PNG_MASK)
        gt.append(
            {
                "cam_R_m2c": [float(x) for x in rotations[gt_index].ravel()],
                "cam_t_m2c": [float(x) * 1000.0 for x in translations[gt_index]],
                "obj_id": int(obj_id),
            }
        )
        px_all, px_visib = int(silhouette.sum()), int(seen.sum())
        info.append(
            {
                "bbox_obj": _bbox(silhouette),
                "bbox_visib": _bbox(seen),
                "px_count_all": px_all,
                "px_count_valid": int((silhouette & (depth > 0)).sum()),
                "px_count_visib": px_visib,
                "visib_fract": min(px_visib / px_all, 1.0) if px_all else 0.0,
            }
        )
    camera = {"cam_K": [float(x) for x in np.asarray(K).ravel()], "depth_scale": DEPTH_SCALE}
    return {"scene_id": int(scene_dir.name), "im_id": im_id, "scene_gt": gt, "scene_camera": camera,
            "scene_gt_info": info}  # fmt: skip


def make_scene_folders(scene_dir: Path, extra: Sequence[str] = ()) -> None:
    """Create a BOP scene folder's image folders (``rgb``, ``depth``, ``mask``, ``mask_visib`` and ``extra``)."""
    for folder in (*_FOLDERS, *extra):
        (scene_dir / folder).mkdir(parents=True, exist_ok=True)


class ImageWriter:
    """Write images into ``<split_dir>/SSSSSS/`` and return their JSON entries.

    Args:
        split_dir (Path): the split folder, e.g. ``<out>/train_synt``.
        images_per_scene (int): images per scene folder.
        save_clean_depth (bool): also write ``depth_clean/``.
        save_obj_coords (bool): also write ``obj_coords/IIIIII.npz``.
    """

    def __init__(self, split_dir: Path, *, images_per_scene: int, save_clean_depth: bool, save_obj_coords: bool):
        self.split_dir = Path(split_dir)
        self.images_per_scene = images_per_scene
        self.save_clean_depth = save_clean_depth
        self.save_obj_coords = save_obj_coords
        self._created = set()  # scene ids whose folders exist

    def location(self, index: int):
        """``(scene_id, im_id)`` of the ``index``-th image."""
        return divmod(index, self.images_per_scene)

    def write(self, index: int, image: SyntheticImage) -> Dict[str, object]:
        """Write image ``index``'s files; return ``{"scene_id", "im_id", "scene_gt", "scene_camera", "scene_gt_info"}``."""
        scene_id, im_id = self.location(index)
        scene_dir = self.split_dir / f"{scene_id:06d}"
        if scene_id not in self._created:
            make_scene_folders(scene_dir, ["depth_clean"] * self.save_clean_depth + ["obj_coords"] * self.save_obj_coords)
            self._created.add(scene_id)
        name = f"{im_id:06d}"
        if self.save_clean_depth:
            _png(scene_dir / "depth_clean" / f"{name}.png", _depth_png(image.depth_clean), _PNG_DEPTH)
        render, scene = image.render, image.scene
        if self.save_obj_coords:
            np.savez_compressed(
                scene_dir / "obj_coords" / f"{name}.npz", obj_coords=render.obj_coords, gt_index=render.instance
            )
        visible = render.instance[None] == np.arange(len(scene.obj_ids), dtype=render.instance.dtype)[:, None, None]
        entry = write_annotated_image(
            scene_dir, im_id, rgb=image.rgb, depth=image.depth, K=scene.K, obj_ids=scene.obj_ids,
            rotations=scene.rotations, translations=scene.translations, silhouettes=render.silhouettes,
            visible=visible,
        )  # fmt: skip
        R_wc, t_wc = scene.world_to_camera[:3, :3], scene.world_to_camera[:3, 3]
        entry["scene_camera"].update(
            {"cam_R_w2c": [float(x) for x in R_wc.ravel()], "cam_t_w2c": [float(x) * 1000.0 for x in t_wc]}
        )
        return entry


def write_scene_json(scene_dir: Path, entries: Sequence[Dict[str, object]]) -> None:
    """Write one scene's ``scene_gt.json``, ``scene_camera.json``, ``scene_gt_info.json`` from
    :meth:`ImageWriter.write` entries (keys are the image ids, in order)."""
    entries = sorted(entries, key=lambda e: e["im_id"])
    for key in ("scene_gt", "scene_camera", "scene_gt_info"):
        content = {str(e["im_id"]): e[key] for e in entries}
        (Path(scene_dir) / f"{key}.json").write_text(json.dumps(content, indent=1))
