"""Uni6D's pose sources (RT head, abc fit, ICP, auto) and the RT head's 6D rotation option."""

import math

import pytest
import torch

from test_model import SCENE_A, SCENE_B, loss_rt_history, render_scene, small_model
from uni6d_tv.frame import FRAME_LAYOUT
from uni6d_tv.geometry import quaternion_to_rotation_matrix, rotation_6d_to_matrix
from uni6d_tv.metrics import rotation_error
from uni6d_tv.models import DEFAULT_POSE_SOURCE, POSE_SOURCES, RTPredictor, pose_output_keys


@pytest.fixture(scope="module")
def frames():
    return [render_scene(SCENE_A)[0], render_scene(SCENE_B)[0]]


@pytest.fixture(scope="module")
def model():
    return small_model().eval()


def _is_rotation(R, atol=1e-4):
    identity = torch.eye(3).expand_as(R)
    return torch.allclose(R @ R.transpose(-1, -2), identity, atol=atol) and torch.allclose(
        torch.linalg.det(R), torch.ones(R.shape[0]), atol=atol
    )


@pytest.mark.parametrize("source", POSE_SOURCES)
def test_every_pose_source_runs_through_the_model(model, frames, source):
    model.pose_source = source
    try:
        with torch.no_grad():
            outputs = model(frames)
    finally:
        model.pose_source = None
    for out in outputs:
        n = out["boxes"].shape[0]
        assert n > 0
        assert out["rotations"].shape == (n, 3, 3) and out["translations"].shape == (n, 3)
        assert out["rotations_rt"].shape == (n, 3, 3) and out["translations_rt"].shape == (n, 3)
        assert out["pose_fallback"].shape == (n,) and out["pose_fallback"].dtype == torch.bool
        assert out["rotations"].dtype == torch.float32 and torch.isfinite(out["translations"]).all()
        assert _is_rotation(out["rotations"])
        # the quaternions are the rotations', w >= 0
        torch.testing.assert_close(quaternion_to_rotation_matrix(out["quaternions"]), out["rotations"], atol=1e-5, rtol=0)
        assert (out["quaternions"][:, 0] >= 0).all()
        assert "obj_coords" not in out  # only with return_obj_coords
        if source == "rt":
            torch.testing.assert_close(out["rotations"], out["rotations_rt"], atol=0, rtol=0)
            assert not out["pose_fallback"].any()


def test_candidates_are_each_source_alone(model, frames):
    """One pass with return_pose_candidates gives what each source gives on its own."""
    with torch.no_grad():
        model.return_pose_candidates = True
        together = model(frames)
        model.return_pose_candidates = False
        alone = {}
        for source in POSE_SOURCES:
            model.pose_source = source
            alone[source] = model(frames)
        model.pose_source = None
    rt_keys = pose_output_keys("rt")
    assert rt_keys == ("rotations_rt", "translations_rt", "pose_fallback_rt")
    for source in POSE_SOURCES:
        rotations, translations, fallback = pose_output_keys(source)
        for joint, single in zip(together, alone[source]):
            torch.testing.assert_close(joint[rotations], single["rotations"], atol=1e-5, rtol=0)
            torch.testing.assert_close(joint[translations], single["translations"], atol=1e-6, rtol=0)
            torch.testing.assert_close(joint[fallback], single["pose_fallback"])
    # the rt candidate and the always-present RT pose are the same
    torch.testing.assert_close(together[0]["rotations_rt"], alone["rt"][0]["rotations"])


def test_without_depth_every_source_falls_back_to_the_rt_pose(model, frames):
    flat = []
    for frame in frames:
        frame = frame.as_subclass(torch.Tensor).clone()
        frame[FRAME_LAYOUT.depth] = 0.0
        frame[FRAME_LAYOUT.xy] = 0.0
        flat.append(frame)
    model.return_pose_candidates = True
    try:
        with torch.no_grad():
            outputs = model(flat)
    finally:
        model.return_pose_candidates = False
    for out in outputs:
        for source in POSE_SOURCES[1:]:
            rotations, translations, fallback = pose_output_keys(source)
            assert out[fallback].all(), source
            torch.testing.assert_close(out[rotations], out["rotations_rt"], msg=source)
            torch.testing.assert_close(out[translations], out["translations_rt"], msg=source)


