"""UV-safe augmentations: kernels, Uni6D transforms, the pass-through guard and the presets.

Every check runs on analytic scenes (tests/conftest.py) whose labels are exact, so "the
sample moved consistently" is tested against ground truth: the projection invariant, pixels
that are copies of measured pixels, masks equal to the object-coordinate support, boxes that
match the masks and poses that follow their labels.
"""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path

import cv2
import pytest
import torch
from conftest import (
    assert_pixels_measured,
    assert_projection_invariant,
    assert_rgb_follows_geometry,
    assert_sample_consistent,
    make_scene,
)
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor
from torchvision import tv_tensors
from torchvision.transforms import InterpolationMode, v2
from torchvision.transforms.v2 import functional as F
from torchvision.transforms.v2.functional._utils import _get_kernel

import uni6d_tv.transforms as T
from uni6d_tv.frame import FRAME_LAYOUT as L
from uni6d_tv.geometry import backproject
from uni6d_tv.tv_tensors import ObjectCoordinates, RGBDFrame
from uni6d_tv.transforms import kernels

BILINEAR = InterpolationMode.BILINEAR

# One instance of every supported transform class, forced to act (p=1).
FACTORIES = {
    v2.Resize: lambda: v2.Resize(50),
    v2.RandomResize: lambda: v2.RandomResize(40, 100),
    v2.RandomShortestSize: lambda: v2.RandomShortestSize([40, 60, 100], max_size=150),
    v2.ScaleJitter: lambda: v2.ScaleJitter((64, 80), scale_range=(0.5, 1.5)),
    v2.RandomResizedCrop: lambda: v2.RandomResizedCrop((48, 56)),
    v2.RandomCrop: lambda: v2.RandomCrop((40, 50), padding=4, fill={RGBDFrame: 0.5, "others": 0}),
    v2.CenterCrop: lambda: v2.CenterCrop((40, 90)),
    v2.Pad: lambda: v2.Pad([3, 5, 7, 2], fill={RGBDFrame: 0.5, "others": 0}),
    v2.RandomZoomOut: lambda: v2.RandomZoomOut(fill={RGBDFrame: 0.3, "others": 0}, side_range=(1.0, 2.0), p=1),
    v2.RandomIoUCrop: v2.RandomIoUCrop,
    v2.RandomHorizontalFlip: lambda: v2.RandomHorizontalFlip(p=1),
    v2.RandomVerticalFlip: lambda: v2.RandomVerticalFlip(p=1),
    v2.RandomAffine: lambda: v2.RandomAffine(25, (0.1, 0.1), (0.8, 1.2), 10, interpolation=BILINEAR),
    v2.RandomRotation: lambda: v2.RandomRotation(30, interpolation=BILINEAR),
    v2.RandomPerspective: lambda: v2.RandomPerspective(p=1),
    v2.ElasticTransform: lambda: v2.ElasticTransform(alpha=20.0),
    v2.RandomErasing: lambda: v2.RandomErasing(p=1, value=0.5),
    v2.ColorJitter: lambda: v2.ColorJitter(0.4, 0.4, 0.4, 0.1),
    v2.RandomPhotometricDistort: lambda: v2.RandomPhotometricDistort(p=1),
    v2.Grayscale: lambda: v2.Grayscale(num_output_channels=3),
    v2.RandomGrayscale: lambda: v2.RandomGrayscale(p=1),
    v2.RandomChannelPermutation: v2.RandomChannelPermutation,
    v2.GaussianBlur: lambda: v2.GaussianBlur(5, sigma=(0.5, 1.5)),
    v2.GaussianNoise: lambda: v2.GaussianNoise(sigma=0.05),
    v2.RandomAdjustSharpness: lambda: v2.RandomAdjustSharpness(2.0, p=1),
    v2.RandomAutocontrast: lambda: v2.RandomAutocontrast(p=1),
    v2.RandomEqualize: lambda: v2.RandomEqualize(p=1),
    v2.RandomInvert: lambda: v2.RandomInvert(p=1),
    v2.RandomPosterize: lambda: v2.RandomPosterize(3, p=1),
    v2.RandomSolarize: lambda: v2.RandomSolarize(0.5, p=1),
    v2.ClampBoundingBoxes: v2.ClampBoundingBoxes,
    v2.ToDtype: lambda: v2.ToDtype(torch.float32, scale=True),
    v2.Identity: v2.Identity,
    T.RandomCropAroundObjects: lambda: T.RandomCropAroundObjects(p=1),
    T.RandomBackground: lambda: T.RandomBackground(p=1),
    T.RandomErasingRGBD: lambda: T.RandomErasingRGBD(p=1, value=0.5),
    T.SanitizeInstances: T.SanitizeInstances,
}

