"""Shared test helpers: analytic RGB-D scenes with exact labels, and sample-consistency checks.

``make_scene`` renders spheres and cuboids in front of a tilted background plane by exact
ray intersection, for a random K, and returns a Uni6D ``(frame, target)`` sample whose every
label is known analytically. The ``assert_*`` helpers check a (transformed) sample against
that ground truth; import them with ``from conftest import make_scene, ...``. ``FEW_PROPOSALS``
holds the detector settings that keep the tests' small models fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import pytest
import torch
from torch import Tensor
from torchvision import tv_tensors

import uni6d_tv.transforms  # noqa: F401 - registers the kernels
from uni6d_tv.frame import FRAME_LAYOUT, encode_rgbd
from uni6d_tv.geometry import backproject, pixel_grid, quaternion_to_rotation_matrix
from uni6d_tv.tv_tensors import ObjectCoordinates, RGBDFrame

# Test tensors are tiny: intra-op threads cost more than they give, and on a shared 2-core
# machine they make the suite several times slower.
torch.set_num_threads(1)

L = FRAME_LAYOUT

# Few proposals and sampled RoIs for the tests' small detectors: the defaults (2000 proposals,
# 512 RoIs) would cost most of their CPU time.
FEW_PROPOSALS = dict(
    rpn_pre_nms_top_n_train=100,
    rpn_post_nms_top_n_train=50,
    rpn_pre_nms_top_n_test=100,
    rpn_post_nms_top_n_test=50,
    box_batch_size_per_image=16,
)


@dataclass
class Primitive:
    """An analytic object: ``kind`` "sphere" (``size`` = radius) or "cuboid" (``size`` = half extents)."""

    kind: str
    size: Tuple[float, ...]
    R: Tensor  # [3, 3] float64, object -> camera
    t: Tensor  # [3] float64, metres
    label: int


@dataclass
class Scene:
    """A rendered analytic scene: the Uni6D sample plus the ground truth it came from."""

    frame: RGBDFrame
    target: Dict[str, Tensor]
    K: Tensor  # [3, 3] float64
    depth: Tensor  # [H, W] float64, exact z-depth (0 where there is no surface or a hole)
    label_map: Tensor  # [H, W] int64, the label seen at each pixel (0 = background)
    objects: List[Primitive] = field(default_factory=list)

    @property
    def poses(self) -> Dict[int, Tuple[Tensor, Tensor]]:
        return {o.label: (o.R, o.t) for o in self.objects}


def random_intrinsics(height: int, width: int, generator: torch.Generator) -> Tensor:
    """A plausible pinhole K (float64) with focal ~ image width and a principal point near the centre."""
    r = torch.rand(4, generator=generator, dtype=torch.float64)
    fx = width * (0.8 + 0.7 * r[0])
    fy = fx * (0.9 + 0.2 * r[1])
    cx = (width - 1) / 2 + width * 0.1 * (r[2] - 0.5)
    cy = (height - 1) / 2 + height * 0.1 * (r[3] - 0.5)
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


def random_rotation(generator: torch.Generator) -> Tensor:
    return quaternion_to_rotation_matrix(torch.randn(4, generator=generator, dtype=torch.float64))


def pixel_rays(height: int, width: int, K: Tensor) -> Tensor:
    """``[3, H, W]`` float64 ray directions with z = 1, so a hit at ray parameter s has depth s."""
    u, v = pixel_grid(height, width, dtype=torch.float64)
    return backproject(torch.ones_like(u), u, v, K)


def intersect(primitive: Primitive, rays: Tensor) -> Tuple[Tensor, Tensor]:
    """Nearest positive hit of camera rays ``[3, H, W]`` (from the origin) with a primitive.

    Returns:
        tuple[Tensor, Tensor]: depth ``[H, W]`` (inf where missed) and the object-frame hit
        points ``[3, H, W]``.
    """
    origin = -(primitive.R.T @ primitive.t)  # camera centre in the object frame
    direction = (primitive.R.T @ rays.flatten(1)).reshape(rays.shape)
    o = origin[:, None, None]
    if primitive.kind == "sphere":
        (radius,) = primitive.size
        a = (direction * direction).sum(0)
        b = 2 * (direction * o).sum(0)
        c = (o * o).sum() - radius**2
        disc = b * b - 4 * a * c
        s = (-b - disc.clamp_min(0).sqrt()) / (2 * a)
        hit = (disc > 0) & (s > 0)
    elif primitive.kind == "cuboid":
        half = torch.tensor(primitive.size, dtype=torch.float64)[:, None, None]
        t0, t1 = (-half - o) / direction, (half - o) / direction
        near = torch.minimum(t0, t1).amax(0)
        far = torch.maximum(t0, t1).amin(0)
        s = near
        hit = (near <= far) & (near > 0)
    else:
        raise ValueError(f"unknown primitive {primitive.kind}")
    depth = torch.where(hit, s, torch.full_like(s, math.inf))
    points = o + direction * torch.where(hit, s, torch.zeros_like(s))
    return depth, points


def render(
    height: int,
    width: int,
    K: Tensor,
    objects: Sequence[Primitive],
    *,
    plane: Optional[Tuple[Tensor, float]] = None,
) -> Tuple[Tensor, Tensor, Tensor]:
    """Z-buffer the primitives (and an optional background plane ``n . x = h``).

    Returns:
        tuple: depth ``[H, W]`` float64 (0 where nothing is hit), label map ``[H, W]`` int64,
        object coordinates ``[3, H, W]`` float64 (0 off the objects).
    """
    rays = pixel_rays(height, width, K)
    depth = torch.full((height, width), math.inf, dtype=torch.float64)
    if plane is not None:
        normal, offset = plane
        s = offset / (normal[:, None, None] * rays).sum(0)
        depth = torch.where(s > 0, s, depth)
    labels = torch.zeros(height, width, dtype=torch.int64)
    coords = torch.zeros(3, height, width, dtype=torch.float64)
    for obj in objects:
        d, points = intersect(obj, rays)
        closer = d < depth
        depth = torch.where(closer, d, depth)
        labels = torch.where(closer, torch.full_like(labels, obj.label), labels)
        coords = torch.where(closer, points, coords)
    depth = torch.where(torch.isfinite(depth), depth, torch.zeros_like(depth))
    return depth, labels, coords


def _random_objects(height: int, width: int, K: Tensor, num_objects: int, g: torch.Generator) -> List[Primitive]:
    """``num_objects`` spheres and cuboids with distinct labels, spread across the image."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    label_ids = (torch.randperm(20, generator=g)[:num_objects] + 1).tolist()
    objects = []
    for i, label in enumerate(label_ids):
        z = 0.6 + 0.6 * torch.rand((), generator=g, dtype=torch.float64)
        # centres spread left to right so the objects do not hide each other
        u_c = width * (i + 0.5 + 0.3 * (torch.rand((), generator=g, dtype=torch.float64) - 0.5)) / num_objects
        v_c = height * (0.5 + 0.3 * (torch.rand((), generator=g, dtype=torch.float64) - 0.5))
        t = torch.stack(((u_c - cx) * z / fx, (v_c - cy) * z / fy, z))
        extent = z * min(height, width / num_objects) * (0.18 + 0.1 * torch.rand((), generator=g)) / fx
        if torch.rand((), generator=g) < 0.5:
            objects.append(Primitive("sphere", (float(extent),), random_rotation(g), t, label))
        else:
            half = (extent * (0.6 + 0.4 * torch.rand(3, generator=g, dtype=torch.float64))).tolist()
            objects.append(Primitive("cuboid", tuple(half), random_rotation(g), t, label))
    return objects


