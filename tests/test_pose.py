"""uni6d_tv.pose: rigid fits, the robust fits, ICP, the search over starting rotations, the
pose scores and the RoI-grid sampling."""

import math

import pytest
import torch

from conftest import Primitive, make_scene
from uni6d_tv.frame import frame_points
from uni6d_tv.geometry import depth_normals, quaternion_to_rotation_matrix, transform_points
from uni6d_tv.metrics import rotation_error
from uni6d_tv.pose import (
    correspondence_residual,
    cube_rotations,
    depth_residual,
    fit_rigid,
    fit_rigid_horn_irls,
    fit_rigid_irls,
    fit_rigid_ransac,
    icp,
    sample_roi_grid,
)


def random_poses(count, generator):
    R = quaternion_to_rotation_matrix(torch.randn(count, 4, generator=generator, dtype=torch.float64))
    t = 0.2 * torch.randn(count, 3, generator=generator, dtype=torch.float64) + torch.tensor([0, 0, 1.0]).double()
    return R, t


def correspondences(count=6, points=200, seed=0):
    g = torch.Generator().manual_seed(seed)
    R, t = random_poses(count, g)
    obj = 0.05 * torch.randn(count, points, 3, generator=g, dtype=torch.float64)
    return obj, transform_points(R, t, obj), R, t, g


def test_fit_rigid_recovers_a_pose_exactly_from_noiseless_correspondences():
    obj, cam, R, t, _ = correspondences()
    fit = fit_rigid(obj, cam, torch.ones(obj.shape[:2], dtype=torch.float64))
    torch.testing.assert_close(fit.rotations, R, atol=1e-10, rtol=0)
    torch.testing.assert_close(fit.translations, t, atol=1e-10, rtol=0)
    assert fit.valid.all()


def test_fit_rigid_returns_proper_rotations_for_reflected_data():
    """Mirrored correspondences: the best orthogonal map is a reflection; the fit stays det +1."""
    obj, cam, _, _, _ = correspondences()
    mirrored = cam * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)
    fit = fit_rigid(obj, mirrored, torch.ones(obj.shape[:2], dtype=torch.float64))
    torch.testing.assert_close(torch.linalg.det(fit.rotations), torch.ones(obj.shape[0], dtype=torch.float64))


def test_weights_zero_exclude_points():
    obj, cam, R, t, g = correspondences()
    weights = torch.ones(obj.shape[:2], dtype=torch.float64)
    weights[:, ::2] = 0
    cam = cam.clone()
    cam[:, ::2] += 1.0  # garbage where the weight is zero
    fit = fit_rigid(obj, cam, weights)
    torch.testing.assert_close(fit.rotations, R, atol=1e-10, rtol=0)


def test_too_few_points_are_flagged_invalid():
    obj, cam, _, _, _ = correspondences(count=3)
    weights = torch.ones(obj.shape[:2])
    weights[1, 10:] = 0  # 10 points left
    weights[2] = 0
    for fit in (
        fit_rigid(obj.float(), cam.float(), weights, min_points=16),
        fit_rigid_irls(obj.float(), cam.float(), weights, min_points=16),
        fit_rigid_ransac(obj.float(), cam.float(), weights, min_points=16),
    ):
        assert fit.valid.tolist() == [True, False, False]
        torch.testing.assert_close(fit.rotations[1:], torch.eye(3).expand(2, 3, 3))
        assert torch.isfinite(fit.translations).all()


def _with_outliers(fraction=0.3, seed=1):
    obj, cam, R, t, g = correspondences(count=8, points=300, seed=seed)
    cam = cam + 0.001 * torch.randn(cam.shape, generator=g, dtype=torch.float64)
    outliers = torch.rand(cam.shape[:2], generator=g) < fraction
    cam[outliers] += 0.3 * (torch.rand(int(outliers.sum()), 3, generator=g, dtype=torch.float64) - 0.5)
    return obj.float(), cam.float(), R.float(), t.float()


