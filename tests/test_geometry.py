"""The functional geometry core: intrinsics checks, (inverse) projection, normals, quaternions."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import Primitive, random_intrinsics, random_rotation, render
from hypothesis import given, settings
from hypothesis import strategies as st
from torchvision.transforms.v2 import functional as F

import uni6d_tv.transforms  # noqa: F401 - registers the frame kernels used by the flip tests
from uni6d_tv.frame import encode_rgbd, frame_points
from uni6d_tv.geometry import (
    backproject,
    check_intrinsics,
    depth_normals,
    pixel_grid,
    project,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
    transform_points,
)

sizes = st.tuples(st.integers(24, 72), st.integers(24, 96))


def _angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Angles between unit vectors ``[3, ...]``."""
    return torch.rad2deg(torch.acos((a * b).sum(0).clamp(-1, 1)))


# --- intrinsics, pixels, projection ---------------------------------------------------------------


@pytest.mark.parametrize(
    "K, message",
    [
        (torch.eye(3)[:2], "3x3"),
        (torch.eye(4), "3x3"),
        (torch.tensor([[0.0, 0, 1], [0, 1, 1], [0, 0, 1]]), "positive focal"),
        (torch.tensor([[100.0, 0, 1], [0, -5, 1], [0, 0, 1]]), "positive focal"),
        (torch.tensor([[100.0, 0, 1], [0, 100, 1], [0, 1, 1]]), "last row"),
        (torch.tensor([[math.nan, 0, 1], [0, 100, 1], [0, 0, 1]]), "finite"),
    ],
)
def test_check_intrinsics_rejects_bad_K(K, message):
    with pytest.raises(ValueError, match=message):
        check_intrinsics(K)


def test_pixel_grid_puts_centres_on_integers():
    u, v = pixel_grid(3, 4)
    assert u.shape == v.shape == (3, 4)
    assert u[0].tolist() == [0, 1, 2, 3] and v[:, 0].tolist() == [0, 1, 2]
    assert (u[:, 1] == 1).all() and (v[2] == 2).all()


@settings(max_examples=25, deadline=None)
@given(size=sizes, seed=st.integers(0, 2**16), skew=st.floats(-5, 5))
def test_backproject_inverts_project(size, seed, skew):
    height, width = size
    g = torch.Generator().manual_seed(seed)
    K = random_intrinsics(height, width, g)
    K[0, 1] = skew
    u, v = pixel_grid(height, width, dtype=torch.float64)
    depth = 0.3 + 2 * torch.rand(height, width, generator=g, dtype=torch.float64)
    points = backproject(depth, u, v, K)
    assert points.shape == (3, height, width)
    assert torch.allclose(points[2], depth)
    uv = project(points.flatten(1).T, K)
    assert torch.allclose(uv, torch.stack((u, v)).flatten(1).T, atol=1e-9)


def test_backproject_paper_formula_and_missing_depth():
    K = torch.tensor([[500.0, 0, 320], [0, 400, 240], [0, 0, 1]], dtype=torch.float64)
    depth = torch.tensor([[2.0, 0.0]], dtype=torch.float64)
    u, v = torch.tensor([[100.0, 7.0]], dtype=torch.float64), torch.tensor([[50.0, 9.0]], dtype=torch.float64)
    points = backproject(depth, u, v, K)
    expected = torch.tensor([(100 - 320) * 2 / 500, (50 - 240) * 2 / 400, 2.0], dtype=torch.float64)
    assert torch.allclose(points[:, 0, 0], expected)
    assert torch.all(points[:, 0, 1] == 0), "missing depth is the point (0, 0, 0)"