def make_scene(
    height: int = 64,
    width: int = 80,
    *,
    seed: int = 0,
    num_objects: int = 2,
    hole_fraction: float = 0.02,
    K: Optional[Tensor] = None,
    objects: Optional[Sequence[Primitive]] = None,
    plane: Optional[Tuple[Tensor, float]] = None,
) -> Scene:
    """A random analytic scene as a Uni6D sample.

    Objects (spheres and randomly rotated cuboids, 0.6-1.2 m away) are laid out across the
    image so each is visible; a tilted plane ~1.5 m away fills the background. RGB is
    ``(u / (W-1), v / (H-1), 1)``: red and green tell where a pixel came from, and a blue
    below 1 shows that interpolation blended in a fill value. ``hole_fraction`` of the pixels
    lose their depth, as sensor dropouts do.

    Args:
        objects (Sequence[Primitive], optional): these objects (distinct labels) instead of
            ``num_objects`` random ones.
        plane (tuple[Tensor, float], optional): the background plane ``n . x = h``, a unit
            normal ``[3]`` float64 and ``h`` in metres, instead of the random tilted one.

    Returns:
        Scene: the sample (``frame``, ``target`` with boxes, labels, masks, obj_coords,
        rotations, translations, area, iscrowd, image_id) and its ground truth.
    """
    g = torch.Generator().manual_seed(seed)
    K = random_intrinsics(height, width, g) if K is None else K.to(torch.float64)
    objects = _random_objects(height, width, K, num_objects, g) if objects is None else list(objects)
    if plane is None:
        tilt = [0.3 * (torch.rand((), generator=g) - 0.5) for _ in range(2)]
        normal = torch.tensor([*tilt, 1.0])
        plane = (normal.to(torch.float64) / normal.norm(), 1.5)
    depth, label_map, coords = render(height, width, K, objects, plane=plane)

    holes = torch.rand(height, width, generator=g) < hole_fraction
    depth = torch.where(holes, torch.zeros_like(depth), depth)
    u, v = pixel_grid(height, width, dtype=torch.float32)
    rgb = torch.stack((u / (width - 1), v / (height - 1), torch.ones_like(u)))
    frame = encode_rgbd(rgb, depth.to(torch.float32), K)

    masks = torch.stack([label_map == obj.label for obj in objects]).to(torch.uint8)
    boxes = []
    for mask in masks.bool():
        rows, cols = mask.any(1).nonzero()[:, 0], mask.any(0).nonzero()[:, 0]
        boxes.append([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1])
    target = {
        "boxes": tv_tensors.BoundingBoxes(
            torch.tensor(boxes, dtype=torch.float32), format="XYXY", canvas_size=(height, width)
        ),
        "labels": torch.tensor([o.label for o in objects], dtype=torch.int64),
        "masks": tv_tensors.Mask(masks),
        "obj_coords": ObjectCoordinates(coords.to(torch.float32)),
        "rotations": torch.stack([o.R for o in objects]).to(torch.float32),
        "translations": torch.stack([o.t for o in objects]).to(torch.float32),
        "area": masks.flatten(1).sum(1).to(torch.float32),
        "iscrowd": torch.zeros(len(objects), dtype=torch.int64),
        "image_id": seed,
    }
    return Scene(frame=frame, target=target, K=K, depth=depth, label_map=label_map, objects=objects)


