"""The Uni6D model end to end: training losses, validation, eval outputs, checkpoints, builders.

Scenes are rendered analytically (conftest's ``make_scene``): cuboids with known poses in front
of a plane, seen by a pinhole camera, so depth, masks, boxes and object coordinates are exact.
"""

import io
from concurrent.futures import ThreadPoolExecutor
import math
import threading
import warnings

import numpy as np
import pytest
import torch
import torchvision


from conftest import FEW_PROPOSALS, Primitive, make_scene
from uni6d_tv.frame import FRAME_LAYOUT, ChannelConfig
from uni6d_tv.geometry import quaternion_to_rotation_matrix
from uni6d_tv.models import Uni6D, uni6d_resnet18_fpn, uni6d_resnet50_fpn
from uni6d_tv.engine.checkpoint import load_state
from uni6d_tv.tv_tensors import RGBDFrame

# --- synthetic scenes --------------------------------------------------------------------------

HALF_EXTENTS = {1: (0.05, 0.035, 0.025), 2: (0.03, 0.03, 0.03)}  # class 2, a cube, is symmetric
SYMMETRIC = [2]
NUM_CLASSES = 3
MODEL_TARGET_KEYS = ("boxes", "labels", "masks", "rotations", "translations", "obj_coords")


def rotation(axis, angle_deg):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    a = math.radians(angle_deg)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * cross + (1 - math.cos(a)) * cross @ cross


def cuboid_points(half_extents, n=6):
    """Points on the cuboid's surface: an n x n grid on each face."""
    g = np.linspace(-1, 1, n)
    a, b = [x.ravel() for x in np.meshgrid(g, g)]
    faces = []
    for axis in range(3):
        for sign in (-1, 1):
            p = np.zeros((a.size, 3))
            others = [i for i in range(3) if i != axis]
            p[:, axis], p[:, others[0]], p[:, others[1]] = sign, a, b
            faces.append(p)
    return np.unique(np.concatenate(faces), axis=0) * np.asarray(half_extents)


OBJECT_POINTS = {label: cuboid_points(h) for label, h in HALF_EXTENTS.items()}


def render_scene(objects, height=64, width=80, focal=110.0, plane_depth=0.9):
    """Cuboids ``[(label, R, t), ...]`` before a fronto-parallel plane, by conftest's ``make_scene``.

    Returns the encode_rgbd frame and a target dict with torchvision's keys and the pose keys.
    """
    K = torch.tensor([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]], dtype=torch.float64)
    cuboids = [
        Primitive("cuboid", HALF_EXTENTS[n], torch.from_numpy(R), torch.from_numpy(t), n) for n, R, t in objects
    ]
    plane = (torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), plane_depth)
    scene = make_scene(height, width, K=K, objects=cuboids, plane=plane, hole_fraction=0.0)
    return scene.frame, {key: scene.target[key] for key in MODEL_TARGET_KEYS}


SCENE_A = [
    (1, rotation((1, 2, 0.5), 35), np.array([-0.07, 0.01, 0.5])),
    (2, rotation((0, 1, 1), 50), np.array([0.08, -0.02, 0.55])),
]
SCENE_B = [(1, rotation((0.3, -1, 0.2), -60), np.array([0.02, 0.03, 0.6]))]

FAST = dict(
    min_size=64,
    max_size=128,
    **FEW_PROPOSALS,
    box_detections_per_img=8,
    box_score_thresh=0.0,
    num_model_points=64,
)


def light_heads(num_classes=NUM_CLASSES, width=32, representation=128):
    """Narrow box, mask, RT and abc heads: the default 256-channel heads dominate CPU time."""
    return dict(num_classes=num_classes, representation_size=representation, mask_head_layers=(width,) * 4)


def small_model(seed=0, default_heads=False, **kwargs):
    torch.manual_seed(seed)
    options = dict(FAST, weights_backbone=None, object_points=OBJECT_POINTS, symmetric_classes=SYMMETRIC)
    options.update(dict(num_classes=NUM_CLASSES) if default_heads else light_heads())
    options.update(kwargs)
    return uni6d_resnet18_fpn(**options)


