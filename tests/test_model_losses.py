"""Uni6D's free loss functions, target projection, heads and input transform, on small tensors."""

import math

import pytest
import torch
from hypothesis import given, settings, strategies as st
from torchvision.models.detection.roi_heads import project_masks_on_boxes
from torchvision.models.detection.transform import GeneralizedRCNNTransform
from torchvision.ops import roi_align

from uni6d_tv.frame import FRAME_LAYOUT, ChannelConfig, encode_rgbd, network_input
from uni6d_tv.geometry import quaternion_to_rotation_matrix
from uni6d_tv.models import ABCPredictor, RTPredictor, Uni6DTransform, loss_abc, loss_rt, project_obj_coords_on_boxes
from uni6d_tv.models.transform import resize_nearest


def cube_points(half=0.03, n=5):
    g = torch.linspace(-half, half, n)
    grid = torch.stack(torch.meshgrid(g, g, g, indexing="ij"), dim=-1).reshape(-1, 3)
    return grid[(grid.abs() == half).any(dim=-1)]  # the surface


def axis_angle(axis, angle):
    axis = torch.as_tensor(axis, dtype=torch.float32)
    axis = axis / axis.norm()
    q = torch.cat((torch.tensor([math.cos(angle / 2)]), math.sin(angle / 2) * axis))
    return quaternion_to_rotation_matrix(q)


# --- loss_rt -----------------------------------------------------------------------------------


def test_loss_rt_add_is_translation_error_for_equal_rotations():
    points = cube_points()[None].expand(2, -1, -1)
    R = axis_angle((1, 2, 3), 0.7).expand(2, 3, 3)
    t_true = torch.tensor([[0.0, 0.0, 0.5], [0.1, 0.0, 0.8]])
    offsets = torch.tensor([[0.03, 0.0, 0.04], [0.0, 0.01, 0.0]])  # norms 0.05 and 0.01
    loss = loss_rt(R, t_true + offsets, R, t_true, points)
    torch.testing.assert_close(loss, torch.tensor(0.03))


def test_loss_rt_symmetric_uses_add_s():
    points = cube_points()[None]
    R_true, t = torch.eye(3)[None], torch.tensor([[0.0, 0.0, 0.6]])
    quarter_turn = axis_angle((0, 0, 1), math.pi / 2)[None]  # a symmetry of the cube
    add = loss_rt(quarter_turn, t, R_true, t, points)
    add_s = loss_rt(quarter_turn, t, R_true, t, points, symmetric=torch.tensor([True]))
    assert add > 0.01
    assert add_s < 1e-6


def test_loss_rt_add_s_value_and_gradient_are_the_definitions():
    # ADD-S written out: every true point's distance to every predicted point, the nearest one
    # kept; loss_rt finds the nearest point without autograd and must give the same gradient
    torch.manual_seed(0)
    points = cube_points(n=4)[None].expand(3, -1, -1) + 0.01 * torch.randn(3, 56, 3)
    true_R, true_t = axis_angle((1, 2, 3), 0.4)[None].expand(3, 3, 3), torch.tensor([[0.05, -0.02, 0.7]] * 3)
    quaternions = torch.randn(3, 4, requires_grad=True)
    translations = (true_t + 0.02 * torch.randn(3, 3)).requires_grad_()
    symmetric = torch.tensor([True, False, True])

    def reference(R, t):
        predicted = points @ R.transpose(1, 2) + t[:, None]
        true = points @ true_R.transpose(1, 2) + true_t[:, None]
        add = (predicted - true).norm(dim=-1).mean(dim=-1)
        add_s = (true[:, :, None] - predicted[:, None]).norm(dim=-1).min(dim=-1).values.mean(dim=-1)
        return torch.where(symmetric, add_s, add).mean()

    grads = []
    for loss_fn in (lambda R, t: loss_rt(R, t, true_R, true_t, points, symmetric), reference):
        loss = loss_fn(quaternion_to_rotation_matrix(quaternions), translations)
        grads.append((loss.detach(), *torch.autograd.grad(loss, (quaternions, translations))))
    assert grads[0][0] > 1e-3
    for ours, expected in zip(*grads):
        torch.testing.assert_close(ours, expected)


def test_loss_rt_mixes_add_and_add_s_per_roi():
    points = cube_points()[None].expand(2, -1, -1)
    turn = axis_angle((0, 0, 1), math.pi / 2)[None].expand(2, 3, 3)
    eye, t = torch.eye(3).expand(2, 3, 3), torch.tensor([[0.0, 0.0, 0.6]] * 2)
    mixed = loss_rt(turn, t, eye, t, points, symmetric=torch.tensor([False, True]))
    add_only = loss_rt(turn[:1], t[:1], eye[:1], t[:1], points[:1])
    torch.testing.assert_close(mixed, add_only / 2)