# --- checks -----------------------------------------------------------------------------------


def _plain(x: Tensor) -> Tensor:
    return x.as_subclass(Tensor)


def label_image(target: Dict[str, Tensor]) -> Tensor:
    """``[H, W]`` int64: each pixel's instance label from the visible masks (0 = background)."""
    masks = _plain(target["masks"]).bool()
    labels = target["labels"][:, None, None]
    return (masks * labels).amax(0) if len(masks) else torch.zeros(masks.shape[-2:], dtype=torch.int64)


def assert_projection_invariant(frame: Tensor, target: Dict[str, Tensor], K: Tensor, tol: float = 1e-4) -> int:
    """Back-projecting every valid pixel's (d, u, v) with the ORIGINAL K gives ``R @ abc + t``.

    Valid: depth > 0 and inside the instance's mask. Also checks the frame's own x, y channels.

    Returns:
        int: the number of pixels checked.
    """
    plain = _plain(frame).to(torch.float64)
    depth, u, v = plain[L.depth], plain[L.uv.start], plain[L.uv.start + 1]
    points = backproject(depth, u, v, K)
    frame_points = torch.stack((plain[L.xy.start], plain[L.xy.start + 1], depth))
    abc = _plain(target["obj_coords"]).to(torch.float64)
    checked = 0
    for mask, R, t in zip(_plain(target["masks"]).bool(), target["rotations"], target["translations"]):
        valid = mask & (depth > 0)
        expected = (R.to(torch.float64) @ abc.flatten(1)).reshape(abc.shape) + t.to(torch.float64)[:, None, None]
        for name, got in (("backprojected (d, u, v)", points), ("frame (x, y, depth)", frame_points)):
            err = (got - expected).norm(dim=0)[valid]
            assert err.numel() == 0 or err.max() <= tol, f"{name} is {err.max():.3g} m from R abc + t"
        checked += int(valid.sum())
    return checked