@pytest.mark.parametrize(
    "robust_fit",
    [
        lambda o, c, w: fit_rigid_irls(o, c, w),
        lambda o, c, w: fit_rigid_ransac(o, c, w, generator=torch.Generator().manual_seed(0)),
    ],
    ids=["irls", "ransac"],
)
def test_robust_fit_recovers_the_pose_with_30_percent_outliers(robust_fit):
    obj, cam, R, t = _with_outliers()
    weights = torch.ones(obj.shape[:2])
    plain = fit_rigid(obj, cam, weights)
    fit = robust_fit(obj, cam, weights)
    angles = rotation_error(fit.rotations, R)
    assert angles.max() < 1.0, angles
    assert (fit.translations - t).norm(dim=-1).max() < 0.003
    # the outliers do move a plain least-squares fit
    assert rotation_error(plain.rotations, R).max() > 2 * angles.max()


def _angle_deg(a, b):
    """The rotation angle between rotations, ``2 asin(||A - B||_F / sqrt 8)`` (not flat near 0)."""
    return torch.rad2deg(2 * torch.asin((a.double() - b.double()).flatten(1).norm(dim=-1) / 8**0.5))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_horn_fit_agrees_with_the_svd_fits(dtype):
    """Horn's quaternion fit (ONNX operators only) matches Kabsch on noiseless data and
    fit_rigid_irls, step for step, with noise, outliers, weights and unweighted points."""
    obj, cam, R, t, g = correspondences(count=16, points=196, seed=3)
    weights = torch.ones(obj.shape[:2], dtype=torch.float64)
    exact = fit_rigid_horn_irls(obj.to(dtype), cam.to(dtype), weights.to(dtype), iterations=0)
    assert _angle_deg(exact.rotations, R).max() < 1e-3 and (exact.translations.double() - t).norm(dim=-1).max() < 1e-6
    obj, cam, _, _ = _with_outliers(fraction=0.25, seed=4)
    weights = torch.rand(obj.shape[:2], generator=torch.Generator().manual_seed(5)).mul(2).floor().mul(torch.rand(obj.shape[:2]))
    weights[0, 3:] = 0  # too few points: invalid in both
    for iterations in (0, 3, 10):
        args = (obj.to(dtype), cam.to(dtype), weights.to(dtype))
        horn = fit_rigid_horn_irls(*args, iterations=iterations, scale=0.005, min_points=16)
        svd = fit_rigid_irls(*args, iterations=iterations, scale=0.005, min_points=16)
        assert horn.rotations.dtype == dtype and torch.equal(horn.valid, svd.valid) and not horn.valid[0]
        assert _angle_deg(horn.rotations, svd.rotations).max() < 0.1
        assert (horn.translations - svd.translations).norm(dim=-1).max() < 5e-4
        assert torch.allclose(torch.linalg.det(horn.rotations.double()), torch.ones(len(obj), dtype=torch.float64))


def test_ransac_is_repeatable_with_a_seeded_generator():
    obj, cam, _, _ = _with_outliers()
    weights = torch.ones(obj.shape[:2])
    a = fit_rigid_ransac(obj, cam, weights, generator=torch.Generator().manual_seed(5))
    b = fit_rigid_ransac(obj, cam, weights, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a.rotations, b.rotations, atol=0, rtol=0)