@pytest.fixture(scope="module")
def batch():
    scenes = [render_scene(SCENE_A), render_scene(SCENE_B)]
    return [f for f, _ in scenes], [t for _, t in scenes]


@pytest.fixture(scope="module")
def model():
    return small_model()


def empty_target(height=64, width=80):
    return {
        "boxes": torch.zeros((0, 4)),
        "labels": torch.zeros((0,), dtype=torch.int64),
        "masks": torch.zeros((0, height, width), dtype=torch.uint8),
        "rotations": torch.zeros((0, 3, 3)),
        "translations": torch.zeros((0, 3)),
        "obj_coords": torch.zeros((3, height, width)),
    }


# --- the scene itself --------------------------------------------------------------------------


def test_scene_is_consistent(batch):
    """Back-projected depth at each instance's pixels is R obj_coords + t (the renderer is right)."""
    frames, targets = batch
    for frame, target in zip(frames, targets):
        camera = torch.cat((frame[FRAME_LAYOUT.xy], frame[FRAME_LAYOUT.depth : FRAME_LAYOUT.depth + 1]))
        for mask, R, t in zip(target["masks"], target["rotations"], target["translations"]):
            on = mask.bool()
            assert on.sum() > 50
            predicted = R @ target["obj_coords"][:, on] + t[:, None]
            torch.testing.assert_close(predicted, camera[:, on], atol=1e-4, rtol=0)


# --- training ----------------------------------------------------------------------------------


def test_training_losses_finite(batch):
    """With the default (full-width) heads."""
    frames, targets = batch
    model = small_model(default_heads=True)
    assert model.roi_heads.rt_head.fc6.out_features == 1024
    assert model.roi_heads.abc_predictor.coords.out_channels == 3 * NUM_CLASSES
    model.train()
    losses = model(frames, targets)
    torchvision_losses = {"loss_classifier", "loss_box_reg", "loss_mask", "loss_objectness", "loss_rpn_box_reg"}
    assert set(losses) == torchvision_losses | {"loss_rt", "loss_abc"}
    assert all(torch.isfinite(v) and v.ndim == 0 for v in losses.values())
    assert losses["loss_rt"] > 0.1  # the untrained head predicts t = (0, 0, depth_mean 1 m): ~0.5 m off
    assert losses["loss_abc"] > 0
    sum(losses.values()).backward()
    rt = model.roi_heads.rt_predictor
    assert rt.translation.weight.grad.abs().sum() > 0 and rt.quaternion.weight.grad.abs().sum() > 0
    assert model.roi_heads.abc_predictor.coords.weight.grad.abs().sum() > 0
    assert model.backbone.body.conv1.weight.grad[:, 3:].abs().sum() > 0  # the extra channels learn


def loss_rt_history(model, frame, target, steps):
    """``loss_rt`` over ``steps`` Adam steps of ``model`` on one scene (all losses trained)."""
    model.train()
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-4)
    history = []
    for _ in range(steps):
        losses = model([frame], [target])
        history.append(losses["loss_rt"].item())
        optimizer.zero_grad()
        sum(losses.values()).backward()
        optimizer.step()
    assert all(math.isfinite(x) for x in history)
    return history


def test_few_steps_reduce_loss_rt():
    frame, target = render_scene(SCENE_A)  # one fixed scene, with a symmetric (ADD-S) object
    history = loss_rt_history(small_model(seed=1), frame, target, steps=10)
    assert min(history[-3:]) < 0.35 * history[0], history