COLOUR = {
    v2.ColorJitter, v2.RandomPhotometricDistort, v2.Grayscale, v2.RandomGrayscale, v2.RandomChannelPermutation,
    v2.GaussianBlur, v2.GaussianNoise, v2.RandomAdjustSharpness, v2.RandomAutocontrast, v2.RandomEqualize,
    v2.RandomInvert, v2.RandomPosterize, v2.RandomSolarize, T.RandomBackground,
}  # fmt: skip
ERASE = {v2.RandomErasing, T.RandomErasingRGBD}
# boxes are then no longer the tight bbox of the visible mask (rotated corners, cut objects)
LOOSE_BOXES = {
    v2.RandomAffine, v2.RandomRotation, v2.RandomPerspective, v2.ElasticTransform,
    v2.RandomCrop, v2.RandomResizedCrop, v2.CenterCrop, v2.RandomIoUCrop,
}  # fmt: skip


def _name(cls) -> str:
    return cls.__name__


def _geometry(frame: Tensor) -> Tensor:
    return frame.as_subclass(Tensor)[L.geometry]


def _apply(transform, scene):
    with warnings.catch_warnings():
        # stock RandomErasing warns that it passes masks and boxes through, which is intended here
        warnings.filterwarnings("ignore", message=".*currently passing through inputs of type")
        return transform(scene.frame, scene.target)


def _check_all(scene, frame, target, *, exact_boxes=True, box_tol=2.0, rgb=True, steps=1) -> int:
    checked = assert_projection_invariant(frame, target, scene.K)
    assert_sample_consistent(frame, target, scene.poses, exact_boxes=exact_boxes, box_tol=box_tol)
    assert_pixels_measured(scene, frame, target)
    if rgb:
        assert_rgb_follows_geometry(scene, frame, steps=steps)
    return checked


# --- the guard --------------------------------------------------------------------------------


def test_every_supported_transform_has_a_test_instance():
    assert set(FACTORIES) == T.SUPPORTED_TRANSFORMS


@pytest.mark.parametrize("cls", sorted(FACTORIES, key=_name), ids=_name)
def test_supported_transform_moves_sample_consistently(cls):
    checked = 0
    for seed in range(3):
        torch.manual_seed(seed)
        scene = make_scene(64, 80, seed=seed, num_objects=1 + seed % 3)
        transform = T.Uni6DCompose([FACTORIES[cls](), T.SanitizeInstances()])
        frame, target = _apply(transform, scene)
        geometric = cls not in COLOUR and cls not in ERASE
        checked += _check_all(scene, frame, target, exact_boxes=cls not in LOOSE_BOXES, rgb=geometric)
        if cls in COLOUR:
            assert torch.equal(_geometry(frame), _geometry(scene.frame)), "a colour transform changed geometry"
            assert torch.equal(target["obj_coords"], scene.target["obj_coords"])
            assert torch.equal(target["masks"], scene.target["masks"])
            assert torch.equal(target["boxes"], scene.target["boxes"])
        if cls in ERASE:
            _check_erased(scene, frame, value=0.5)
    assert checked > 0


def _check_erased(scene, frame, value):
    plain, original = frame.as_subclass(Tensor), scene.frame.as_subclass(Tensor)
    erased = (plain[L.depth] == 0) & (original[L.depth] > 0)
    assert erased.any(), "nothing was erased"
    assert torch.all(plain[L.rgb][:, erased] == value)
    assert torch.all(plain[L.xy][:, erased] == 0)
    assert torch.equal(plain[L.uv], original[L.uv]), "erasing moved u, v"


@pytest.mark.parametrize(
    "transform, name",
    [
        (v2.Normalize([0.5] * 3, [0.2] * 3), "Normalize"),
        (v2.SanitizeBoundingBoxes(), "SanitizeBoundingBoxes"),
        (v2.Lambda(lambda x: x), "Lambda"),
        (v2.RandomApply([v2.JPEG(50)]), "JPEG"),
        (v2.Compose([v2.Resize(32), v2.RandomChoice([v2.Identity(), v2.AugMix()])]), "AugMix"),
    ],
    ids=lambda x: x if isinstance(x, str) else "",
)
def test_unsupported_transform_is_refused_by_name(transform, name):
    with pytest.raises(TypeError, match=rf"^{name} is not supported") as info:
        T.Uni6DCompose([v2.Resize(32), transform])
    assert "RandomShortestSize" in str(info.value), "the error lists the supported transforms"


