"""Hostile input to the model, its frames and its recipe (issue 12, items 1, 2, 4, 8, 10, 11, 13).

Each test feeds one bad input that 0.2.0 accepted (or crashed on) and asserts the clear error.
The model is tiny (ResNet-18, narrow heads, few proposals) and built once for the module.
"""

import math

import numpy as np
import pytest
import torch

from conftest import FEW_PROPOSALS, make_scene
from uni6d_tv.engine.checkpoint import load_model
from uni6d_tv.engine.model_spec import ModelSpec, check_model_kwargs
from uni6d_tv.frame import ChannelConfig, encode_rgbd
from uni6d_tv.models import uni6d_resnet18_fpn
from uni6d_tv.transforms import Uni6DPresetTrain

NUM_CLASSES = 21  # make_scene draws labels 1..20


def tiny_model():
    torch.manual_seed(0)
    points = {c: 0.03 * torch.randn(20, 3) for c in range(1, NUM_CLASSES)}
    return uni6d_resnet18_fpn(
        num_classes=NUM_CLASSES,
        weights_backbone=None,
        object_points=points,
        num_model_points=16,
        representation_size=32,
        mask_head_layers=(8,),
        min_size=48,
        max_size=64,
        **FEW_PROPOSALS,
    )


@pytest.fixture(scope="module")
def model():
    return tiny_model().train()


@pytest.fixture(scope="module")
def sample():
    scene = make_scene(48, 64, seed=3, num_objects=2)
    return scene.frame, scene.target


def train_with(model, frame, target, **changes):
    target = dict(target, **changes)
    return model([frame], [target])


# --- item 1: a NaN box used to kill Python with SIGSEGV in roi_align ------------------------------


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_box_is_refused(model, sample, value):
    frame, target = sample
    boxes = target["boxes"].clone()
    boxes[1, 2] = value
    with pytest.raises(ValueError, match=r"targets\[0\]\['boxes'\] must be finite"):
        train_with(model, frame, target, boxes=boxes)


def test_far_away_box_is_refused(model, sample):
    frame, target = sample
    boxes = target["boxes"].clone()
    boxes[0, 2:] = 1e30
    with pytest.raises(ValueError, match=r"\['boxes'\] must lie near the 64x48 image"):
        train_with(model, frame, target, boxes=boxes)


# --- item 2: more boxes than masks gave losses from memory outside the array -------------------


def test_more_boxes_than_masks_is_refused(model, sample):
    frame, target = sample
    with pytest.raises(ValueError, match=r"targets\[0\]\['masks'\] must be \[N=2, H, W\] \(one per box\), got \[1, "):
        train_with(model, frame, target, masks=target["masks"][:1])


@pytest.mark.parametrize("key, rows", [("labels", 1), ("rotations", 3), ("translations", 1)])
def test_counts_must_match_the_boxes(model, sample, key, rows):
    frame, target = sample
    value = target[key][:rows] if rows < 2 else torch.cat([target[key], target[key][:1]])
    with pytest.raises(ValueError, match=rf"targets\[0\]\['{key}'\] must be .* \(one per box\)"):
        train_with(model, frame, target, **{key: value})


def test_masks_must_have_the_image_size(model, sample):
    frame, target = sample
    with pytest.raises(ValueError, match=r"\['masks'\] must have the image's H, W = \[48, 64\]"):
        train_with(model, frame, target, masks=target["masks"][:, :-1], obj_coords=target["obj_coords"][:, :-1])


def test_mask_values_must_be_binary(model, sample):
    frame, target = sample
    with pytest.raises(ValueError, match=r"\['masks'\] must hold 0 or 1"):
        train_with(model, frame, target, masks=target["masks"] * 255)


# --- item 10: model targets and frames ---------------------------------------------------------


@pytest.mark.parametrize("label, shown", [(NUM_CLASSES, NUM_CLASSES), (0, 0), (-3, -3)])
def test_labels_outside_the_classes_are_refused(model, sample, label, shown):
    frame, target = sample
    labels = target["labels"].clone()
    labels[0] = label
    with pytest.raises(ValueError, match=rf"\['labels'\] must be object class ids 1..{NUM_CLASSES - 1}.*{shown}"):
        train_with(model, frame, target, labels=labels)