def test_transform_points_applies_object_to_camera_pose():
    g = torch.Generator().manual_seed(0)
    R, t = random_rotation(g), torch.tensor([0.1, -0.2, 0.9], dtype=torch.float64)
    points = torch.randn(5, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(transform_points(R, t, points), (R @ points.T).T + t)


# --- normals ----------------------------------------------------------------------------------------


def _plane_frame(height, width, seed):
    g = torch.Generator().manual_seed(seed)
    K = random_intrinsics(height, width, g)
    normal = torch.randn(3, generator=g, dtype=torch.float64) * torch.tensor([0.4, 0.4, 0.0], dtype=torch.float64)
    # keep the plane in front of every pixel (n . ray >= 1/2 of n_z): a tilt as steep as the
    # widest ray leaves part of the image with no depth, whose normals are rightly zero
    slopes = [max(abs(c), abs(size - 1 - c)) / f for c, f, size in ((K[0, 2], K[0, 0], width), (K[1, 2], K[1, 1], height))]
    limit = 0.5 / (slopes[0] + slopes[1])
    normal[:2] = normal[:2].clamp(-limit, limit)
    normal[2] = 1.0
    normal = normal / normal.norm()
    depth, _, _ = render(height, width, K, [], plane=(normal, 1.2))
    return encode_rgbd(torch.zeros(3, height, width), depth.to(torch.float32), K), normal


@settings(max_examples=20, deadline=None)
@given(size=sizes, seed=st.integers(0, 2**16))
def test_normals_of_a_plane_match_the_analytic_normal(size, seed):
    frame, normal = _plane_frame(*size, seed)
    normals = depth_normals(frame_points(frame.as_subclass(torch.Tensor)).double())
    interior = normals[:, 1:-1, 1:-1].flatten(1)
    # the plane n . x = 1.2 lies on the +n side, so the camera-facing normal is -n
    angles = _angle_deg(interior, -normal[:, None])
    assert angles.max() < 0.05
    assert torch.all(normals[:, 0] == 0) and torch.all(normals[:, :, -1] == 0), "border pixels lack a neighbour"


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16))
def test_normals_of_a_sphere_match_the_analytic_normals(seed):
    height, width = 64, 80
    g = torch.Generator().manual_seed(seed)
    K = random_intrinsics(height, width, g)
    centre = torch.tensor([0.05 * (torch.rand((), generator=g) - 0.5), 0.0, 0.8], dtype=torch.float64)
    radius = float(0.8 * 20 / K[0, 0])  # about 20 px
    sphere = Primitive("sphere", (radius,), torch.eye(3, dtype=torch.float64), centre, 1)
    depth, labels, coords = render(height, width, K, [sphere])
    frame = encode_rgbd(torch.zeros(3, height, width), depth.to(torch.float32), K)
    normals = depth_normals(frame_points(frame.as_subclass(torch.Tensor)).double())
    analytic = coords / radius  # outward unit normals, object frame = camera frame here
    points = frame_points(frame.as_subclass(torch.Tensor)).double()
    view = -points / points.norm(dim=0).clamp_min(1e-9)
    facing = (analytic * view).sum(0) > math.cos(math.radians(60))  # away from the grazing rim
    defined = normals.norm(dim=0) > 0
    assert (facing & defined).sum() > 100
    assert _angle_deg(normals, analytic)[facing & defined].max() < 1.5
    assert torch.all(normals[:, labels == 0] == 0), "no normal where depth is missing"


def test_normals_are_zero_not_nan_where_depth_is_missing():
    points = torch.zeros(2, 3, 8, 9)
    points[0, :, 2:6, 2:7] = torch.tensor([0.0, 0.0, 1.0])[:, None, None]  # a flat patch
    points[0, 0, 2:6, 2:7] += torch.arange(5.0) * 0.01
    points[0, 1, 2:6, 2:7] += torch.arange(4.0)[:, None] * 0.01
    normals = depth_normals(points)
    assert torch.isfinite(normals).all()
    assert torch.all(normals[1] == 0)
    assert torch.all(normals[0, :, :3] == 0) and torch.all(normals[0, :, 5:] == 0), "holes and their neighbours"
    assert torch.allclose(normals[0, :, 3:5, 3:6], torch.tensor([0.0, 0.0, -1.0])[:, None, None].expand(3, 2, 3))


def test_normals_cross_product_equals_torch_linalg_cross():
    """The written-out cross product of depth_normals is torch.linalg.cross's within float rounding."""
    g = torch.Generator().manual_seed(5)
    points = torch.rand(2, 3, 30, 40, generator=g) + torch.tensor([0.0, 0.0, 0.5])[:, None, None]
    padded = torch.nn.functional.pad(points, (1, 1, 1, 1))
    d_u = padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]
    d_v = padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]
    normal = torch.linalg.cross(d_u, d_v, dim=-3)
    normal = torch.where((normal * points).sum(dim=-3, keepdim=True) > 0, -normal, normal)
    norm = normal.norm(dim=-3, keepdim=True)
    interior = torch.zeros(30, 40, dtype=torch.bool)
    interior[1:-1, 1:-1] = True  # border pixels have a missing neighbour: zero normals
    expected = torch.where(interior, normal / norm, torch.zeros_like(normal))
    torch.testing.assert_close(depth_normals(points), expected, rtol=1e-5, atol=1e-5)