def test_batched_and_per_detection_results_agree():
    obj, cam, R, t = _with_outliers()
    weights = torch.rand(obj.shape[:2], generator=torch.Generator().manual_seed(2))
    model = obj[:, :150]
    start_R, start_t = R, t + 0.01
    normals = torch.nn.functional.normalize(torch.randn(cam.shape, generator=torch.Generator().manual_seed(3)), dim=-1)
    batched = {
        "kabsch": fit_rigid(obj, cam, weights),
        "irls": fit_rigid_irls(obj, cam, weights),
        "icp": icp(model, cam, weights, start_R, start_t),
        "icp_plane": icp(model, cam, weights, start_R, start_t, normals=normals),
    }
    residual = depth_residual(model, cam, weights, R, t)
    for k in range(obj.shape[0]):
        one = slice(k, k + 1)
        single = {
            "kabsch": fit_rigid(obj[one], cam[one], weights[one]),
            "irls": fit_rigid_irls(obj[one], cam[one], weights[one]),
            "icp": icp(model[one], cam[one], weights[one], start_R[one], start_t[one]),
            "icp_plane": icp(model[one], cam[one], weights[one], start_R[one], start_t[one], normals=normals[one]),
        }
        for name, fit in single.items():
            torch.testing.assert_close(fit.rotations, batched[name].rotations[one], atol=1e-5, rtol=0, msg=name)
            torch.testing.assert_close(fit.translations, batched[name].translations[one], atol=1e-6, rtol=0, msg=name)
        torch.testing.assert_close(depth_residual(model[one], cam[one], weights[one], R[one], t[one]), residual[one])


def _cuboid_surface(half_extents, per_face=24):
    """A dense grid on each face of a cuboid, ``[P, 3]`` float32 (metres)."""
    g = torch.linspace(-1, 1, per_face)
    a, b = torch.meshgrid(g, g, indexing="ij")
    faces = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            p = torch.zeros(a.numel(), 3)
            others = [i for i in range(3) if i != axis]
            p[:, axis], p[:, others[0]], p[:, others[1]] = sign, a.flatten(), b.flatten()
            faces.append(p)
    return torch.cat(faces) * torch.tensor(half_extents)


def _perturbation(axis, degrees):
    axis = torch.tensor(axis, dtype=torch.float64)
    half = math.radians(degrees) / 2
    q = torch.cat((torch.tensor([math.cos(half)], dtype=torch.float64), math.sin(half) * axis / axis.norm()))
    return quaternion_to_rotation_matrix(q)


def test_icp_converges_from_10_degrees_and_2_cm_on_an_analytic_scene():
    half = (0.06, 0.04, 0.03)
    objects = [
        Primitive("cuboid", half, _perturbation((1, 2, 0.5), 40), torch.tensor([-0.08, 0.0, 0.6]).double(), 1),
        Primitive("cuboid", half, _perturbation((0, 1, -1), 70), torch.tensor([0.09, 0.02, 0.65]).double(), 2),
    ]
    scene = make_scene(96, 128, objects=objects, hole_fraction=0.05)
    point_map = frame_points(scene.frame.as_subclass(torch.Tensor))
    points = point_map.flatten(1).T  # [H*W, 3]
    normals = depth_normals(point_map).flatten(1).T.expand(2, -1, -1)
    observed = points.expand(2, -1, -1)
    weights = torch.stack([((scene.label_map.flatten() == o.label) & (points[:, 2] > 0)).float() for o in objects])
    R_true = torch.stack([o.R for o in objects]).float()
    t_true = torch.stack([o.t for o in objects]).float()
    R_start = torch.stack([_perturbation((1, -1, 2), 10), _perturbation((-2, 1, 1), 10)]).float() @ R_true
    t_start = t_true + torch.tensor([[0.02, 0.0, 0.0], [0.0, -0.012, 0.016]])
    model = _cuboid_surface(half).expand(2, -1, -1)
    refined = icp(model, observed, weights, R_start, t_start, normals=normals, iterations=10, keep=0.9)
    assert refined.valid.all()
    start_angles = rotation_error(R_start, R_true)
    angles = rotation_error(refined.rotations, R_true)
    assert torch.allclose(start_angles, torch.full((2,), 10.0), atol=0.01)
    assert angles.max() < 1.0, angles
    assert (refined.translations - t_true).norm(dim=-1).max() < 0.002
    # and the residual that "auto" ranks poses by prefers the refined pose
    before = depth_residual(model, observed, weights, R_start, t_start)
    after = depth_residual(model, observed, weights, refined.rotations, refined.translations)
    assert (after < 0.5 * before).all(), (before, after)


