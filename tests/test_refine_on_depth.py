"""uni6d_tv.pose.refine_on_depth and its pieces: full-resolution sampling, visibility, the
refinement on analytic scenes with exact answers, on corrupted depth and on real frames."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from torchvision.models.detection.roi_heads import paste_masks_in_image, project_masks_on_boxes

from uni6d_tv.frame import encode_rgbd, frame_points
from uni6d_tv.geometry import quaternion_to_rotation_matrix, transform_points
from uni6d_tv.metrics import rotation_error
from uni6d_tv.pose import (
    Correspondences,
    cube_rotations,
    distinct_pixel_count,
    pasted_mask_values,
    refine_on_depth,
    sample_box_points,
    visible_model_points,
)
from uni6d_tv.renderer import RaycastRenderer

SHARED_YCBV = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ycbv"
K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
WIDTH, HEIGHT = 320, 240


def turn(axis, degrees):
    axis = torch.tensor(axis, dtype=torch.float64)
    half = math.radians(degrees) / 2
    q = torch.cat((torch.tensor([math.cos(half)], dtype=torch.float64), math.sin(half) * axis / axis.norm()))
    return quaternion_to_rotation_matrix(q)


def render_scene(meshes, rotations, translations, *, extra=None):
    """Camera points ``[1, 3, H, W]`` of the meshes at the poses (``extra``: more meshes, e.g.
    an occluder, rendered but not returned as instances), the instances' boxes and box-local
    ``28 x 28`` masks."""
    all_meshes = list(meshes) + list(extra or [])
    all_R = list(rotations) + [np.eye(3)] * len(extra or [])
    all_t = list(translations) + [m.centroid * 0 for m in extra or []]
    renderer = RaycastRenderer({i: m for i, m in enumerate(all_meshes, start=1)})
    result = renderer.render(
        list(range(1, len(all_meshes) + 1)), np.stack([np.asarray(R) for R in all_R]), np.stack([np.asarray(t) for t in all_t]),
        K, WIDTH, HEIGHT,
    )  # fmt: skip
    depth = torch.from_numpy(result.depth.astype(np.float32))
    frame = encode_rgbd(torch.zeros(3, HEIGHT, WIDTH), depth, torch.from_numpy(K).float())
    points = frame_points(frame.as_subclass(torch.Tensor))[None]
    masks = torch.from_numpy(result.instance[None] == np.arange(len(meshes))[:, None, None])
    boxes = []
    for mask in masks:
        rows, cols = torch.where(mask)
        boxes.append([float(cols.min()), float(rows.min()), float(cols.max() + 1), float(rows.max() + 1)])
    boxes = torch.tensor(boxes)
    mask_probs = project_masks_on_boxes(masks.float(), boxes, torch.arange(len(meshes)), 28)
    return points, boxes, mask_probs, masks


def surface_points(mesh, count=600, seed=0):
    points, _ = trimesh.sample.sample_surface_even(mesh, count, seed=seed)
    return torch.from_numpy(np.asarray(points[:count], dtype=np.float32))


def add_s(model, R, t, R_true, t_true):
    placed_true = transform_points(R_true.double(), t_true.double(), model.double())
    placed = transform_points(R.double(), t.double(), model.double())
    return torch.cdist(placed_true, placed).min(dim=-1).values.mean(-1)


def add_up_to_half_turns(model, R, t, R_true, t_true):
    """ADD of the nearest of a box's four poses that look the same (its half turns about its axes)."""
    turns = torch.diag_embed(torch.tensor([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]]))
    return torch.stack([add(model, R @ T, t, R_true, t_true) for T in turns]).amin(dim=0)


def add(model, R, t, R_true, t_true):
    return (transform_points(R.double(), t.double(), model.double()) - transform_points(R_true.double(), t_true.double(), model.double())).norm(dim=-1).mean(-1)


BOX = trimesh.creation.box(extents=(0.12, 0.08, 0.05))
CYLINDER = trimesh.creation.cylinder(radius=0.035, height=0.12, sections=64)
PLATE = trimesh.creation.box(extents=(0.16, 0.12, 0.01))