def test_register_supported_transform_admits_a_checked_class():
    class Shift(v2.Transform):
        def make_params(self, flat_inputs):
            height, width = v2.query_size(flat_inputs)
            return dict(top=1, left=1, height=height - 1, width=width - 1)

        def transform(self, inpt, params):
            return self._call_kernel(F.crop, inpt, **params)

    with pytest.raises(TypeError, match="Shift is not supported"):
        T.Uni6DCompose([Shift()])
    T.register_supported_transform(Shift)
    try:
        scene = make_scene(48, 56, seed=3)
        frame, target = T.Uni6DCompose([Shift()])(scene.frame, scene.target)
        _check_all(scene, frame, target)
    finally:
        T.SUPPORTED_TRANSFORMS.discard(Shift)
    with pytest.raises(TypeError, match="transform class"):
        T.register_supported_transform(lambda x: x)


def test_bad_samples_get_clear_errors(scene):
    compose = T.Uni6DCompose([v2.Resize(32)])
    with pytest.raises(TypeError, match="must be an RGBDFrame"):
        compose(scene.frame.as_subclass(Tensor), scene.target)
    with pytest.raises(TypeError, match=r"target\['masks'\] must be torchvision.tv_tensors.Mask"):
        compose(scene.frame, {**scene.target, "masks": scene.target["masks"].as_subclass(Tensor)})
    with pytest.raises(TypeError, match=r"target\['obj_coords'\] must be uni6d_tv.ObjectCoordinates"):
        compose(scene.frame, {**scene.target, "obj_coords": scene.target["obj_coords"].as_subclass(Tensor)})
    with pytest.raises(ValueError, match="disagree on the image size"):
        compose(scene.frame, {**scene.target, "masks": tv_tensors.Mask(scene.target["masks"][..., :-1])})
    with pytest.raises(ValueError, match="disagree on the number of instances"):
        compose(scene.frame, {**scene.target, "rotations": scene.target["rotations"][:1]})
    with pytest.raises(TypeError, match="target must be a dict"):
        compose(scene.frame, [scene.target])


def _with_degenerate_first_box(target):
    boxes = target["boxes"].as_subclass(Tensor).clone()
    boxes[0, 2:] = boxes[0, :2]
    return {**target, "boxes": tv_tensors.wrap(boxes, like=target["boxes"])}


def test_stock_sanitize_keeps_every_instance_field_in_step_with_instance_fields(scene):
    target = _with_degenerate_first_box(scene.target)
    count = target["boxes"].shape[0]
    assert count >= 2
    sanitize = v2.SanitizeBoundingBoxes(labels_getter=T.instance_fields)
    frame, out = sanitize(scene.frame, target)
    for key in ("boxes", "masks", "labels", "rotations", "translations"):
        assert out[key].shape[0] == count - 1, key
    torch.testing.assert_close(out["rotations"], target["rotations"][1:])
    torch.testing.assert_close(out["translations"], target["translations"][1:])
    T.check_sample(frame, out)
    T.Uni6DCompose([sanitize])  # accepted with this getter, refused without (see above)


def test_a_transform_losing_instance_step_fails_in_the_dataset_at_once():
    """The stock getter drops a box's label but not its pose: the loader raises, naming the fix."""
    import numpy as np

    from uni6d_tv.datasets.targets import build_sample

    masks = np.zeros((2, 16, 20), dtype=bool)
    masks[0, 2:8, 3:9] = True
    masks[1, 10, 12] = True  # a 1x1 box, below min_size=2
    fields = dict(masks=masks, labels=[1, 2], rotations=np.stack([np.eye(3)] * 2),
                  translations=np.array([[0.0, 0.0, 0.5]] * 2), obj_coords=np.zeros((16, 20, 3)), image_id=0)  # fmt: skip
    args = (np.zeros((16, 20, 3), dtype=np.uint8), np.full((16, 20), 0.5, dtype=np.float32),
            np.array([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]]))  # fmt: skip
    with pytest.raises(ValueError, match=r"disagree on the number of instances.*labels_getter=uni6d_tv.transforms"):
        build_sample(*args, transforms=v2.SanitizeBoundingBoxes(min_size=2), **fields)
    _, target = build_sample(*args, transforms=v2.SanitizeBoundingBoxes(min_size=2, labels_getter=T.instance_fields),
                             **fields)  # fmt: skip
    assert target["labels"].tolist() == [1] and target["rotations"].shape == (1, 3, 3)