def test_no_detections_give_empty_poses_from_every_source(frames):
    model = small_model(box_score_thresh=1.1, return_pose_candidates=True).eval()
    with torch.no_grad():
        (out,) = model(frames[:1])
    assert out["boxes"].shape[0] == 0
    for source in POSE_SOURCES:
        rotations, translations, fallback = pose_output_keys(source)
        assert out[rotations].shape == (0, 3, 3) and out[translations].shape == (0, 3) and out[fallback].shape == (0,)


def test_default_pose_source_is_the_measured_one_where_the_model_can_fit(model):
    assert DEFAULT_POSE_SOURCE == "abc+icp" and model.pose_source == DEFAULT_POSE_SOURCE
    # the fits read the frame's own camera points, whatever channels the network takes
    assert small_model(channels="rgbd+uv").pose_source == DEFAULT_POSE_SOURCE
    assert small_model(object_points=None).pose_source == "rt"  # no model points for ICP
    model.pose_source = "abc"
    model.pose_source = None
    assert model.pose_source == DEFAULT_POSE_SOURCE


def test_pose_source_is_checked(model):
    with pytest.raises(ValueError, match="pose_source must be one of"):
        model.pose_source = "kabsch"
    assert small_model(pose_source="abc+icp").pose_source == "abc+icp"


def test_pose_sources_fit_without_the_xy_network_channels(frames):
    """The fits read the frame's camera points, not the network input: a model without the xy
    channels still fits and refines."""
    model = small_model(channels="rgbd+uv", pose_source="abc+icp").eval()
    with torch.no_grad():
        out = model(frames[:1])[0]
    assert out["boxes"].shape[0] > 0 and _is_rotation(out["rotations"])


def test_rotation_6d_gives_proper_rotations():
    x = torch.randn(100, 6, generator=torch.Generator().manual_seed(0))
    R = rotation_6d_to_matrix(x)
    assert _is_rotation(R)
    # the representation is the first two columns: a rotation's own columns map back to it
    torch.testing.assert_close(rotation_6d_to_matrix(torch.cat((R[..., 0], R[..., 1]), dim=-1)), R, atol=1e-5, rtol=0)


def test_rt_predictor_6d_starts_at_the_identity_and_rejects_unknown_representations():
    predictor = RTPredictor(16, 3, rotation_representation="6d")
    rotations, _ = predictor(torch.zeros(2, 16))
    assert rotations.shape == (2, 3, 6)
    torch.testing.assert_close(rotation_6d_to_matrix(rotations), torch.eye(3).expand(2, 3, 3, 3))
    with pytest.raises(ValueError, match="rotation_representation"):
        RTPredictor(16, 3, rotation_representation="euler")


def test_6d_representation_trains_and_predicts_rotations(frames):
    frame, target = render_scene(SCENE_A)
    model = small_model(seed=1, rotation_representation="6d")
    assert model.roi_heads.rt_predictor.quaternion.out_features == 6 * 3
    history = loss_rt_history(model, frame, target, steps=6)
    assert min(history[-2:]) < 0.8 * history[0], history
    model.eval()
    with torch.no_grad():
        out = model(frames[:1])[0]
    assert _is_rotation(out["rotations"])
    torch.testing.assert_close(quaternion_to_rotation_matrix(out["quaternions"]), out["rotations"], atol=1e-5, rtol=0)


def test_rotation_error_in_degrees():
    axis_angle = torch.tensor([[1.0, 0.0, 0.0, 0.0], [math.cos(math.radians(15)), 0.0, math.sin(math.radians(15)), 0.0]])
    R = quaternion_to_rotation_matrix(axis_angle)
    torch.testing.assert_close(rotation_error(R, torch.eye(3).expand(2, 3, 3)), torch.tensor([0.0, 30.0]), atol=1e-3, rtol=0)
    with pytest.raises(ValueError):
        rotation_error(R[0], R[0])