def test_fpn_channels_set_the_width_of_every_head():
    model = small_model(fpn_channels=48)
    heads = model.roi_heads
    assert model.backbone.out_channels == 48
    assert {block[0].out_channels for block in model.backbone.fpn.layer_blocks} == {48}
    assert model.rpn.head.conv[0][0].in_channels == 48
    assert heads.box_head.fc6.in_features == 48 * 7 * 7
    assert heads.mask_head[0][0].in_channels == heads.abc_head[0][0].in_channels == 48
    assert heads.rt_head.fc6.in_features == (48 + len(heads.rt_input_channels)) * 7 * 7
    # torchvision's freezing is kept: without weights every layer trains
    assert all(p.requires_grad for p in model.backbone.body.parameters())
    with pytest.raises(ValueError, match="fpn_channels must be a positive integer"):
        small_model(fpn_channels=0)
    # a checkpoint records the width through its spec; weights of another width are refused
    small_model(seed=1, fpn_channels=48).load_state_dict(model.state_dict())
    with pytest.raises(ValueError, match="do not fit"):
        load_state(small_model(), model.state_dict(), source="a 48-channel checkpoint")


def test_empty_targets_give_zero_pose_losses(model):
    frame, _ = render_scene(SCENE_B)
    model.train()
    losses = model([frame, frame.clone()], [empty_target(), empty_target()])
    for key in ("loss_box_reg", "loss_rpn_box_reg", "loss_mask", "loss_rt", "loss_abc"):
        assert losses[key].item() == 0.0, key
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert model.roi_heads.rt_predictor.translation.weight.grad is not None  # still connected
    model.zero_grad()


def test_mixed_empty_and_full_targets(model, batch):
    frames, targets = batch
    model.train()
    losses = model(frames, [targets[0], empty_target()])
    assert all(torch.isfinite(v) for v in losses.values())
    assert losses["loss_rt"] > 0


def test_loss_weights_scale_losses(model, batch):
    frames, targets = batch
    model.train()

    def losses_with(**weights):
        model.set_loss_weights(**dict(dict(rt=1.0, abc=1.0, mask=1.0, box=1.0, rpn=1.0), **weights))
        torch.manual_seed(7)
        with torch.no_grad():
            return model(frames, targets)

    plain = losses_with()
    weighted = losses_with(rt=5.0, mask=0.0, rpn=2.0)
    torch.testing.assert_close(weighted["loss_rt"], 5 * plain["loss_rt"])
    torch.testing.assert_close(weighted["loss_objectness"], 2 * plain["loss_objectness"])
    torch.testing.assert_close(weighted["loss_rpn_box_reg"], 2 * plain["loss_rpn_box_reg"])
    assert weighted["loss_mask"].item() == 0.0
    torch.testing.assert_close(weighted["loss_classifier"], plain["loss_classifier"])
    assert model.loss_weights == dict(rt=5.0, abc=1.0, mask=0.0, box=1.0, rpn=2.0)
    with pytest.raises(ValueError, match="unknown loss weights"):
        model.set_loss_weights(pose=1.0)
    with pytest.raises(ValueError, match="non-negative"):
        model.set_loss_weights(rt=-1.0)
    model.set_loss_weights(rt=1.0, abc=1.0, mask=1.0, box=1.0, rpn=1.0)


def test_loss_weights_at_construction():
    model = small_model(loss_weights={"rt": 3.0, "box": 0.5})
    assert model.loss_weights == dict(rt=3.0, abc=1.0, mask=1.0, box=0.5, rpn=1.0)


def test_multiscale_training_min_size_tuple(batch):
    frames, targets = batch
    model = small_model(min_size=(64, 72, 80))
    model.train()
    losses = model(frames, targets)
    assert all(torch.isfinite(v) for v in losses.values())


# --- torchvision's validation behaviour --------------------------------------------------------


def test_training_without_targets_raises(model, batch):
    model.train()
    with pytest.raises(TypeError, match="needs targets in training"):
        model(batch[0])


@pytest.mark.parametrize("boxes", [torch.rand(4), torch.rand(1, 5)])
def test_bad_box_shapes_raise(model, batch, boxes):
    model.train()
    with pytest.raises(ValueError, match=r"targets\[0\]\['boxes'\] must be \[N, 4\]"):
        model(batch[0][:1], [dict(batch[1][0], boxes=boxes)])