def test_loss_rt_empty_is_zero_and_connected():
    rotations = torch.zeros(0, 3, 3, requires_grad=True)
    translations = torch.zeros(0, 3, requires_grad=True)
    loss = loss_rt(rotations, translations, torch.zeros(0, 3, 3), torch.zeros(0, 3), torch.zeros(0, 10, 3))
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert translations.grad is not None


def test_loss_rt_gradients_finite_at_exact_pose():
    points = cube_points()[None]
    R = torch.eye(3)[None].requires_grad_()
    t = torch.tensor([[0.0, 0.0, 0.5]], requires_grad=True)
    for symmetric in (torch.tensor([False]), torch.tensor([True])):
        loss = loss_rt(R, t, torch.eye(3)[None], t.detach(), points, symmetric)
        loss.backward()
        assert torch.isfinite(R.grad).all() and torch.isfinite(t.grad).all()


def test_loss_rt_shape_errors():
    with pytest.raises(ValueError, match=r"\[K, 3, 3\]"):
        loss_rt(torch.eye(3), torch.zeros(3), torch.eye(3), torch.zeros(3), torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="model_points"):
        loss_rt(torch.eye(3)[None], torch.zeros(1, 3), torch.eye(3)[None], torch.zeros(1, 3), torch.zeros(2, 5, 3))


quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: sum(x * x for x in q) > 0.01)


@settings(max_examples=30, deadline=None)
@given(q_pred=quaternions, q_true=quaternions, dt=st.lists(st.floats(-0.1, 0.1), min_size=3, max_size=3))
def test_loss_rt_properties(q_pred, q_true, dt):
    """ADD-S <= ADD; the quaternion sign does not matter; an exact pose costs nothing."""
    points = cube_points(n=4)[None]
    q_pred, q_true = torch.tensor([q_pred]), torch.tensor([q_true])
    t_true = torch.tensor([[0.0, 0.0, 0.7]])
    t_pred = t_true + torch.tensor([dt])
    R_pred, R_true = quaternion_to_rotation_matrix(q_pred), quaternion_to_rotation_matrix(q_true)
    add = loss_rt(R_pred, t_pred, R_true, t_true, points)
    add_s = loss_rt(R_pred, t_pred, R_true, t_true, points, torch.tensor([True]))
    assert add_s <= add + 1e-6
    torch.testing.assert_close(loss_rt(quaternion_to_rotation_matrix(-q_pred), t_pred, R_true, t_true, points), add)
    assert loss_rt(R_true, t_true, R_true, t_true, points) < 1e-6


# --- object-coordinate targets and loss_abc ----------------------------------------------------


def two_objects(height=20, width=30):
    """Two side-by-side instances with constant, different coordinates."""
    masks = torch.zeros(2, height, width, dtype=torch.uint8)
    masks[0, 5:15, 4:15] = 1
    masks[1, 5:15, 15:26] = 1
    coords = torch.zeros(3, height, width)
    coords[:, masks[0].bool()] = torch.tensor([0.01, 0.02, 0.03])[:, None]
    coords[:, masks[1].bool()] = torch.tensor([-0.05, 0.04, -0.02])[:, None]
    return coords, masks


def test_projected_coords_never_blend_across_the_boundary():
    coords, masks = two_objects()
    boxes = torch.tensor([[2.0, 3.0, 18.0, 17.0], [10.0, 4.0, 27.0, 16.0]])  # each overlaps the other object
    matched = torch.tensor([0, 1])
    target, foreground = project_obj_coords_on_boxes(coords, masks, boxes, matched, 14)
    assert target.shape == (2, 3, 14, 14) and foreground.shape == (2, 14, 14)
    for k, value in enumerate((coords[:, 10, 10], coords[:, 10, 20])):
        on = foreground[k]
        assert on.sum() > 20
        torch.testing.assert_close(target[k][:, on], value[:, None].expand(3, int(on.sum())), atol=1e-6, rtol=0)
    # plain roi_align of the coordinates would blend them at the boundary
    naive = roi_align(coords[None], torch.cat((torch.zeros(2, 1), boxes), dim=1), (14, 14), 1.0)
    on = foreground[0]
    assert not torch.allclose(naive[0][:, on], coords[:, 10, 10][:, None].expand(3, int(on.sum())), atol=1e-4)
    # the foreground is torchvision's mask target thresholded at 0.5
    torch.testing.assert_close(foreground, project_masks_on_boxes(masks, boxes, matched, 14) >= 0.5)