@pytest.fixture(scope="module")
def box_scene():
    # three faces of each box in view: seen along a face, a box may slide along it unseen
    R_true = torch.stack([turn((1, 2, 0.5), 40), turn((1, 1, 0), 35)])
    t_true = torch.tensor([[-0.09, 0.0, 0.6], [0.1, 0.02, 0.65]], dtype=torch.float64)
    points, boxes, mask_probs, masks = render_scene([BOX, BOX], R_true.numpy(), t_true.numpy())
    return points, boxes, mask_probs, masks, R_true.float(), t_true.float()


def starts(R_true, t_true, degrees, metres):
    R0 = torch.stack([turn((1, -1, 2), degrees), turn((-2, 1, 1), degrees)])[: len(R_true)].float() @ R_true
    direction = torch.nn.functional.normalize(torch.tensor([[1.0, -1.0, 0.5], [-0.5, 1.0, 1.0]]), dim=-1)[: len(R_true)]
    return R0, t_true + metres * direction


def test_the_box_is_recovered_exactly_from_10_degrees_and_2_cm(box_scene):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 10, 0.02)
    fit = refine_on_depth(model, points, mask_probs, boxes, torch.zeros(2, dtype=torch.int64), R0, t0)
    assert fit.valid.all()
    assert (add(model[0], fit.rotations, fit.translations, R_true, t_true) < 0.001).all()
    assert torch.allclose(torch.linalg.det(fit.rotations.double()), torch.ones(2, dtype=torch.float64), atol=1e-5)


def test_the_box_is_recovered_from_20_degrees_and_5_cm(box_scene):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 20, 0.05)
    fit = refine_on_depth(model, points, mask_probs, boxes, torch.zeros(2, dtype=torch.int64), R0, t0)
    assert (add(model[0], fit.rotations, fit.translations, R_true, t_true) < 0.002).all()


def test_a_cylinder_is_recovered_up_to_its_free_axis():
    R_true = turn((1, 0.3, 0.2), 60)[None]
    t_true = torch.tensor([[0.01, -0.01, 0.55]], dtype=torch.float64)
    points, boxes, mask_probs, _ = render_scene([CYLINDER], R_true.numpy(), t_true.numpy())
    model = surface_points(CYLINDER)[None]
    R0, t0 = starts(R_true.float(), t_true.float(), 10, 0.02)
    fit = refine_on_depth(model, points, mask_probs, boxes, torch.zeros(1, dtype=torch.int64), R0, t0)
    assert fit.valid.all()
    # the turn about the cylinder's own axis (its z) is free; its axis and centre are not
    axis, axis_true = fit.rotations[0, :, 2].double(), R_true[0, :, 2]
    assert math.degrees(math.acos(min(1.0, abs(float(axis @ axis_true))))) < 0.5
    assert (fit.translations[0].double() - t_true[0]).norm() < 0.001


def test_a_plane_is_recovered_up_to_its_slide():
    R_true = turn((1, 0.5, 0), 30)[None]
    t_true = torch.tensor([[0.0, 0.0, 0.5]], dtype=torch.float64)
    points, boxes, mask_probs, _ = render_scene([PLATE], R_true.numpy(), t_true.numpy())
    model = surface_points(PLATE, count=1500)[None]
    R0, t0 = starts(R_true.float(), t_true.float(), 10, 0.02)
    fit = refine_on_depth(model, points, mask_probs, boxes, torch.zeros(1, dtype=torch.int64), R0, t0)
    # the plane's normal and its distance are what depth fixes
    normal, normal_true = fit.rotations[0, :, 2].double(), R_true[0, :, 2]
    assert math.degrees(math.acos(min(1.0, abs(float(normal @ normal_true))))) < 0.5
    assert abs(float(normal_true @ (fit.translations[0].double() - t_true[0]))) < 0.0005