def test_a_fit_from_few_distinct_pixels_is_a_fallback_even_when_grid_cells_repeat_them():
    """A 2 x 2 pixel box: its 14 x 14 grid takes 9 pixels 196 times, which is not a fit from
    196 points (issue 23 item 6); every source keeps its start and says so."""
    from uni6d_tv.models.pose_sources import PoseInputs, estimate_poses
    from uni6d_tv.pose import Correspondences, roi_grid_pixels, sample_roi_grid

    points = torch.zeros(1, 3, 20, 20)
    points[0, 2] = 0.5
    points[0, 0] = (torch.arange(20.0) - 10) * 0.5 / 100
    points[0, 1] = (torch.arange(20.0)[:, None] - 10) * 0.5 / 100
    boxes = torch.tensor([[5.0, 5.0, 7.0, 7.0]])
    index = torch.zeros(1, dtype=torch.int64)
    grid = sample_roi_grid(points, index, boxes, 14).flatten(2).transpose(1, 2)
    pixels = roi_grid_pixels(boxes, 14, (20, 20))
    assert pixels.unique().numel() == 9 and pixels.numel() == 196
    obj = grid - grid.mean(dim=1, keepdim=True)
    R, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.5]])
    inputs = PoseInputs(
        rt_rotations=R, rt_translations=t, camera_points=points, boxes=boxes, image_index=index,
        mask_probs=torch.ones(1, 28, 28), model_points=0.01 * torch.randn(1, 50, 3),
        correspondences=Correspondences(obj, grid, torch.ones(1, 196)), grid_pixels=pixels,
    )  # fmt: skip
    estimates = estimate_poses(POSE_SOURCES, inputs)
    for source in ("abc", "rt+icp", "abc+icp", "auto"):
        assert estimates[source].fallback.all(), source
        torch.testing.assert_close(estimates[source].rotations, R)


def test_every_pose_source_describes_itself_once_for_the_help_texts():
    from uni6d_tv.models.pose_sources import POSE_SOURCE_REGISTRY, describe_pose_sources

    text = describe_pose_sources()
    for name, source in POSE_SOURCE_REGISTRY.items():
        assert source.description, name
        assert f"{name} ({source.description})" in text


def test_the_abc_fit_is_one_rule_for_the_eager_source_and_the_exported_graph():
    """abc_correspondences weights a cell by its mask probability from the threshold on and by
    measured depth; fit_abc_pose with the ONNX fit (Horn) gives the eager fit's pose."""
    from uni6d_tv.models.pose_sources import MASK_THRESHOLD, abc_correspondences, fit_abc_pose
    from uni6d_tv.pose import fit_rigid_horn_irls

    g = torch.Generator().manual_seed(0)
    grid = 6
    coords = 0.03 * torch.randn(2, 3, grid, grid, generator=g, dtype=torch.float64)
    R_true = quaternion_to_rotation_matrix(torch.randn(2, 4, generator=g, dtype=torch.float64))
    t_true = torch.tensor([[0.0, 0.0, 0.6], [0.05, -0.02, 0.7]], dtype=torch.float64)
    cam = (R_true[:, None] @ coords.flatten(2).transpose(1, 2)[..., None])[..., 0] + t_true[:, None]
    probs = torch.full((2, grid * grid), 0.9, dtype=torch.float64)
    probs[:, :3] = MASK_THRESHOLD / 2  # background cells
    cam[:, 3:5, 2] = 0.0  # missing depth
    pairs = abc_correspondences(coords, cam, probs)
    assert (pairs.weights[:, :5] == 0).all() and torch.allclose(pairs.weights[:, 5:], torch.tensor(0.9, dtype=torch.float64))
    pixels = torch.arange(grid * grid).expand(2, -1)
    start_R, start_t = torch.eye(3, dtype=torch.float64).expand(2, 3, 3), torch.zeros(2, 3, dtype=torch.float64)
    eager = fit_abc_pose(pairs, pixels, start_R, start_t)
    graph = fit_abc_pose(pairs, pixels, start_R, start_t, fit=fit_rigid_horn_irls)
    assert not eager.fallback.any() and not graph.fallback.any()
    torch.testing.assert_close(eager.rotations, R_true, atol=1e-6, rtol=0)
    torch.testing.assert_close(graph.rotations, eager.rotations, atol=1e-6, rtol=0)
    torch.testing.assert_close(graph.translations, eager.translations, atol=1e-6, rtol=0)
    # too few distinct pixels: the start, marked a fallback
    few = fit_abc_pose(pairs, torch.zeros_like(pixels), start_R, start_t)
    assert few.fallback.all() and torch.equal(few.rotations, start_R)