def test_loss_abc_counts_only_the_instance_foreground():
    coords, masks = two_objects()
    boxes = torch.tensor([[2.0, 3.0, 18.0, 17.0]])
    matched = torch.tensor([0])
    target, foreground = project_obj_coords_on_boxes(coords, masks, boxes, matched, 14)
    # exact on the instance, garbage elsewhere: no loss
    prediction = torch.where(foreground[:, None], target, torch.full_like(target, 5.0))
    assert loss_abc(prediction, [boxes], [coords], [masks], [matched]).item() < 1e-7
    # off by 1 cm on the instance
    loss = loss_abc(prediction + 0.01 * foreground[:, None], [boxes], [coords], [masks], [matched])
    torch.testing.assert_close(loss, torch.tensor(0.01))


def test_loss_abc_without_foreground_is_zero_and_connected():
    coords, masks = two_objects()
    prediction = torch.randn(0, 3, 14, 14, requires_grad=True)
    loss = loss_abc(prediction, [torch.zeros(0, 4)], [coords], [masks], [torch.zeros(0, dtype=torch.int64)])
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()


# --- heads -------------------------------------------------------------------------------------


def test_rt_predictor_shapes_and_identity_start():
    predictor = RTPredictor(16, num_classes=4)
    q, t = predictor(torch.zeros(5, 16))
    assert q.shape == (5, 4, 4) and t.shape == (5, 4, 3)
    torch.testing.assert_close(q, torch.tensor([1.0, 0, 0, 0]).expand(5, 4, 4))
    q, _ = predictor(torch.randn(5, 16))
    torch.testing.assert_close(q.norm(dim=-1), torch.ones(5, 4))


def test_rt_predictor_translation_is_normalised():
    predictor = RTPredictor(16, num_classes=2, translation_mean=(0.0, 0.0, 0.8), translation_scale=(0.2, 0.2, 0.4))
    _, t = predictor(torch.zeros(3, 16))
    torch.testing.assert_close(t, torch.tensor([0.0, 0.0, 0.8]).expand(3, 2, 3))  # starts at the mean
    with torch.no_grad():
        predictor.translation.bias.fill_(1.0)
    _, t = predictor(torch.zeros(3, 16))
    torch.testing.assert_close(t, torch.tensor([0.2, 0.2, 1.2]).expand(3, 2, 3))  # one unit = one scale
    assert {"translation_mean", "translation_scale"} <= set(predictor.state_dict())


@pytest.mark.parametrize("mean, scale", [((0, 0), (1, 1, 1)), ((0, 0, 1), (1, 0, 1)), ((0, 0, 1), (1, -1, 1))])
def test_rt_predictor_bad_translation_normalisation(mean, scale):
    with pytest.raises(ValueError, match="translation_mean and translation_scale"):
        RTPredictor(16, num_classes=2, translation_mean=mean, translation_scale=scale)


def test_abc_predictor_shape():
    assert ABCPredictor(8, num_classes=3)(torch.randn(2, 8, 14, 14)).shape == (2, 3, 3, 14, 14)


# --- Uni6DTransform ----------------------------------------------------------------------------


def small_frame(height=24, width=32):
    torch.manual_seed(0)
    rgb = torch.rand(3, height, width)
    v, u = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    depth = 0.5 + 0.01 * u + 0.02 * v  # a tilted plane
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])
    return encode_rgbd(rgb, depth.float(), K)


def test_transform_normalises_every_channel_without_resizing():
    config = ChannelConfig()
    frame = small_frame()
    transform = Uni6DTransform(24, 32, config, size_divisible=1).eval()
    images, _ = transform([frame])
    mean, std = torch.tensor(config.image_mean), torch.tensor(config.image_std)
    expected = (network_input(frame, config) - mean[:, None, None]) / std[:, None, None]
    assert images.tensors.shape == (1, config.num_channels, 24, 32)
    torch.testing.assert_close(images.tensors[0], expected)


@pytest.mark.parametrize("sizes", [[(24, 32)], [(24, 32), (20, 30)], [(20, 30)]])
def test_transform_batches_as_torchvision(sizes):
    """One image of a multiple of size_divisible is batched as a view of itself; the batch is torchvision's."""
    config = ChannelConfig()
    transform = Uni6DTransform(24, 32, config, size_divisible=8).eval()
    normalised = [transform.normalize(small_frame(*size)) for size in sizes]
    batch = transform.batch_images(normalised, size_divisible=8)
    expected = GeneralizedRCNNTransform.batch_images(transform, normalised, size_divisible=8)
    assert batch.shape == expected.shape and torch.equal(batch, expected)
    assert (batch.data_ptr() == normalised[0].data_ptr()) == (sizes == [(24, 32)])
    # at scale 1 the resize returns its input; equal to torchvision's resizing of the RGB channels
    resized, _ = transform.resize(normalised[0])
    rgb, _ = GeneralizedRCNNTransform.resize(transform, normalised[0][:3])
    if sizes == [(24, 32)]:
        assert resized is normalised[0] and torch.equal(rgb, normalised[0][:3])