def test_the_retry_leaves_a_cylinder_s_axis_and_centre_exact():
    # a plain cylinder looks the same turned about its axis: whichever start wins, its axis and
    # centre must be the true ones
    R_true = turn((1, 0.3, 0.2), 60)[None]
    t_true = torch.tensor([[0.01, -0.01, 0.55]], dtype=torch.float64)
    points, boxes, mask_probs, _ = render_scene([CYLINDER], R_true.numpy(), t_true.numpy())
    model = surface_points(CYLINDER)[None]
    R0, t0 = starts(R_true.float(), t_true.float(), 10, 0.02)
    fit = refine_on_depth(model, points, mask_probs, boxes, torch.zeros(1, dtype=torch.int64), R0, t0, retry_above=0.0)
    assert fit.valid.all()
    axis, axis_true = fit.rotations[0, :, 2].double(), R_true[0, :, 2]
    assert math.degrees(math.acos(min(1.0, abs(float(axis @ axis_true))))) < 0.5
    assert (fit.translations[0].double() - t_true[0]).norm() < 0.001


def test_noise_holes_and_an_occluder_inside_the_box_are_tolerated(box_scene):
    R_true, t_true = box_scene[4:]
    # an occluder in front of the first box, inside its box and inside its (predicted) mask
    occluder = trimesh.creation.icosphere(radius=0.025)
    occluder.apply_translation((-0.09 * 0.55 / 0.6 + 0.02, 0.0, 0.55))
    points, boxes, mask_probs, masks = render_scene([BOX, BOX], R_true.numpy(), t_true.numpy(), extra=[occluder])
    occluded = torch.from_numpy(np.asarray(points[0, 2] > 0)) & ~masks.any(0)
    assert occluded[int(boxes[0, 1]) : int(boxes[0, 3]), int(boxes[0, 0]) : int(boxes[0, 2])].sum() > 100
    # the predicted mask bleeds a few pixels onto the occluder, as an imperfect prediction does
    full_masks = masks.clone()
    grown = torch.nn.functional.max_pool2d(masks[:1].float()[None], 9, stride=1, padding=4)[0, 0] > 0
    full_masks[0] |= occluded & grown
    assert (full_masks[0] & occluded).sum() > 30
    mask_probs = project_masks_on_boxes(full_masks.float(), boxes, torch.arange(2), 28)
    g = torch.Generator().manual_seed(0)
    depth = points[:, 2]
    noisy = depth + 0.0015 * depth * torch.randn(depth.shape, generator=g)
    noisy = torch.where(torch.rand(depth.shape, generator=g) < 0.15, torch.zeros_like(noisy), noisy)
    noisy = torch.where(depth > 0, noisy, torch.zeros_like(noisy))
    scale = torch.where(depth > 0, noisy / depth.clamp_min(1e-9), torch.zeros_like(depth))
    points = points * scale[:, None]
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 10, 0.02)
    fit = refine_on_depth(model, points, mask_probs, boxes, torch.zeros(2, dtype=torch.int64), R0, t0)
    assert fit.valid.all()
    assert (add(model[0], fit.rotations, fit.translations, R_true, t_true) < 0.003).all()


def test_a_fit_that_explains_the_depth_is_not_retried(box_scene):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 10, 0.02)
    index = torch.zeros(2, dtype=torch.int64)
    plain = refine_on_depth(model, points, mask_probs, boxes, index, R0, t0, axis_turns=())
    gated = refine_on_depth(model, points, mask_probs, boxes, index, R0, t0)
    forced = refine_on_depth(model, points, mask_probs, boxes, index, R0, t0, retry_above=0.0, axis_turn_margin=0.0)
    torch.testing.assert_close(gated.rotations, plain.rotations, atol=0, rtol=0)
    torch.testing.assert_close(gated.translations, plain.translations, atol=0, rtol=0)
    # the retry, forced, runs and still lands on the box (its turned starts lose or agree)
    assert not torch.equal(forced.rotations, plain.rotations)
    assert (add(model[0], forced.rotations, forced.translations, R_true, t_true) < 0.001).all()