# --- kernels ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "functional",
    list(kernels.GEOMETRIC_FUNCTIONALS) + list(kernels.COLOUR_FUNCTIONALS) + list(kernels.QUERY_FUNCTIONALS),
    ids=lambda f: f.__name__,
)
def test_frame_never_falls_back_to_image_kernels(functional):
    image_kernel = _get_kernel(functional, tv_tensors.Image)
    assert _get_kernel(functional, RGBDFrame) is not image_kernel


@pytest.mark.parametrize("functional", kernels.BLOCKED_FUNCTIONALS, ids=lambda f: f.__name__)
def test_other_image_functionals_raise_on_frames(functional, scene):
    required = [
        p for p in list(inspect.signature(functional).parameters.values())[1:] if p.default is inspect.Parameter.empty
    ]
    with pytest.raises(TypeError, match=rf"F.{functional.__name__} is not supported on an RGBDFrame"):
        functional(scene.frame, *[None] * len(required))


@pytest.mark.parametrize("interpolation", [BILINEAR, InterpolationMode.NEAREST_EXACT], ids=lambda m: m.value)
@pytest.mark.parametrize("size", [[29, 37], [100, 131]], ids=["down", "up"])
def test_resize_kernel_resamples_rgb_as_asked_and_geometry_as_masks(scene, interpolation, size):
    frame = F.resize(scene.frame, size, interpolation=interpolation)
    assert isinstance(frame, RGBDFrame) and frame.shape == (8, *size)
    plain = scene.frame.as_subclass(Tensor)
    expected_rgb = F.resize_image(plain[L.rgb], size, interpolation=interpolation, antialias=True)
    assert torch.equal(frame.as_subclass(Tensor)[L.rgb], expected_rgb)
    mask = F.resize(scene.target["masks"], size, interpolation=interpolation)
    expected_geometry = F.resize_mask(plain[L.geometry], size, interpolation=interpolation)
    assert torch.equal(_geometry(frame), expected_geometry)
    # the same source pixels as the masks: each resized mask pixel shows its own object
    labels = scene.label_map[_geometry(frame)[2].long(), _geometry(frame)[1].long()]
    for mask_i, obj in zip(mask.bool(), scene.objects):
        assert (labels[mask_i] == obj.label).all()
    coords = F.resize(scene.target["obj_coords"], size, interpolation=interpolation)
    expected_coords = F.resize_mask(scene.target["obj_coords"].as_subclass(Tensor), size, interpolation=interpolation)
    assert isinstance(coords, ObjectCoordinates) and torch.equal(coords, expected_coords)


def test_batched_frames_move_as_one(scene):
    batch = RGBDFrame(torch.stack([scene.frame, F.horizontal_flip(scene.frame)]))
    out = F.resize(batch, [40, 50])
    assert isinstance(out, RGBDFrame) and out.shape == (2, 8, 40, 50)
    assert torch.equal(out[0], F.resize(scene.frame, [40, 50]))


def test_pad_gives_missing_geometry_and_rgb_fill(scene):
    frame = F.pad(scene.frame, [2, 3, 4, 5], fill=0.25)
    plain = frame.as_subclass(Tensor)
    border = torch.ones(frame.shape[-2:], dtype=torch.bool)
    border[3:-5, 2:-4] = False
    assert torch.all(plain[L.geometry][:, border] == 0)
    assert torch.all(plain[L.rgb][:, border] == 0.25)
    assert torch.equal(plain[:, 3:-5, 2:-4], scene.frame.as_subclass(Tensor))
    coords = F.pad(scene.target["obj_coords"], [2, 3, 4, 5], fill=7.0)
    assert torch.all(coords.as_subclass(Tensor)[:, border] == 0), "object coordinates ignore the image fill"


def test_erase_kernel_keeps_uv_and_removes_measurement(scene):
    frame = F.erase(scene.frame, 10, 20, 15, 25, v=torch.tensor([0.1, 0.2, 0.3])[:, None, None])
    plain, original = frame.as_subclass(Tensor), scene.frame.as_subclass(Tensor)
    region = (slice(None), slice(10, 25), slice(20, 45))
    assert torch.allclose(plain[L.rgb][region], torch.tensor([0.1, 0.2, 0.3])[:, None, None].expand(3, 15, 25))
    assert torch.all(plain[[L.depth, L.xy.start, L.xy.start + 1]][region] == 0)
    assert torch.equal(plain[L.uv], original[L.uv])
    outside = torch.ones(frame.shape[-2:], dtype=torch.bool)
    outside[10:25, 20:45] = False
    assert torch.equal(plain[:, outside], original[:, outside])
    assert F.erase(scene.target["obj_coords"], 10, 20, 15, 25, v=torch.zeros(3, 1, 1)) is scene.target["obj_coords"]