def test_transform_resizes_rgb_bilinear_and_geometry_nearest():
    config = ChannelConfig()
    frame = small_frame()
    height, width = 24, 32
    coords = torch.stack((frame[FRAME_LAYOUT.uv][0], frame[FRAME_LAYOUT.uv][1], torch.zeros(height, width)))
    masks = torch.zeros(1, height, width, dtype=torch.uint8)
    masks[0, 6:18, 8:20] = 1
    target = {
        "boxes": torch.tensor([[8.0, 6.0, 20.0, 18.0]]),
        "labels": torch.tensor([1]),
        "masks": masks,
        "rotations": torch.eye(3)[None],
        "translations": torch.tensor([[0.1, 0.2, 0.5]]),
        "obj_coords": coords,
    }
    transform = Uni6DTransform(60, 200, config, size_divisible=1)  # upsample 2.5x
    images, (resized,) = transform([frame], [target])
    mean, std = torch.tensor(config.image_mean)[:, None, None], torch.tensor(config.image_std)[:, None, None]
    x = images.tensors[0] * std + mean
    assert x.shape == (config.num_channels, 60, 80)
    names = config.names
    u, v = x[names.index("u")], x[names.index("v")]
    # nearest: every resized u, v is one of the captured pixels' integers
    torch.testing.assert_close(u, u.round(), atol=1e-3, rtol=0)
    assert set(u.round().long().unique().tolist()) <= set(range(width))
    # bilinear RGB: new in-between values appear
    red = x[names.index("red")]
    assert not torch.isin(red.round(decimals=4), frame[0].round(decimals=4)).all()
    # obj_coords and masks use the same nearest sampling as the geometry channels
    torch.testing.assert_close(resized["obj_coords"][0], u, atol=1e-3, rtol=0)
    torch.testing.assert_close(resized["obj_coords"][1], v, atol=1e-3, rtol=0)
    assert resized["masks"].shape == (1, 60, 80)
    on = resized["masks"][0].bool()
    assert ((u[on] >= 8) & (u[on] < 20) & (v[on] >= 6) & (v[on] < 18)).all()
    # normals are computed at the captured resolution: no degenerate (zero) normal inside the plane
    normals = x[names.index("normal_x") : names.index("normal_z") + 1]
    assert (normals[:, 5:-5, 5:-5].norm(dim=0) > 0.99).all()
    # boxes scale, poses stay
    torch.testing.assert_close(resized["boxes"], torch.tensor([[20.0, 15.0, 50.0, 45.0]]))
    assert resized["rotations"] is target["rotations"] and resized["translations"] is target["translations"]


@settings(max_examples=60, deadline=None)
@given(
    size=st.tuples(st.integers(1, 90), st.integers(1, 90)),
    resized=st.tuples(st.integers(1, 200), st.integers(1, 200)),
)
def test_nearest_resize_gathers_the_pixels_of_interpolate(size, resized):
    """Bit for bit what eager ``interpolate(mode="nearest")`` gives, at exact and inexact scales,
    so the eager model's outputs stay as they were while ONNX now picks the same pixels."""
    values = torch.rand(2, *size)
    expected = torch.nn.functional.interpolate(values[None], size=resized, mode="nearest")[0]
    assert torch.equal(resize_nearest(values, resized), expected)


def test_nearest_resize_checks_its_input():
    with pytest.raises(ValueError, match=r"\[C, H, W\].*\[1, 2, 4, 4\]"):
        resize_nearest(torch.zeros(1, 2, 4, 4), (2, 2))


def test_transform_multiscale_min_size():
    transform = Uni6DTransform((24, 36, 48), 400, ChannelConfig.parse("rgbd+uv"), size_divisible=1).train()
    frame = small_frame()
    sizes = set()
    for seed in range(12):
        torch.manual_seed(seed)
        images, _ = transform([frame])
        sizes.add(tuple(images.tensors.shape[-2:]))
    assert sizes == {(24, 32), (36, 48), (48, 64)}
    transform.eval()
    assert transform([frame])[0].tensors.shape[-2:] == (48, 64)  # eval uses the last


def test_transform_refuses_wrong_channels():
    """The model checks its frames at entry (tests/test_input_validation.py); the transform
    alone still names the layout through network_input's own check."""
    transform = Uni6DTransform(24, 32, ChannelConfig())
    with pytest.raises(ValueError, match="red, green, blue, depth, u, v, x, y"):
        transform([torch.rand(4, 24, 32)])