def assert_sample_consistent(
    frame: Tensor,
    target: Dict[str, Tensor],
    poses: Dict[int, Tuple[Tensor, Tensor]],
    *,
    box_tol: float = 2.0,
    exact_boxes: bool = True,
) -> None:
    """Types, sizes, instance alignment, masks vs object coordinates, and boxes vs masks.

    Args:
        poses: the scene's label -> (R, t), to check that rotations/translations follow labels.
        box_tol: pixels a box may differ from its mask's pixel-edge bbox; nearest downsampling
            can skip a silhouette's extreme pixel (a cuboid's corner), hence 2 by default.
        exact_boxes: boxes equal the mask bbox (axis-aligned moves); otherwise they only contain
            it (rotations and perspective enlarge boxes).
    """
    assert isinstance(frame, RGBDFrame), type(frame)
    assert isinstance(target["boxes"], tv_tensors.BoundingBoxes), type(target["boxes"])
    assert isinstance(target["masks"], tv_tensors.Mask), type(target["masks"])
    assert isinstance(target["obj_coords"], ObjectCoordinates), type(target["obj_coords"])
    size = tuple(frame.shape[-2:])
    assert tuple(target["boxes"].canvas_size) == size
    assert tuple(target["masks"].shape[-2:]) == size
    assert tuple(target["obj_coords"].shape[-2:]) == size
    n = target["boxes"].shape[0]
    for key in ("masks", "labels", "rotations", "translations", "area", "iscrowd"):
        assert target[key].shape[0] == n, f"{key} has {target[key].shape[0]} rows for {n} boxes"
    for label, R, t in zip(target["labels"].tolist(), target["rotations"], target["translations"]):
        R_true, t_true = poses[label]
        assert torch.allclose(R.double(), R_true, atol=1e-6) and torch.allclose(t.double(), t_true, atol=1e-6), (
            f"the pose of label {label} is not its instance's"
        )

    plain = _plain(frame)
    u, v = plain[L.uv.start], plain[L.uv.start + 1]
    assert torch.equal(u, u.round()) and torch.equal(v, v.round()), "u, v were blended, not resampled nearest"

    masks = _plain(target["masks"]).bool()
    if n:
        assert int(masks.sum(0).max()) <= 1, "visible masks overlap"
    union = masks.any(0) if n else torch.zeros(size, dtype=torch.bool)
    on_coords = _plain(target["obj_coords"]).ne(0).any(0)
    assert torch.equal(union, on_coords), (
        f"{int((union & ~on_coords).sum())} mask pixels without obj_coords, "
        f"{int((on_coords & ~union).sum())} obj_coords pixels outside the masks"
    )
    boxes = _plain(target["boxes"])
    for mask, box in zip(masks, boxes):
        assert mask.any(), "an instance with an empty mask was kept"
        rows, cols = mask.any(1).nonzero()[:, 0], mask.any(0).nonzero()[:, 0]
        mask_box = torch.tensor([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], dtype=boxes.dtype)
        if exact_boxes:
            assert (mask_box - box).abs().max() <= box_tol, f"box {box.tolist()} vs mask bbox {mask_box.tolist()}"
        else:
            assert (box[:2] <= mask_box[:2] + box_tol).all() and (box[2:] >= mask_box[2:] - box_tol).all(), (
                f"box {box.tolist()} does not contain mask bbox {mask_box.tolist()}"
            )