def test_degenerate_boxes_raise(model, batch):
    model.train()
    target = dict(batch[1][1], boxes=torch.tensor([[10.0, 20.0, 10.0, 40.0]]))
    with pytest.raises(ValueError, match="positive height and width"):
        model(batch[0][1:], [target])


def test_inputs_are_not_mutated(model, batch):
    frames, targets = batch
    frames_before = [f.clone() for f in frames]
    targets_before = [{k: v.clone() for k, v in t.items()} for t in targets]
    model.train()
    model(frames, targets)
    model.eval()
    with torch.no_grad():
        model(frames)
    for f, before in zip(frames, frames_before):
        assert type(f) is RGBDFrame
        torch.testing.assert_close(f, before, rtol=0, atol=0)
    for t, before in zip(targets, targets_before):
        assert set(t) == set(before)
        for key in t:
            torch.testing.assert_close(t[key], before[key], rtol=0, atol=0)


def test_batches_of_different_image_sizes(model):
    small, small_target = render_scene(SCENE_B, height=56, width=100)
    large, large_target = render_scene(SCENE_A, height=80, width=72)
    model.train()
    losses = model([small, large], [small_target, large_target])
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    with torch.no_grad():
        outputs = model([small, large])
    assert outputs[0]["masks"].shape[-2:] == (56, 100)
    assert outputs[1]["masks"].shape[-2:] == (80, 72)


# --- inference ---------------------------------------------------------------------------------


def test_eval_outputs(model, batch):
    model.eval()
    with torch.no_grad():
        outputs = model(batch[0])
    assert len(outputs) == 2
    for out in outputs:
        n = out["boxes"].shape[0]
        assert n > 0
        assert set(out) == {"boxes", "labels", "scores", "masks", "rotations", "translations", "quaternions",
                            "rotations_rt", "translations_rt", "pose_fallback"}  # fmt: skip
        shapes = {"rotations": (n, 3, 3), "translations": (n, 3), "quaternions": (n, 4), "masks": (n, 1, 64, 80)}
        for key, shape in shapes.items():
            assert out[key].shape == shape, key
            assert out[key].dtype == torch.float32, key
        R = out["rotations"]
        torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand(n, 3, 3), atol=1e-5, rtol=0)
        torch.testing.assert_close(torch.linalg.det(R), torch.ones(n), atol=1e-5, rtol=0)
        q = out["quaternions"]
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(n), atol=1e-5, rtol=0)
        assert (q[:, 0] >= 0).all()


def test_one_eval_model_serves_four_threads_at_once(batch):
    """Nothing of a pass is kept on the modules: concurrent calls give the sequential outputs."""
    model = small_model().eval()
    frames = [batch[0][0], batch[0][1], batch[0][0].flip(-1), batch[0][1].flip(-2)]
    with torch.no_grad():
        sequential = [model([f])[0] for f in frames]
        barrier = threading.Barrier(len(frames))

        def predict(frame):
            barrier.wait()
            with torch.no_grad():  # grad mode is per thread: the pool's threads do not inherit it
                return model([frame])[0]

        with ThreadPoolExecutor(len(frames)) as pool:
            concurrent = list(pool.map(predict, frames))
    for seq, con in zip(sequential, concurrent):
        assert seq.keys() == con.keys()
        for key in seq:
            torch.testing.assert_close(con[key], seq[key], rtol=0, atol=0, msg=key)


def test_rotations_agree_with_quaternions_wxyz(model, batch):
    model.eval()
    # perturb the quaternion branch so predictions are far from the identity it starts at
    with torch.no_grad():
        saved = model.roi_heads.rt_predictor.quaternion.bias.clone()
        model.roi_heads.rt_predictor.quaternion.bias.copy_(torch.randn_like(saved))
        out = model(batch[0][:1])[0]
        model.roi_heads.rt_predictor.quaternion.bias.copy_(saved)
    w, x, y, z = out["quaternions"].unbind(-1)
    # the rotation of (w, x, y, z) about axis (x, y, z): R[0, 1] = 2(xy - wz), R[1, 0] = 2(xy + wz)
    torch.testing.assert_close(out["rotations"][:, 0, 1], 2 * (x * y - w * z), atol=1e-5, rtol=0)
    torch.testing.assert_close(out["rotations"][:, 1, 0], 2 * (x * y + w * z), atol=1e-5, rtol=0)
    torch.testing.assert_close(quaternion_to_rotation_matrix(out["quaternions"]), out["rotations"], atol=1e-5, rtol=0)
    assert not torch.allclose(out["rotations"], torch.eye(3).expand_as(out["rotations"]), atol=1e-2)