def test_icp_without_observed_points_keeps_the_starting_pose():
    model = _cuboid_surface((0.05, 0.04, 0.03)).expand(2, -1, -1)
    R = torch.eye(3).expand(2, 3, 3)
    t = torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 1.0]])
    refined = icp(model, torch.zeros(2, 10, 3), torch.zeros(2, 10), R, t)
    assert not refined.valid.any()
    torch.testing.assert_close(refined.translations, t)
    assert torch.isinf(depth_residual(model, torch.zeros(2, 10, 3), torch.zeros(2, 10), R, t)).all()


def test_sample_roi_grid_takes_the_nearest_pixel_of_each_cell_centre():
    images = torch.arange(2 * 1 * 6 * 8, dtype=torch.float32).view(2, 1, 6, 8)
    boxes = torch.tensor([[0.0, 0.0, 8.0, 6.0], [2.0, 1.0, 6.0, 5.0]])
    sampled = sample_roi_grid(images, torch.tensor([0, 1]), boxes, 2)
    # box 0: centres u = 2, 6 and v = 1.5 -> 2, 4.5 -> 4 (round half to even); box 1: u = 3, 5, v = 2, 4
    expected0 = images[0, 0][[2, 4]][:, [2, 6]]
    expected1 = images[1, 0][[2, 4]][:, [3, 5]]
    torch.testing.assert_close(sampled[:, 0], torch.stack((expected0, expected1)))


@pytest.mark.parametrize(
    "call",
    [
        lambda: fit_rigid(torch.zeros(2, 5, 3), torch.zeros(2, 4, 3), torch.ones(2, 5)),
        lambda: fit_rigid(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.ones(2, 4)),
        lambda: fit_rigid(torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(5)),
        lambda: fit_rigid(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.ones(1, 5), min_points=2),
        lambda: fit_rigid_horn_irls(torch.zeros(2, 5, 3), torch.zeros(2, 5, 3), torch.ones(2, 4)),
        lambda: fit_rigid_horn_irls(torch.zeros(1, 5, 3), torch.zeros(1, 5, 3), torch.ones(1, 5), squarings=0),
        lambda: icp(torch.zeros(2, 5, 3), torch.zeros(2, 4, 3), torch.ones(2, 4), torch.eye(3)[None], torch.zeros(1, 3)),
    ],
)
def test_bad_shapes_are_refused(call):
    with pytest.raises(ValueError):
        call()


def test_cube_rotations_are_the_24_proper_signed_permutations_and_a_group():
    turns = cube_rotations(dtype=torch.float64)
    assert turns.shape == (24, 3, 3)
    torch.testing.assert_close(turns[0], torch.eye(3, dtype=torch.float64))
    torch.testing.assert_close(turns @ turns.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(24, 3, 3))
    assert torch.allclose(torch.linalg.det(turns), torch.ones(24, dtype=torch.float64))
    keys = {tuple(m.flatten().tolist()) for m in turns}
    assert len(keys) == 24
    products = (turns[:, None] @ turns[None]).flatten(0, 1)
    assert {tuple(m.flatten().tolist()) for m in products} == keys


def test_correspondence_residual_is_the_mean_distance_of_the_posed_correspondences():
    obj, cam, R, t, _ = correspondences(count=2, points=50)
    obj, cam, R, t = obj.float(), cam.float(), R.float(), t.float()
    weights = torch.ones(2, 50)
    torch.testing.assert_close(correspondence_residual(obj, cam, weights, R, t), torch.zeros(2), atol=1e-6, rtol=0)
    shifted = t + torch.tensor([0.01, 0.0, 0.0])
    torch.testing.assert_close(correspondence_residual(obj, cam, weights, R, shifted), torch.full((2,), 0.01))


# --- hostile inputs: checked at entry, every rotation proper, a failed row never the batch ----