def assert_pixels_measured(scene: Scene, frame: Tensor, target: Dict[str, Tensor]) -> int:
    """Every pixel with depth holds a real measured pixel of the original: its (d, u, v, x, y),
    object coordinates and instance label are those of the original pixel (v, u).

    Returns:
        int: the number of pixels with depth.
    """
    original = _plain(scene.frame)
    plain = _plain(frame)
    height, width = original.shape[-2:]
    measured = plain[L.depth] > 0
    u = plain[L.uv.start][measured].long()
    v = plain[L.uv.start + 1][measured].long()
    assert ((u >= 0) & (u < width) & (v >= 0) & (v < height)).all(), "u, v outside the original image"
    source_geometry = original[L.geometry][:, v, u]
    assert torch.equal(plain[L.geometry][:, measured], source_geometry), "geometry is not a copy of a measured pixel"
    source_coords = _plain(scene.target["obj_coords"])[:, v, u]
    labels_now = label_image(target)[measured]
    labels_then = scene.label_map[v, u]
    kept = torch.isin(labels_then, target["labels"]) | (labels_now > 0)
    assert torch.equal(labels_now[kept], labels_then[kept]), "a pixel's instance changed"
    coords_now = _plain(target["obj_coords"])[:, measured]
    assert torch.equal(coords_now[:, kept], source_coords[:, kept]), "obj_coords did not move with the geometry"
    return int(measured.sum())


def assert_rgb_follows_geometry(scene: Scene, frame: Tensor, steps: int = 1) -> None:
    """RGB moved with the pixels: red and green still encode each pixel's original (u, v).

    RGB is interpolated while geometry is nearest, so after each of ``steps`` resampling steps
    they may disagree by about a source pixel (more where the image was shrunk). Pixels whose
    interpolation blended in a fill value (padding, rotated-in corners, the zero padding that
    grid sampling sees beyond a border) are recognised by a blue channel below 1 and skipped.
    """
    plain = _plain(frame).to(torch.float64)
    height, width = scene.frame.shape[-2:]
    u, v = plain[L.uv.start], plain[L.uv.start + 1]
    outside = (plain[L.depth] == 0) & (u == 0) & (v == 0)
    inside = ~outside
    # local footprint: how many original pixels one output pixel spans, between image pixels
    spacing = torch.zeros_like(u)
    for c in (u, v):
        dx = (c[:, 1:] - c[:, :-1]).abs() * (inside[:, 1:] & inside[:, :-1])
        dy = (c[1:] - c[:-1]).abs() * (inside[1:] & inside[:-1])
        spacing[:, 1:] = torch.maximum(spacing[:, 1:], dx)
        spacing[:, :-1] = torch.maximum(spacing[:, :-1], dx)
        spacing[1:] = torch.maximum(spacing[1:], dy)
        spacing[:-1] = torch.maximum(spacing[:-1], dy)
    unblended = inside & (plain[2] > 0.999)
    err = torch.maximum((plain[0] * (width - 1) - u).abs(), (plain[1] * (height - 1) - v).abs())[unblended]
    tol = (steps * (1.5 + spacing))[unblended]
    assert unblended.any(), "no unblended pixel to compare"
    assert (err <= tol).all(), f"RGB is {float((err - tol).max()):.3g} px beyond tolerance from its pixel's (u, v)"


@pytest.fixture
def scene() -> Scene:
    return make_scene(64, 80, seed=0)