@pytest.mark.parametrize("options", [{}, dict(retry_above=0.0)])
def test_batched_results_equal_per_detection_results(box_scene, options):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 10, 0.02)
    index = torch.zeros(2, dtype=torch.int64)
    batched = refine_on_depth(model, points, mask_probs, boxes, index, R0, t0, **options)
    for one in ([0], [1]):
        single = refine_on_depth(model[one], points, mask_probs[one], boxes[one], index[one], R0[one], t0[one], **options)
        torch.testing.assert_close(single.rotations, batched.rotations[one], atol=1e-5, rtol=0)
        torch.testing.assert_close(single.translations, batched.translations[one], atol=1e-6, rtol=0)
        assert bool(single.valid) == bool(batched.valid[one])


def test_detections_of_two_images_read_their_own_image(box_scene):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 10, 0.02)
    # image 0 is empty: the detection that reads it has no depth and keeps its start
    two = torch.cat((torch.zeros_like(points), points))
    fit = refine_on_depth(model, two, mask_probs, boxes, torch.tensor([0, 1]), R0, t0)
    assert fit.valid.tolist() == [False, True]
    torch.testing.assert_close(fit.rotations[0], R0[0])
    assert add(model[0], fit.rotations[1:], fit.translations[1:], R_true[1:], t_true[1:]) < 0.001


def test_turns_and_correspondences_recover_a_quarter_turn(box_scene):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    quarter = torch.stack([turn((1, 0, 0), 90), turn((0, 0, 1), -90)]).float()
    R0 = turn((1, -1, 2), 10).float() @ R_true @ quarter
    index = torch.zeros(2, dtype=torch.int64)
    plain = refine_on_depth(model, points, mask_probs, boxes, index, R0, t_true + 0.01)
    assert (add_up_to_half_turns(model[0], plain.rotations, plain.translations, R_true, t_true) > 0.005).all()
    searched = refine_on_depth(model, points, mask_probs, boxes, index, R0, t_true + 0.01, turns=cube_rotations(), recentre=False)
    # the search finds the basin: the depth fixes a box up to its half turns
    assert (add_up_to_half_turns(model[0], searched.rotations, searched.translations, R_true, t_true) < 0.01).all()
    # object coordinates of the observed points tell apart the box's look-alike half turns
    observed = sample_box_points(points, mask_probs, boxes, index)
    inverse = R_true.transpose(1, 2)
    obj = transform_points(inverse, -(inverse @ t_true[..., None])[..., 0], observed.points)
    told = refine_on_depth(
        model, points, mask_probs, boxes, index, R0, t_true + 0.01, turns=cube_rotations(), recentre=False,
        correspondences=Correspondences(obj, observed.points, observed.weights), correspondence_weight=0.1,
    )  # fmt: skip
    assert rotation_error(told.rotations, R_true).max() < 1.0
    assert (add(model[0], told.rotations, told.translations, R_true, t_true) < 0.01).all()


def test_a_wide_search_scores_a_shortlist_and_keeps_the_full_search_s_answer(box_scene, monkeypatch):
    from uni6d_tv.pose import depth_refinement

    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    quarter = torch.stack([turn((1, 0, 0), 90), turn((0, 0, 1), -90)]).float()
    R0 = turn((1, -1, 2), 10).float() @ R_true @ quarter
    index = torch.zeros(2, dtype=torch.int64)
    options = dict(turns=cube_rotations(), recentre=False, axis_turns=())
    shortlisted = refine_on_depth(model, points, mask_probs, boxes, index, R0, t_true + 0.01, **options)
    monkeypatch.setattr(depth_refinement, "_SHORTLIST", 24)  # every start scored on every point
    full = refine_on_depth(model, points, mask_probs, boxes, index, R0, t_true + 0.01, **options)
    torch.testing.assert_close(shortlisted.rotations, full.rotations, atol=1e-6, rtol=0)
    torch.testing.assert_close(shortlisted.translations, full.translations, atol=1e-6, rtol=0)