def test_obj_coords_only_when_asked(model, batch):
    model.eval()
    with torch.no_grad():
        assert "obj_coords" not in model(batch[0][:1])[0]
        model.return_obj_coords = True
        out = model(batch[0][:1])[0]
        model.return_obj_coords = False
    n = out["boxes"].shape[0]
    assert out["obj_coords"].shape == (n, 3, 14, 14) and out["obj_coords"].dtype == torch.float32


def test_is_a_maskrcnn(model):
    assert isinstance(model, torchvision.models.detection.MaskRCNN)


# --- checkpoints -------------------------------------------------------------------------------


def test_state_dict_roundtrip_reproduces_outputs(model, batch):
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    buffer.seek(0)
    state = torch.load(buffer, weights_only=True)
    assert "roi_heads.object_points" in state and state["roi_heads.object_points"].shape == (NUM_CLASSES, 64, 3)
    # a model built without object_points takes the checkpoint's
    other = small_model(seed=123, object_points=None)
    other.load_state_dict(state)
    torch.testing.assert_close(other.object_points, model.object_points)
    torch.testing.assert_close(other.roi_heads.symmetric, model.roi_heads.symmetric)
    model.eval()
    other.eval()
    with torch.no_grad():
        expected, actual = model(batch[0]), other(batch[0])
    for e, a in zip(expected, actual):
        assert set(e) == set(a)
        for key in e:
            torch.testing.assert_close(a[key], e[key])


def test_checkpoint_from_other_channel_config_is_refused():
    source = small_model(channels="rgbd+uv")
    target = small_model(channels="rgbd+uv+xy+pe+nrm")
    before = {k: v.clone() for k, v in target.state_dict().items() if isinstance(v, torch.Tensor)}
    with pytest.raises(ValueError) as info:
        target.load_state_dict(source.state_dict())
    message = str(info.value)
    assert ChannelConfig.parse("rgbd+uv").describe() in message
    assert ChannelConfig().describe() in message
    for key, value in target.state_dict().items():
        if isinstance(value, torch.Tensor):
            torch.testing.assert_close(value, before[key], rtol=0, atol=0)  # nothing was loaded


def test_checkpoint_with_other_normalisation_is_refused():
    source = small_model(channels=ChannelConfig(depth_mean=2.0))
    with pytest.raises(ValueError, match="depth_mean"):
        small_model().load_state_dict(source.state_dict())


# --- bad input ---------------------------------------------------------------------------------


def test_wrong_channel_count_names_the_layout(model, batch):
    model.eval()
    rgb_only = batch[0][0][:3].as_subclass(torch.Tensor)
    with pytest.raises(ValueError) as info:
        model([rgb_only])
    message = str(info.value)
    assert ", ".join(FRAME_LAYOUT.names) in message
    assert model.channels.describe() in message
    assert "encode_rgbd" in message


@pytest.mark.parametrize("key", ["rotations", "translations", "obj_coords"])
def test_missing_pose_target_names_the_key(model, batch, key):
    frames, targets = batch
    model.train()
    broken = [dict(targets[0]), targets[1]]
    del broken[0][key]
    with pytest.raises(ValueError, match=repr(key)):
        model(frames, broken)


def test_pose_target_shape_checked(model, batch):
    frames, targets = batch
    model.train()
    broken = dict(targets[0], translations=targets[0]["translations"][:1])
    with pytest.raises(ValueError, match="translations"):
        model(frames[:1], [broken])


