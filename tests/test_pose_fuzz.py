"""Randomised hostile input (hypothesis) for the pose functions: random shapes, dtypes, NaN and
inf points, zero, tiny and huge weights, random starting rotations and depth maps.

Every call must end in a clear ``ValueError`` / ``TypeError``, or in poses of which every row
marked valid is finite and a proper rotation. Never another exception, a NaN or an improper
rotation marked valid.
"""

import math

import pytest
import torch
from hypothesis import given, settings, strategies as st

from uni6d_tv.geometry import quaternion_to_rotation_matrix
from uni6d_tv.pose import fit_rigid, fit_rigid_irls, fit_rigid_ransac, icp, refine_on_depth

SPECIAL = [math.nan, math.inf, -math.inf, 0.0, 1e-14, 1e6]


def assert_valid_rows_are_poses(fit) -> None:
    valid = fit.valid
    R, t = fit.rotations[valid].double(), fit.translations[valid].double()
    assert torch.isfinite(R).all() and torch.isfinite(t).all(), "a row marked valid is not finite"
    if R.shape[0]:
        identity = torch.eye(3, dtype=R.dtype).expand_as(R)
        assert torch.allclose(R @ R.transpose(1, 2), identity, atol=1e-4), "a valid rotation is not orthonormal"
        assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[0], dtype=R.dtype), atol=1e-4), "det R != +1"


def assert_clear_error(error: Exception) -> None:
    assert isinstance(error, (ValueError, TypeError)), f"{type(error).__name__}: {error}"
    assert str(error).strip()


@st.composite
def correspondence_batches(draw):
    dtype = draw(st.sampled_from([torch.float32, torch.float64]))
    count, points = draw(st.integers(0, 4)), draw(st.integers(0, 12))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    obj = 0.05 * torch.randn(count, points, 3, generator=g, dtype=dtype)
    cam = obj + torch.tensor([0.0, 0.0, 0.8], dtype=dtype) + 0.01 * torch.randn(count, points, 3, generator=g, dtype=dtype)
    weights = torch.rand(count, points, generator=g, dtype=dtype)
    for tensor in (obj, cam, weights):
        if tensor.numel() and draw(st.booleans()):
            index = draw(st.integers(0, tensor.numel() - 1))
            tensor.view(-1)[index] = draw(st.sampled_from(SPECIAL + [-1.0]))
    if weights.numel() and draw(st.booleans()):
        weights = weights * draw(st.sampled_from([0.0, 1e-14, 1e6]))
    q = torch.randn(count, 4, generator=g, dtype=dtype)
    R = quaternion_to_rotation_matrix(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-9))
    if count and draw(st.booleans()):
        R = R.clone()
        R[0] = R[0] * draw(st.sampled_from([-1.0, 2.0, 0.0, math.nan, 1.0]))
    t = torch.tensor([0.0, 0.0, 0.8], dtype=dtype).expand(count, 3).clone()
    normals = torch.nn.functional.normalize(torch.randn(count, points, 3, generator=g, dtype=dtype), dim=-1)
    if normals.numel() and draw(st.booleans()):
        normals.view(-1)[draw(st.integers(0, normals.numel() - 1))] = math.nan
    return obj, cam, weights, R, t, normals


@settings(max_examples=150, deadline=None)
@given(correspondence_batches(), st.sampled_from(["fit_rigid", "irls", "ransac", "icp", "icp_normals"]))
def test_pose_functions_never_mark_a_bad_pose_valid(batch, which):
    obj, cam, weights, R, t, normals = batch
    calls = {
        "fit_rigid": lambda: fit_rigid(obj, cam, weights),
        "irls": lambda: fit_rigid_irls(obj, cam, weights),
        "ransac": lambda: fit_rigid_ransac(obj, cam, weights, hypotheses=8),
        "icp": lambda: icp(obj, cam, weights, R, t, iterations=3),
        "icp_normals": lambda: icp(obj, cam, weights, R, t, normals=normals, iterations=3),
    }
    try:
        fit = calls[which]()
    except (ValueError, TypeError) as error:
        assert_clear_error(error)
        return
    assert_valid_rows_are_poses(fit)


@st.composite
def depth_scenes(draw):
    height, width = draw(st.integers(2, 24)), draw(st.integers(2, 24))
    count = draw(st.integers(0, 3))
    g = torch.Generator().manual_seed(draw(st.integers(0, 2**16)))
    depth = 0.5 + 0.1 * torch.rand(1, height, width, generator=g)
    depth = depth * (torch.rand(1, height, width, generator=g) > draw(st.sampled_from([0.0, 0.5, 1.0])))
    u = torch.arange(width, dtype=torch.float32).expand(height, width)
    v = torch.arange(height, dtype=torch.float32)[:, None].expand(height, width)
    points = torch.stack(((u - width / 2) * depth[0] / 50, (v - height / 2) * depth[0] / 50, depth[0]))[None]
    if draw(st.booleans()):
        points.view(-1)[draw(st.integers(0, points.numel() - 1))] = draw(st.sampled_from([math.nan, -1.0]))
    x1 = torch.rand(count, generator=g) * width
    y1 = torch.rand(count, generator=g) * height
    boxes = torch.stack((x1, y1, x1 + draw(st.sampled_from([0.0, 0.5, 5.0])) + 1e-3, y1 + 3.0), dim=-1)
    probs = torch.rand(count, 7, 7, generator=g)
    model = 0.05 * torch.randn(count, draw(st.integers(1, 20)), 3, generator=g)
    q = torch.randn(count, 4, generator=g)
    R = quaternion_to_rotation_matrix(q / q.norm(dim=-1, keepdim=True).clamp_min(1e-9))
    t = torch.tensor([0.0, 0.0, 0.55]).expand(count, 3).clone()
    return model, points, probs, boxes, torch.zeros(count, dtype=torch.int64), R, t


@settings(max_examples=60, deadline=None)
@given(depth_scenes(), st.booleans())
def test_refine_on_depth_never_marks_a_bad_pose_valid(scene, with_turns):
    options = {"turns": torch.eye(3)[None].repeat(2, 1, 1), "min_points": 3} if with_turns else {"min_points": 3}
    try:
        fit = refine_on_depth(*scene, iterations=4, coarse_iterations=2, **options)
    except (ValueError, TypeError) as error:
        assert_clear_error(error)
        return
    assert_valid_rows_are_poses(fit)