def test_mask_weights_are_torchvision_s_pasted_masks(box_scene):
    points, boxes, mask_probs, _ = box_scene[:4]
    g = torch.Generator().manual_seed(0)
    probs = torch.rand(2, 28, 28, generator=g)
    # a flat wall at 1 m: no depth edge, every lattice pixel counts
    v, u = torch.meshgrid(torch.arange(HEIGHT, dtype=torch.float32), torch.arange(WIDTH, dtype=torch.float32), indexing="ij")
    flat = torch.stack(((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)))[None].float()
    observed = sample_box_points(flat, probs, boxes, torch.zeros(2, dtype=torch.int64), mask_threshold=0.0)
    pasted = paste_masks_in_image(probs[:, None], boxes, (HEIGHT, WIDTH), padding=1)[:, 0]
    for k in range(2):
        used = observed.pixels[k] >= 0
        expected = pasted[k].flatten()[observed.pixels[k][used]]
        torch.testing.assert_close(observed.weights[k][used], expected, atol=1e-5, rtol=0)
    # and any pixels, inside the boxes or not
    rows, cols = torch.randint(0, HEIGHT, (2, 500), generator=g), torch.randint(0, WIDTH, (2, 500), generator=g)
    values = pasted_mask_values(probs, boxes, rows, cols)
    torch.testing.assert_close(values, pasted.flatten(1).gather(1, rows * WIDTH + cols), atol=1e-5, rtol=0)


def test_depth_edges_are_dropped_and_normals_face_the_camera(box_scene):
    points, boxes, mask_probs, masks = box_scene[:4]
    observed = sample_box_points(points, torch.ones_like(mask_probs), boxes, torch.zeros(2, dtype=torch.int64))
    counted = observed.weights > 0
    # every counted point lies on the object or the empty background has no depth: a point
    # next to a silhouette, where depth jumps to nothing, is dropped
    on_object = masks.flatten(1).gather(1, observed.pixels.clamp_min(0))
    assert on_object[counted].all()
    facing = (observed.normals * observed.points).sum(-1)
    assert (facing[counted] < 0).all()
    assert torch.allclose(observed.normals[counted].norm(dim=-1), torch.ones(int(counted.sum())), atol=1e-5)


def test_visible_model_points_are_the_front_of_a_sphere():
    sphere = torch.from_numpy(trimesh.creation.icosphere(subdivisions=4, radius=0.05).vertices.astype(np.float32))[None]
    visible = visible_model_points(sphere, torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]]))
    z = sphere[0, :, 2]
    assert visible[0][z < -0.01].float().mean() > 0.95  # the half that faces the camera
    assert not visible[0][z > 0.035].any()  # the back


def test_distinct_pixel_count_counts_repeated_pixels_once():
    pixels = torch.tensor([[3, 3, 3, 5, -1], [1, 2, 3, 4, 5]])
    weights = torch.tensor([[1.0, 1.0, 0.5, 0.0, 0.0], [1.0, 0.0, 1.0, 1.0, 1.0]])
    assert distinct_pixel_count(pixels, weights).tolist() == [1, 4]


def test_too_few_pixels_keep_the_start_and_are_not_valid(box_scene):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    model = surface_points(BOX).expand(2, -1, -1)
    R0, t0 = starts(R_true, t_true, 10, 0.02)
    fit = refine_on_depth(model, torch.zeros_like(points), mask_probs, boxes, torch.zeros(2, dtype=torch.int64), R0, t0)
    assert not fit.valid.any()
    torch.testing.assert_close(fit.rotations, R0)
    torch.testing.assert_close(fit.translations, t0)


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(camera_points="nan"), "NaN"),
        (dict(rotations="reflection"), "not proper rotations"),
        (dict(rotations="nan"), "NaN"),
        (dict(mask_probs="shape"), "mask_probs must be"),
        (dict(image_index="range"), "image_index must lie"),
        (dict(turns="scaled"), "turns"),
        (dict(axis_turns=(200.0,)), "axis_turns must be angles"),
        (dict(free_space_weight=-1.0), "free_space_weight must be finite"),
        (dict(retry_above=float("nan")), "retry_above must be finite"),
        (dict(model_points="mm"), None),
    ],
)
def test_bad_inputs_are_refused_with_a_clear_error(box_scene, change, message):
    points, boxes, mask_probs, _, R_true, t_true = box_scene
    args = dict(
        model_points=surface_points(BOX).expand(2, -1, -1).clone(), camera_points=points.clone(), mask_probs=mask_probs,
        boxes=boxes, image_index=torch.zeros(2, dtype=torch.int64), rotations=R_true.clone(), translations=t_true,
    )  # fmt: skip
    options = {}
    (key, how), = change.items()
    if how == "nan":
        args[key] = args[key].clone()
        args[key].view(-1)[0] = float("nan")
    elif how == "reflection":
        args[key] = args[key] * torch.tensor([1.0, 1.0, -1.0])
    elif how == "shape":
        args[key] = args[key][:, :20]
    elif how == "range":
        args[key] = torch.tensor([0, 3])
    elif how == "scaled":
        options["turns"] = 2 * torch.eye(3)[None]
    elif key in ("axis_turns", "free_space_weight", "retry_above"):
        options[key] = how
    elif how == "mm":
        args[key] = args[key] * float("inf")
        message = "model_points holds NaN or inf"
    with pytest.raises(ValueError, match=message):
        refine_on_depth(**args, **options)