@pytest.mark.parametrize(
    "functional, kwargs",
    [
        (F.adjust_brightness, dict(brightness_factor=1.3)),
        (F.adjust_contrast, dict(contrast_factor=0.7)),
        (F.adjust_saturation, dict(saturation_factor=0.5)),
        (F.adjust_hue, dict(hue_factor=0.1)),
        (F.adjust_gamma, dict(gamma=1.5)),
        (F.gaussian_blur, dict(kernel_size=[5, 5], sigma=[1.0, 1.0])),
        (F.rgb_to_grayscale, dict(num_output_channels=3)),
        (F.permute_channels, dict(permutation=[2, 0, 1])),
    ],
    ids=lambda x: getattr(x, "__name__", ""),
)
def test_colour_kernels_touch_rgb_only(functional, kwargs, scene):
    frame = functional(scene.frame, **kwargs)
    plain = scene.frame.as_subclass(Tensor)
    image_kernel = _get_kernel(functional, torch.Tensor)
    assert torch.equal(frame.as_subclass(Tensor)[L.rgb], image_kernel(plain[L.rgb], **kwargs))
    assert torch.equal(_geometry(frame), _geometry(scene.frame))
    assert functional(scene.target["obj_coords"], **kwargs) is scene.target["obj_coords"]


def test_colour_operations_must_keep_three_channels(scene):
    with pytest.raises(ValueError, match="keeps exactly 3 colour channels"):
        F.rgb_to_grayscale(scene.frame, num_output_channels=1)


def test_size_queries_report_colour_channels(scene):
    assert F.get_size(scene.frame) == [64, 80]
    assert F.get_size(scene.target["obj_coords"]) == [64, 80]
    assert F.get_dimensions(scene.frame) == [3, 64, 80]
    assert F.get_num_channels(scene.frame) == 3


def test_to_dtype_keeps_frames_floating(scene):
    assert F.to_dtype(scene.frame, torch.float64, scale=True).dtype == torch.float64
    with pytest.raises(TypeError, match="must stay floating point"):
        F.to_dtype(scene.frame, torch.uint8, scale=True)


# --- Uni6D transforms ---------------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), num_objects=st.integers(1, 3))
def test_crop_around_objects_keeps_every_object_pixel(seed, num_objects):
    torch.manual_seed(seed)
    scene = make_scene(56, 72, seed=seed, num_objects=num_objects)
    frame, target = T.RandomCropAroundObjects(p=1)(scene.frame, scene.target)
    assert torch.equal(target["masks"].flatten(1).sum(1), scene.target["masks"].flatten(1).sum(1))
    assert torch.equal(target["labels"], scene.target["labels"])
    _check_all(scene, frame, target)


def test_crop_around_objects_probability_and_empty_target(scene):
    frame, target = T.RandomCropAroundObjects(p=0)(scene.frame, scene.target)
    assert frame is scene.frame
    boxes, masks = scene.target["boxes"], scene.target["masks"]
    empty = {**scene.target, "boxes": tv_tensors.wrap(boxes[:0], like=boxes), "masks": tv_tensors.Mask(masks[:0])}
    assert T.RandomCropAroundObjects(p=1)(scene.frame, empty)[0] is scene.frame
    with pytest.raises(ValueError, match="probability"):
        T.RandomCropAroundObjects(p=1.5)


def test_background_replaces_rgb_outside_masks_only(scene, tmp_path):
    image = torch.zeros(3, 30, 40, dtype=torch.uint8)
    image[0] = 255
    cv2.imwrite(str(tmp_path / "red.png"), image.permute(1, 2, 0).flip(-1).numpy())  # OpenCV writes BGR
    (tmp_path / "notes.txt").write_text("not an image")
    for backgrounds in (None, tmp_path, [image], [str(tmp_path / "red.png")]):
        torch.manual_seed(0)
        frame, target = T.RandomBackground(backgrounds, p=1)(scene.frame, scene.target)
        plain, original = frame.as_subclass(Tensor), scene.frame.as_subclass(Tensor)
        foreground = scene.target["masks"].bool().any(0)
        assert torch.equal(plain[:, foreground], original[:, foreground])
        assert torch.equal(_geometry(frame), _geometry(scene.frame))
        background_rgb = plain[L.rgb][:, ~foreground]
        assert background_rgb.min() >= 0 and background_rgb.max() <= 1
        assert not torch.equal(background_rgb, original[L.rgb][:, ~foreground])
        if backgrounds is not None:
            assert torch.allclose(background_rgb, torch.tensor([1.0, 0.0, 0.0])[:, None])
        assert target is not None and torch.equal(target["masks"], scene.target["masks"])