def _normals_with_where(points, eps=1e-12):
    """depth_normals as first written: torch.where for the flip and the zeroing, float validity products."""
    valid = points[..., 2, :, :] > 0
    padded = torch.nn.functional.pad(points, (1, 1, 1, 1))
    valid_padded = torch.nn.functional.pad(valid.to(points.dtype), (1, 1, 1, 1))
    d_u = padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]
    d_v = padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]
    (ux, uy, uz), (vx, vy, vz) = d_u.unbind(-3), d_v.unbind(-3)
    normal = torch.stack((uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx), dim=-3)
    normal = torch.where((normal * points).sum(dim=-3, keepdim=True) > 0, -normal, normal)
    norm_sq = (normal * normal).sum(dim=-3, keepdim=True)
    neighbours = (
        valid_padded[..., 1:-1, 2:] * valid_padded[..., 1:-1, :-2] * valid_padded[..., 2:, 1:-1]
        * valid_padded[..., :-2, 1:-1] * valid.to(points.dtype)
    )[..., None, :, :]  # fmt: skip
    ok = (norm_sq > eps) & (neighbours > 0)
    return torch.where(ok, normal * torch.rsqrt(norm_sq.clamp_min(eps)), torch.zeros_like(normal))


def test_normals_equal_the_torch_where_formulation_bit_for_bit():
    """The flip and the zeroing as plane products and an in-place fill give the very same bits."""
    g = torch.Generator().manual_seed(7)
    points = torch.rand(2, 3, 30, 40, generator=g) - 0.5
    points[:, 2] += 1.0
    points[:, 2][torch.rand(2, 30, 40, generator=g) < 0.1] = 0.0  # holes
    points[1, :, 10:14, 10:20] = points[1, :, 10:11, 10:11]  # a degenerate (constant) patch
    points[0, :2, 20:22, 5:8] = float("nan")  # NaN x, y at missing depth stay zero normals
    points[0, 2, 20:22, 5:8] = 0.0
    expected = _normals_with_where(points)
    normals = depth_normals(points)
    assert torch.equal(normals.view(torch.int32), expected.view(torch.int32))
    assert torch.isfinite(normals).all()


@pytest.mark.parametrize("flip", [F.horizontal_flip, F.vertical_flip], ids=["hflip", "vflip"])
def test_normals_survive_flips_as_the_same_physical_normals(flip):
    g = torch.Generator().manual_seed(3)
    height, width = 48, 64
    K = random_intrinsics(height, width, g)
    objects = [
        Primitive("sphere", (0.08,), random_rotation(g), torch.tensor([-0.1, 0.0, 0.9], dtype=torch.float64), 1),
        Primitive("cuboid", (0.06, 0.05, 0.04), random_rotation(g), torch.tensor([0.12, 0.02, 1.0]).double(), 2),
    ]
    normal = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)
    depth, _, _ = render(height, width, K, objects, plane=(normal / normal.norm(), 1.5))
    frame = encode_rgbd(torch.zeros(3, height, width), depth.to(torch.float32), K)
    before = depth_normals(frame_points(frame.as_subclass(torch.Tensor)))
    flipped = flip(frame)
    after = depth_normals(frame_points(flipped.as_subclass(torch.Tensor)))
    assert (after.norm(dim=0) > 0).sum() > 0.8 * height * width
    assert torch.allclose(after, flip(before), atol=1e-5), "a flip changed the physical normals"


# --- quaternions ---------------------------------------------------------------------------------------

quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(x * x for x in q) > 1e-3)


@settings(max_examples=50, deadline=None)
@given(q=quaternions)
def test_quaternion_rotation_round_trip(q):
    q = torch.tensor(q, dtype=torch.float64)
    q = q / q.norm()
    R = quaternion_to_rotation_matrix(q)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    assert torch.isclose(torch.linalg.det(R), torch.tensor(1.0, dtype=torch.float64))
    back = rotation_matrix_to_quaternion(R)
    assert back[0] >= 0, "canonical quaternions have w >= 0"
    assert torch.allclose(back, q if q[0] >= 0 else -q, atol=1e-9) or abs(float(q[0])) < 1e-9
    assert torch.allclose(quaternion_to_rotation_matrix(back), R, atol=1e-12)


def test_quaternion_order_is_w_x_y_z():
    half = math.sqrt(0.5)
    R = quaternion_to_rotation_matrix(torch.tensor([half, 0.0, 0.0, half], dtype=torch.float64))
    expected = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    assert torch.allclose(R, expected, atol=1e-12), "(cos 45, 0, 0, sin 45) is +90 deg about z"
    assert torch.allclose(quaternion_to_rotation_matrix(torch.tensor([1.0, 0, 0, 0])), torch.eye(3))


def test_quaternions_batched_and_near_half_turns():
    g = torch.Generator().manual_seed(0)
    R = torch.stack([random_rotation(g) for _ in range(6)])
    R[0] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))  # 180 deg about x: w = 0
    q = rotation_matrix_to_quaternion(R.reshape(2, 3, 3, 3))
    assert q.shape == (2, 3, 4)
    assert torch.allclose(quaternion_to_rotation_matrix(q).reshape(6, 3, 3), R, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(w, x, y, z\)"):
        quaternion_to_rotation_matrix(torch.zeros(3))
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 3\]"):
        rotation_matrix_to_quaternion(torch.zeros(3, 4))