@pytest.mark.parametrize("key", ["translations", "obj_coords", "rotations"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_pose_targets_are_refused(model, sample, key, value):
    frame, target = sample
    broken = target[key].clone()
    broken.view(-1)[0] = value
    with pytest.raises(ValueError, match=rf"targets\[0\]\['{key}'\] must be finite"):
        train_with(model, frame, target, **{key: broken})


def test_translations_in_millimetres_are_flagged(model, sample):
    frame, target = sample
    with pytest.raises(ValueError, match=r"\['translations'\] reach .* expected metres"):
        train_with(model, frame, target, translations=target["translations"] * 1000)


def test_obj_coords_in_millimetres_are_flagged(model, sample):
    frame, target = sample
    with pytest.raises(ValueError, match=r"\['obj_coords'\] reach .* expected metres"):
        train_with(model, frame, target, obj_coords=target["obj_coords"] * 1000)


def test_rotations_must_be_proper_within_1e_3(model, sample):
    frame, target = sample
    scaled = target["rotations"].clone()
    scaled[1] *= 1.002  # R R^T - I = 0.004
    with pytest.raises(ValueError, match=r"\['rotations'\] must be rotation matrices .* box 1"):
        train_with(model, frame, target, rotations=scaled)


@pytest.mark.parametrize("key", ["labels", "boxes"])
def test_missing_key_names_it(model, sample, key):
    frame, target = sample
    broken = {k: v for k, v in target.items() if k != key}
    with pytest.raises(ValueError, match=rf"should have a '{key}' key .* targets\[1\] has"):
        model([frame, frame], [target, broken])


def test_one_target_per_image(model, sample):
    frame, target = sample
    with pytest.raises(ValueError, match="got 1 targets for 2 images"):
        model([frame, frame], [target])


def test_float64_frame_names_the_dtype(model, sample):
    frame, target = sample
    with pytest.raises(TypeError, match=r"images\[0\] is torch.float64 but the model's parameters are torch.float32"):
        model([frame.double()], [target])
    model.eval()
    try:
        with pytest.raises(TypeError, match=r"images\[1\] is torch.float64"):
            model([frame, frame.double()])
    finally:
        model.train()


def test_integer_frame_is_refused_at_the_entry(model, sample):
    frame, target = sample
    with pytest.raises(TypeError, match=r"images\[0\] must be a floating-point frame"):
        model([frame.to(torch.uint8)], [target])


def test_non_finite_frame_is_refused(model, sample):
    frame, target = sample
    broken = frame.clone()
    broken[3, 5, 5] = math.nan
    with pytest.raises(ValueError, match=r"images\[0\] channel 'depth' holds values in \[nan, nan\]"):
        model([broken], [target])


def test_object_points_in_millimetres_are_flagged(sample):
    model = tiny_model().train()
    model.roi_heads.object_points.mul_(1000)  # as a hand-edited checkpoint could hold them
    frame, target = sample
    with pytest.raises(ValueError, match=r"roi_heads.object_points reach .* expected metres"):
        model([frame], [target])


def test_a_valid_sample_still_trains(model, sample):
    frame, target = sample
    losses = model([frame], [target])
    assert all(torch.isfinite(v) for v in losses.values()), losses


# --- item 4: a checkpoint's model_spec ---------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(representation_size=10**9), ValueError, r"representation_size=1000000000 is out of range"),
        (dict(box_score_thresh=2), ValueError, r"box_score_thresh=2 is out of range: expected float in \[0.0, 1.0\]"),
        (dict(box_nms_thresh=math.nan), ValueError, "box_nms_thresh=nan is out of range"),
        (dict(mask_head_layers=[256] * 100), ValueError, "up to 16 ints"),
        (dict(min_size=(64, "a")), TypeError, "min_size='a' must be an int"),
        (dict(rpn_bg_iou_thresh=0.9), ValueError, "rpn_bg_iou_thresh=0.9 must not exceed rpn_fg_iou_thresh=0.7"),
        (dict(num_classes=1.5), TypeError, "num_classes=1.5 must be an int"),
        (dict(return_obj_coords="yes"), TypeError, "return_obj_coords='yes' must be True or False"),
        (dict(fpn_channels=10**6), ValueError, r"fpn_channels=1000000 is out of range"),
        (dict(abc_input_colour=1.0), TypeError, "abc_input_colour=1.0 must be True or False"),
        (dict(representation_sise=64), ValueError, r"takes no argument\(s\) \['representation_sise'\]"),
    ],
)
def test_model_spec_is_checked_before_building(kwargs, error, match):
    checkpoint = {"model_spec": ModelSpec("uni6d_resnet18_fpn", {"num_classes": 3, **kwargs}).to_dict(), "model": {}}
    with pytest.raises(error, match=match):
        load_model(checkpoint)


def test_model_spec_check_accepts_the_builders_arguments():
    check_model_kwargs(
        "uni6d_resnet18_fpn",
        dict(num_classes=3, channels="rgbd", abc_rois_per_image=None, min_size=(48, 64), **FEW_PROPOSALS),
    )
    check_model_kwargs("maskrcnn_resnet50_fpn", dict(num_classes=3, box_score_thresh=0.5))


# --- item 8: encode_rgbd -----------------------------------------------------------------------