def test_background_bad_sources(scene, tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        T.RandomBackground(tmp_path / "missing")
    with pytest.raises(FileNotFoundError, match="holds no"):
        T.RandomBackground(tmp_path)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        T.RandomBackground([tmp_path / "missing.png"])
    with pytest.raises(ValueError, match=r"RGB image \[3, H, W\]"):
        T.RandomBackground([torch.zeros(1, 8, 8)])
    with pytest.raises(TypeError, match="tensor or an image path"):
        T.RandomBackground([3])
    with pytest.raises(ValueError, match="needs the instance masks"):
        T.RandomBackground(p=1)(scene.frame, {"boxes": scene.target["boxes"]})


def test_procedural_background_is_an_rgb_image():
    torch.manual_seed(0)
    backgrounds = torch.stack([T.procedural_background(20, 30) for _ in range(4)])
    assert backgrounds.shape == (4, 3, 20, 30)
    assert backgrounds.min() >= 0 and backgrounds.max() <= 1
    assert backgrounds.std(dim=0).mean() > 0.05, "backgrounds should differ from draw to draw"


def test_erasing_rgbd_does_not_warn(scene):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torch.manual_seed(1)
        frame, _ = T.RandomErasingRGBD(p=1, value=0.5)(scene.frame, scene.target)
    _check_erased(scene, frame, value=0.5)


def _target_with_bad_instances(scene):
    """Instance 0 gets a half-pixel-wide box; instance 1 vanishes (no mask, no object coordinates)."""
    target = dict(scene.target)
    boxes = target["boxes"].as_subclass(Tensor).clone()
    boxes[0, 2] = boxes[0, 0] + 0.5
    masks = target["masks"].as_subclass(Tensor).clone()
    coords = target["obj_coords"].as_subclass(Tensor).masked_fill(masks[1].bool(), 0)
    masks[1] = 0
    target["boxes"] = tv_tensors.wrap(boxes, like=scene.target["boxes"])
    target["masks"] = tv_tensors.Mask(masks)
    target["obj_coords"] = ObjectCoordinates(coords)
    return target


def test_sanitize_instances_drops_and_keeps_fields_aligned():
    scene = make_scene(64, 96, seed=5, num_objects=3)
    target = _target_with_bad_instances(scene)
    frame, out = T.SanitizeInstances()(scene.frame, target)
    assert frame is scene.frame
    keep = [2]
    for key in ("labels", "rotations", "translations", "area", "iscrowd"):
        assert torch.equal(out[key], scene.target[key][keep]), key
    assert torch.equal(out["masks"], target["masks"][keep])
    assert isinstance(out["boxes"], tv_tensors.BoundingBoxes) and isinstance(out["masks"], tv_tensors.Mask)
    coords = out["obj_coords"]
    assert isinstance(coords, ObjectCoordinates)
    dropped = target["masks"][0].bool()
    assert torch.all(coords[:, dropped] == 0), "a dropped instance's object coordinates were kept"
    assert out["image_id"] == scene.target["image_id"]
    assert_sample_consistent(frame, out, scene.poses)


def test_sanitize_instances_accepts_a_bare_target_and_rejects_misaligned_fields():
    scene = make_scene(64, 96, seed=5, num_objects=3)
    out = T.SanitizeInstances()(_target_with_bad_instances(scene))
    assert out["labels"].tolist() == scene.target["labels"][[2]].tolist()
    with pytest.raises(ValueError, match=r"target\['rotations'\] must have one row per box"):
        T.SanitizeInstances()(scene.frame, {**_target_with_bad_instances(scene), "rotations": torch.eye(3)[None]})


# --- random chains (property tests) ---------------------------------------------------------------

CHAIN_POOL = {
    "resize_down": lambda: v2.Resize(40),
    "resize_up": lambda: v2.Resize(90, max_size=130),
    "shortest_size": lambda: v2.RandomShortestSize([40, 56, 72, 96], max_size=140),
    "crop_around_objects": lambda: T.RandomCropAroundObjects(p=1),
    "random_crop": lambda: v2.RandomCrop((40, 48), pad_if_needed=True),
    "iou_crop": v2.RandomIoUCrop,
    "pad": lambda: v2.Pad([4, 2, 6, 3], fill=0.5),
    "zoom_out": lambda: v2.RandomZoomOut(side_range=(1.0, 1.6), p=1),
    "hflip": lambda: v2.RandomHorizontalFlip(p=1),
    "vflip": lambda: v2.RandomVerticalFlip(p=1),
    "rotate": lambda: v2.RandomRotation(20, interpolation=BILINEAR),
    "affine": lambda: v2.RandomAffine(15, (0.05, 0.05), (0.9, 1.1)),
    "perspective": lambda: v2.RandomPerspective(0.3, p=1),
    "erase": lambda: T.RandomErasingRGBD(p=1),
    "colour": lambda: v2.ColorJitter(0.3, 0.3, 0.3, 0.05),
    "photometric": lambda: v2.RandomPhotometricDistort(p=1),
    "background": lambda: T.RandomBackground(p=1),
}
_LOOSE = {"random_crop", "iou_crop", "rotate", "affine", "perspective"}
_NOT_GEOMETRIC = {"erase", "colour", "photometric", "background"}


def _source_pixels_per_pixel(frame: Tensor) -> float:
    """How many original pixels one pixel of ``frame`` spans, between measured neighbours."""
    plain = frame.as_subclass(Tensor)
    valid = plain[L.depth] > 0
    du = (plain[L.uv.start, :, 1:] - plain[L.uv.start, :, :-1]).abs()[valid[:, 1:] & valid[:, :-1]]
    dv = (plain[L.uv.start + 1, 1:] - plain[L.uv.start + 1, :-1]).abs()[valid[1:] & valid[:-1]]
    return float(torch.cat((du, dv)).mean()) if du.numel() + dv.numel() else 1.0


@settings(max_examples=60, deadline=None)
@given(
    names=st.lists(st.sampled_from(sorted(CHAIN_POOL)), min_size=1, max_size=4),
    seed=st.integers(0, 2**16),
    height=st.integers(48, 80),
    width=st.integers(48, 96),
    num_objects=st.integers(1, 3),
)
def test_random_chains_keep_projection_invariant(names, seed, height, width, num_objects):
    torch.manual_seed(seed)
    scene = make_scene(height, width, seed=seed, num_objects=num_objects)
    compose = T.Uni6DCompose([CHAIN_POOL[name]() for name in names] + [T.SanitizeInstances()])
    frame, target = scene.frame, scene.target
    scales = []  # pixels per original pixel after each step
    for transform in compose.transforms:
        frame, target = transform(frame, target)
        T.check_sample(frame, target)
        scales.append(1.0 / _source_pixels_per_pixel(frame))
    # each resampling step may move a mask edge by up to 2 of its own pixels relative to the box
    box_tol = sum(2.0 * max(1.0, scales[-1] / scale) for scale in scales)
    _check_all(
        scene,
        frame,
        target,
        exact_boxes=not _LOOSE.intersection(names),
        box_tol=box_tol,
        rgb=not _NOT_GEOMETRIC.intersection(names),
        steps=len(names),
    )


# --- presets ------------------------------------------------------------------------------------------

ALL_ON = dict(scales=(40, 56, 96), max_size=140, crop_p=1.0, erase_p=1.0, hflip_p=1.0, vflip_p=1.0, background_p=1.0)
_PRESET_TRANSFORMS = T.Uni6DPresetTrain(**ALL_ON).transforms.transforms


@pytest.mark.parametrize("index", range(len(_PRESET_TRANSFORMS)), ids=[_name(type(t)) for t in _PRESET_TRANSFORMS])
def test_every_preset_transform_keeps_projection_invariant(index):
    for seed in range(2):
        torch.manual_seed(seed)
        scene = make_scene(56, 72, seed=seed, num_objects=2)
        transform = T.Uni6DPresetTrain(**ALL_ON).transforms.transforms[index]
        frame, target = T.Uni6DCompose([transform, T.SanitizeInstances()])(scene.frame, scene.target)
        cls = type(transform)
        assert _check_all(scene, frame, target, rgb=cls not in COLOUR and cls not in ERASE) > 0


def _check_preset_size(frame, scales, max_size):
    short, long = sorted(frame.shape[-2:])
    assert long <= max_size
    # RandomShortestSize truncates, so a side may end one pixel short
    assert any(abs(short - s) <= 1 for s in scales) or long >= max_size - 1, (short, long)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**16), flips=st.booleans())