def test_pose_target_rotations_must_be_rotations(model, batch):
    frames, targets = batch
    model.train()
    broken = dict(targets[0], rotations=-targets[0]["rotations"])  # det -1
    with pytest.raises(ValueError, match="rotation matrices"):
        model(frames[:1], [broken])


def test_obj_coords_size_must_match_image(model, batch):
    frames, targets = batch
    model.train()
    broken = dict(targets[0], obj_coords=targets[0]["obj_coords"][:, :-1])
    with pytest.raises(ValueError, match="obj_coords"):
        model(frames[:1], [broken])


@pytest.mark.parametrize(
    "points, match",
    [
        ([None, OBJECT_POINTS[1]], "2 entries"),
        (torch.zeros(4, 10, 3), "4 entries"),
        ({1: OBJECT_POINTS[1]}, r"missing \[2\]"),
        ({1: OBJECT_POINTS[1], 2: OBJECT_POINTS[2], 3: OBJECT_POINTS[2]}, r"unknown \[3\]"),
        ({1: OBJECT_POINTS[1] * 1000, 2: OBJECT_POINTS[2]}, "millimetres"),
        ({1: np.zeros((5, 2)), 2: OBJECT_POINTS[2]}, r"\[n, 3\]"),
    ],
)
def test_object_points_not_matching_classes_refused(points, match):
    with pytest.raises(ValueError, match=match):
        small_model(object_points=points)


def test_object_points_resampled_deterministically():
    dense = np.random.default_rng(0).uniform(-0.05, 0.05, size=(300, 3))
    a = small_model(object_points=[None, dense, OBJECT_POINTS[2][:10]])
    b = small_model(object_points={2: OBJECT_POINTS[2][:10], 1: torch.from_numpy(dense)})
    torch.testing.assert_close(a.object_points, b.object_points)
    assert a.object_points.shape == (NUM_CLASSES, 64, 3)
    # the resampled points are the given ones
    given = torch.from_numpy(dense).float()
    exact = "donot_use_mm_for_euclid_dist"
    assert torch.cdist(a.object_points[1], given, compute_mode=exact).min(dim=1).values.max() < 1e-6
    assert (a.object_points[0] == 0).all()


def test_training_without_object_points_is_refused(batch):
    model = small_model(object_points=None)
    model.train()
    with pytest.raises(ValueError, match="object_points"):
        model(*batch)


def test_symmetric_classes_validated():
    with pytest.raises(ValueError, match="symmetric_classes"):
        small_model(symmetric_classes=[0])
    with pytest.raises(ValueError, match="symmetric_classes"):
        small_model(symmetric_classes=[NUM_CLASSES])


def test_image_mean_is_refused():
    with pytest.raises(TypeError, match="ChannelConfig"):
        small_model(image_mean=[0.5] * 27)


# --- builders, registration and offline weights ------------------------------------------------


def test_resnet50_builder_small_images(batch):
    frames, targets = batch
    torch.manual_seed(0)
    options = dict(FAST, box_batch_size_per_image=8)  # default heads: few RoIs keep them cheap
    model = uni6d_resnet50_fpn(
        weights_backbone=None, object_points=OBJECT_POINTS, symmetric_classes=SYMMETRIC, **options
    )
    assert model.roi_heads.box_predictor.cls_score.out_features == NUM_CLASSES  # from object_points
    assert model.backbone.body.conv1.in_channels == ChannelConfig().num_channels
    model.train()
    losses = model(frames[:1], targets[:1])
    assert all(torch.isfinite(v) for v in losses.values())
    model.eval()
    with torch.no_grad():
        out = model(frames[1:])[0]
    assert out["rotations"].shape == (out["boxes"].shape[0], 3, 3)