def _rgbd(height=48, width=64):
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(3, height, width, generator=g)
    depth = 0.5 + torch.rand(height, width, generator=g)
    K = torch.tensor([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return rgb, depth, K


def _with_k(**entries):
    rgb, depth, K = _rgbd()
    index = {"fx": (0, 0), "fy": (1, 1), "cx": (0, 2), "cy": (1, 2), "skew": (0, 1)}
    for name, value in entries.items():
        K[index[name]] = value
    return rgb, depth, K


@pytest.mark.parametrize(
    "entries, match",
    [
        (dict(fx=1e-300), "focal lengths"),
        (dict(fy=1e9), "focal lengths"),
        (dict(cx=1e6), "principal point"),
        (dict(cy=-1e3), "principal point"),
        (dict(skew=1e9), "skew"),
    ],
)
def test_implausible_intrinsics_are_refused(entries, match):
    with pytest.raises(ValueError, match=match):
        encode_rgbd(*_with_k(**entries))


def test_float_rgb_with_nan_is_refused():
    rgb, depth, K = _rgbd()
    rgb[1, 2, 3] = math.nan
    with pytest.raises(ValueError, match="finite"):
        encode_rgbd(rgb, depth, K)


def test_nan_max_depth_is_refused():
    with pytest.raises(ValueError, match="max_depth must be a finite positive number"):
        encode_rgbd(*_rgbd(), max_depth=math.nan)


def test_tiny_depth_scale_is_flagged():
    rgb, _, K = _rgbd()
    millimetres = np.full((48, 64), 800, dtype=np.uint16)  # 0.8 m in millimetres
    assert encode_rgbd(rgb, millimetres, K, depth_scale=0.001)[3].max() == pytest.approx(0.8)
    with pytest.raises(ValueError, match=r"depth median 0.0008 m is below min_depth=0.01 m"):
        encode_rgbd(rgb, millimetres, K, depth_scale=1e-6)


@pytest.mark.parametrize("scale", ["0.001", b"0.001", [0.001]])
def test_depth_scale_must_be_a_number(scale):
    rgb, _, K = _rgbd()
    millimetres = np.full((48, 64), 800, dtype=np.uint16)
    with pytest.raises(TypeError, match="depth_scale must be a number"):
        encode_rgbd(rgb, millimetres, K, depth_scale=scale)


# --- item 11: ChannelConfig --------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(depth_std=0.0), ValueError, "depth_std must be a finite positive number"),
        (dict(depth_std=-0.5), ValueError, "depth_std must be a finite positive number"),
        (dict(xy_std=math.nan), ValueError, "xy_std must be a finite positive number"),
        (dict(depth_mean=math.inf), ValueError, "depth_mean must be a finite number"),
        (dict(reference_size=(0, 0)), ValueError, "reference_size must be whole pixel counts"),
        (dict(reference_size=(640,)), TypeError, r"reference_size must be \(width, height\)"),
        (dict(pe_dim=400000), ValueError, "up to 512"),
        (dict(pe_dim=16.0), TypeError, "pe_dim must be an int"),
        (dict(normals="no"), TypeError, "normals must be a bool"),
        (dict(depth_std="0.5"), TypeError, "depth_std must be a number"),
    ],
)
def test_channel_config_refuses_bad_fields(kwargs, error, match):
    with pytest.raises(error, match=match):
        ChannelConfig(**kwargs)


def test_channel_spec_must_be_a_string():
    with pytest.raises(TypeError, match="channel spec must be a string"):
        ChannelConfig.parse(None)


# --- item 13 (model side): Uni6DPresetTrain -----------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(crop_p=-1), ValueError, r"crop_p must be a probability in \[0, 1\], got -1"),
        (dict(erase_p=math.nan), ValueError, "erase_p must be a probability"),
        (dict(hflip_p=1.5), ValueError, "hflip_p must be a probability"),
        (dict(background_p=math.nan), ValueError, "background_p must be a probability"),
        (dict(vflip_p="0.5"), TypeError, "vflip_p must be a probability"),
        (dict(max_size=0), ValueError, "max_size must be a positive int"),
        (dict(max_size=-900), ValueError, "max_size must be a positive int"),
    ],
)
def test_train_preset_refuses_bad_probabilities_and_sizes(kwargs, error, match):
    with pytest.raises(error, match=match):
        Uni6DPresetTrain(**kwargs)


def test_model_spec_with_a_bad_channel_config_names_the_checkpoint():
    spec = ModelSpec("uni6d_resnet18_fpn", {"num_classes": 3, "channels": ChannelConfig()}).to_dict()
    spec["kwargs"]["channels"]["value"]["depth_std"] = -1.0
    with pytest.raises(ValueError, match="checkpoint holds a model_spec that cannot be read: .*depth_std"):
        load_model({"model_spec": spec, "model": {}})