def test_train_preset_keeps_projection_invariant(seed, flips):
    torch.manual_seed(seed)
    scene = make_scene(56, 72, seed=seed, num_objects=2)
    preset = T.Uni6DPresetTrain(scales=(40, 56, 96), max_size=140, hflip_p=0.5 * flips, vflip_p=0.5 * flips)
    frame, target = preset(scene.frame, scene.target)
    _check_preset_size(frame, (40, 56, 96), 140)
    _check_all(scene, frame, target, box_tol=3.0, rgb=False)


def test_default_train_preset_scales_and_invariant():
    torch.manual_seed(0)
    scene = make_scene(48, 64, seed=11, num_objects=2)
    preset = T.Uni6DPresetTrain()
    assert [type(t) for t in preset.transforms.transforms] == [
        T.RandomCropAroundObjects, v2.RandomShortestSize, v2.ColorJitter, T.RandomErasingRGBD, T.SanitizeInstances
    ]
    frame, target = preset(scene.frame, scene.target)
    _check_preset_size(frame, (320, 400, 480, 600, 720), 900)
    assert assert_projection_invariant(frame, target, scene.K) > 0
    assert_sample_consistent(frame, target, scene.poses, box_tol=2.0)


def test_preset_arguments_are_checked():
    with pytest.raises(ValueError, match="scales"):
        T.Uni6DPresetTrain(scales=())
    with pytest.raises(ValueError, match="color_jitter"):
        T.Uni6DPresetTrain(color_jitter=(0.1, 0.1))
    assert not any(isinstance(t, T.RandomBackground) for t in T.Uni6DPresetTrain().transforms.transforms)
    assert any(isinstance(t, T.RandomBackground) for t in T.Uni6DPresetTrain(background_p=0.5).transforms.transforms)
    no_resize = T.Uni6DPresetTrain(scales=None)
    assert not any(isinstance(t, v2.RandomShortestSize) for t in no_resize.transforms.transforms)