def test_get_model_registration():
    assert {"uni6d_resnet50_fpn", "uni6d_resnet18_fpn"} <= set(torchvision.models.list_models())
    model = torchvision.models.get_model(
        "uni6d_resnet18_fpn", weights_backbone=None, num_classes=NUM_CLASSES, channels="rgbd+uv", **FAST
    )
    assert isinstance(model, Uni6D)
    assert model.channels == ChannelConfig.parse("rgbd+uv")
    assert model.backbone.body.conv1.in_channels == 6
    weights_enum = torchvision.models.get_model_weights("uni6d_resnet50_fpn")
    assert weights_enum.__name__ == "Uni6D_ResNet50_FPN_Weights"
    assert len(weights_enum) == 0  # no trained weights are published, so none are pretended
    with pytest.raises(ValueError, match="no trained"):
        uni6d_resnet18_fpn(weights="COCO_V1", weights_backbone=None)


@pytest.fixture()
def hub_dir(tmp_path):
    previous = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path))
    yield tmp_path
    torch.hub.set_dir(previous)


def test_offline_imagenet_backbone_from_hub_cache(hub_dir):
    torch.manual_seed(5)
    imagenet = torchvision.models.resnet18().state_dict()
    filename = torchvision.models.ResNet18_Weights.IMAGENET1K_V1.url.rsplit("/", 1)[-1]
    (hub_dir / "checkpoints").mkdir()
    torch.save(imagenet, hub_dir / "checkpoints" / filename)

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the cached file is found: no warning
        model = uni6d_resnet18_fpn(num_classes=NUM_CLASSES, **FAST)
    body = model.backbone.body
    torch.testing.assert_close(body.conv1.weight[:, :3], imagenet["conv1.weight"], rtol=0, atol=0)
    extra = body.conv1.weight[:, 3:]
    assert extra.abs().sum() > 0 and not torch.equal(extra[:, :3], imagenet["conv1.weight"])
    bound = math.sqrt(6 / (64 * 7 * 7))  # kaiming-uniform, fan_out, relu gain
    assert extra.abs().max() <= bound
    torch.testing.assert_close(body.layer3[0].conv1.weight, imagenet["layer3.0.conv1.weight"], rtol=0, atol=0)
    # ImageNet weights: torchvision's frozen layers, but conv1 trains
    assert isinstance(body.bn1, torchvision.ops.FrozenBatchNorm2d)
    assert body.conv1.weight.requires_grad
    assert not body.layer1[0].conv1.weight.requires_grad
    assert body.layer2[0].conv1.weight.requires_grad

    explicit = uni6d_resnet18_fpn(
        num_classes=NUM_CLASSES, weights_backbone="IMAGENET1K_V1", trainable_backbone_layers=0, **FAST
    )
    assert explicit.backbone.body.conv1.weight.requires_grad  # even with no trainable layers
    torch.testing.assert_close(explicit.backbone.body.conv1.weight[:, :3], imagenet["conv1.weight"], rtol=0, atol=0)


def test_missing_backbone_weights(hub_dir):
    expected_path = hub_dir / "checkpoints" / "resnet18-f37072fd.pth"
    with pytest.raises(FileNotFoundError) as info:
        uni6d_resnet18_fpn(num_classes=NUM_CLASSES, weights_backbone=torchvision.models.ResNet18_Weights.IMAGENET1K_V1)
    assert str(expected_path) in str(info.value) and "weights_backbone=None" in str(info.value)

    with pytest.warns(UserWarning, match="from scratch") as record:
        model = uni6d_resnet18_fpn(num_classes=NUM_CLASSES, **FAST)
    assert str(expected_path) in str(record[0].message)
    assert isinstance(model.backbone.body.bn1, torch.nn.BatchNorm2d)
    assert all(p.requires_grad for p in model.backbone.body.parameters())

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        uni6d_resnet18_fpn(num_classes=NUM_CLASSES, weights_backbone=None, **FAST)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_trains_and_predicts_on_cuda(batch):
    frames, targets = batch
    model = small_model().cuda()
    frames = [f.cuda() for f in frames]
    targets = [{k: v.cuda() for k, v in t.items()} for t in targets]
    model.train()
    losses = model(frames, targets)
    assert all(v.is_cuda and torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    model.eval()
    model.return_obj_coords = True
    with torch.no_grad():
        out = model(frames)[0]
    assert all(v.is_cuda for v in out.values())