def _mask_box(mask):
    rows, cols = torch.where(mask)
    return torch.stack((cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)).float()


@pytest.mark.skipif(not (SHARED_YCBV / "real_video").is_dir(), reason="needs ../shared/data/ycbv/real_video (reference data)")
@pytest.mark.parametrize("degrees, metres, median, under_1cm", [(10, 0.02, 0.005, 0.85), (20, 0.05, 0.005, 0.8)])
def test_perturbed_poses_are_refined_on_real_ycbv_frames(degrees, metres, median, under_1cm):
    """Real sensor depth (noise, holes, mixed pixels, occluders): poses 10 deg / 2 cm and
    20 deg / 5 cm off come back within 1 cm for most instances, and closer than they started
    for most (from 20 deg only with the retry: 62 % under 1 cm here without it)."""
    from uni6d_tv.datasets import YCBV_SYMMETRIC_IDS, YCBVideoDataset
    from uni6d_tv.metrics import add_or_add_s_error

    errors, starts_error = [], []
    g = torch.Generator().manual_seed(0)
    for video in ("0000", "0001"):
        dataset = YCBVideoDataset(SHARED_YCBV / "real_video" / video, image_set=None, models=SHARED_YCBV / "models")
        model_points = dataset.classes.object_points(num_points=500)
        for index in (0, 8, 16):
            frame, target = dataset[index]
            masks, labels = target["masks"].bool(), target["labels"]
            boxes = torch.stack([_mask_box(m) for m in masks])
            mask_probs = project_masks_on_boxes(masks.float(), boxes, torch.arange(len(labels)), 28)
            R_true, t_true = target["rotations"], target["translations"]
            axis = torch.nn.functional.normalize(torch.randn(len(labels), 3, generator=g), dim=-1)
            R0 = torch.stack([turn(a.tolist(), degrees).float() for a in axis]) @ R_true
            t0 = t_true + metres * torch.nn.functional.normalize(torch.randn(len(labels), 3, generator=g), dim=-1)
            points = frame_points(frame.as_subclass(torch.Tensor))[None]
            index_k = torch.zeros(len(labels), dtype=torch.int64)
            fit = refine_on_depth(model_points[labels], points, mask_probs, boxes, index_k, R0, t0)
            for k, label in enumerate(labels.tolist()):
                one = slice(k, k + 1)
                pts, symmetric = model_points[label][None], label in YCBV_SYMMETRIC_IDS
                errors.append(float(add_or_add_s_error(fit.rotations[one], fit.translations[one], R_true[one], t_true[one], pts, symmetric)))
                starts_error.append(float(add_or_add_s_error(R0[one], t0[one], R_true[one], t_true[one], pts, symmetric)))
    errors, starts_error = np.array(errors), np.array(starts_error)
    assert len(errors) == 21
    assert np.median(errors) < median
    assert np.mean(errors < 0.01) >= under_1cm
    assert (errors < starts_error).mean() >= 0.75