def test_eval_preset_checks_and_keeps_the_sample(scene):
    preset = T.Uni6DPresetEval()
    frame, target = preset(scene.frame, scene.target)
    assert torch.equal(frame, scene.frame) and torch.equal(target["masks"], scene.target["masks"])
    assert torch.equal(preset(scene.frame), scene.frame)
    with pytest.raises(TypeError, match="RGBDFrame"):
        preset(scene.frame.as_subclass(Tensor))


REAL_FRAMES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ycbv" / "real_frames"


@pytest.mark.skipif(not REAL_FRAMES.is_dir(), reason="../shared/data/ycbv/real_frames is absent")
def test_train_preset_on_real_ycbv_frames_copies_each_pixels_error():
    """On real sensor depth the invariant holds only to the sensor's error (mm): augmentation
    must keep each pixel's error exactly, as the pixel is a copy of a measured one."""
    from scipy.io import loadmat

    from uni6d_tv.datasets import YCBVideoDataset

    dataset = YCBVideoDataset(REAL_FRAMES, image_set=None)
    frame, target = dataset[0]
    meta = loadmat(str(sorted(REAL_FRAMES.glob("*-meta.mat"))[0]))
    K = torch.from_numpy(meta["intrinsic_matrix"]).double()

    def pixel_errors(frame, target):
        plain = frame.as_subclass(Tensor).double()
        points = backproject(plain[L.depth], plain[L.uv.start], plain[L.uv.start + 1], K)
        abc = target["obj_coords"].as_subclass(Tensor).double()
        errors = torch.full(plain.shape[-2:], -1.0, dtype=torch.float64)
        for mask, R, t in zip(target["masks"].bool(), target["rotations"].double(), target["translations"].double()):
            valid = mask & (plain[L.depth] > 0)
            expected = (R @ abc.flatten(1)).reshape(abc.shape) + t[:, None, None]
            errors[valid] = (points - expected).norm(dim=0)[valid]
        return errors

    before = pixel_errors(frame, target)
    assert before[before >= 0].median() < 0.005, "the loader's labels should match its depth to a few mm"
    poses = {
        int(label): (R.double(), t.double())
        for label, R, t in zip(target["labels"], target["rotations"], target["translations"])
    }
    for seed in range(2):
        torch.manual_seed(seed)
        preset = T.Uni6DPresetTrain(crop_p=1.0, hflip_p=0.5, vflip_p=0.5, background_p=0.5)
        out_frame, out_target = preset(frame, target)
        after = pixel_errors(out_frame, out_target)
        checked = after >= 0
        plain = out_frame.as_subclass(Tensor)
        source = before[plain[L.uv.start + 1][checked].long(), plain[L.uv.start][checked].long()]
        assert checked.sum() > 1000 and torch.equal(after[checked], source)
        assert_sample_consistent(out_frame, out_target, poses, box_tol=3.0)