def test_negative_or_nan_weights_are_refused():
    obj, cam, R, t, _ = correspondences(count=2, points=20)
    for bad in (-1.0, float("nan"), float("inf")):
        weights = torch.ones(2, 20, dtype=torch.float64)
        weights[1, 3] = bad
        for call in (
            lambda: fit_rigid(obj, cam, weights),
            lambda: fit_rigid_irls(obj, cam, weights),
            lambda: icp(obj, cam, weights, R, t),
            lambda: depth_residual(obj, cam, weights, R, t),
            lambda: correspondence_residual(obj, cam, weights, R, t),
        ):
            with pytest.raises(ValueError, match="weights must be finite and non-negative"):
                call()


def test_tiny_weights_give_the_same_fit_as_unit_weights():
    obj, cam, R, t, _ = correspondences(count=3, points=30)
    for fit in (fit_rigid, fit_rigid_irls):
        unit = fit(obj, cam, torch.ones(3, 30, dtype=torch.float64))
        tiny = fit(obj, cam, torch.full((3, 30), 1e-14, dtype=torch.float64))
        assert tiny.valid.all()
        torch.testing.assert_close(tiny.rotations, unit.rotations)
        torch.testing.assert_close(tiny.translations, unit.translations)
        torch.testing.assert_close(tiny.rotations, R)


def test_one_nan_row_fails_alone():
    obj, cam, R, t, _ = correspondences(count=3, points=30)
    cam = cam.clone()
    cam[1] = float("nan")
    weights = torch.ones(3, 30, dtype=torch.float64)
    for fit in (fit_rigid(obj, cam, weights), fit_rigid_irls(obj, cam, weights), fit_rigid_ransac(obj, cam, weights)):
        assert fit.valid.tolist() == [True, False, True]
        torch.testing.assert_close(fit.rotations[[0, 2]], R[[0, 2]])
        assert torch.isfinite(fit.rotations).all() and torch.isfinite(fit.translations).all()
    refined = icp(obj, cam, weights, R, t)
    assert refined.valid.tolist() == [True, False, True]
    torch.testing.assert_close(refined.rotations[1], R[1])


def test_icp_refuses_starting_rotations_that_are_not_rotations():
    obj, cam, R, t, _ = correspondences(count=2, points=20)
    normals = torch.nn.functional.normalize(torch.randn(2, 20, 3, dtype=torch.float64), dim=-1)
    for bad in (R * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64), 2 * R, torch.zeros_like(R), R * float("nan")):
        with pytest.raises(ValueError, match="rotation|NaN"):
            icp(obj, cam, torch.ones(2, 20, dtype=torch.float64), bad, t, normals=normals)


def test_icp_with_normals_fails_a_row_whose_step_is_singular_not_the_batch():
    obj, cam, R, t, _ = correspondences(count=2, points=20)
    normals = torch.nn.functional.normalize(torch.randn(2, 20, 3, dtype=torch.float64), dim=-1)
    normals[1] = float("nan")  # row 1 has no usable normal: its points drop out
    fit = icp(obj, cam, torch.ones(2, 20, dtype=torch.float64), R, t + 0.001, normals=normals)
    assert fit.valid.tolist() == [True, False]
    assert torch.isfinite(fit.rotations).all()
    torch.testing.assert_close(torch.linalg.det(fit.rotations), torch.ones(2, dtype=torch.float64))


@pytest.mark.parametrize("keep", [0.0, -0.5, 1.5, float("nan")])
def test_keep_outside_0_1_is_refused(keep):
    obj, cam, R, t, _ = correspondences(count=1, points=10)
    weights = torch.ones(1, 10, dtype=torch.float64)
    for call in (
        lambda: depth_residual(obj, cam, weights, R, t, keep=keep),
        lambda: correspondence_residual(obj, cam, weights, R, t, keep=keep),
        lambda: icp(obj, cam, weights, R, t, keep=keep),
    ):
        with pytest.raises(ValueError, match="keep"):
            call()
