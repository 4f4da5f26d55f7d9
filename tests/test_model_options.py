"""Uni6D's own options (``Uni6DOptions``), the model points' resampler, and how the model is
assembled from torchvision's parts."""

import numpy as np
import pytest
import torch
from torchvision.models.detection.roi_heads import RoIHeads
from torchvision.models.detection.transform import GeneralizedRCNNTransform

from uni6d_tv.datasets import DatasetClasses
from uni6d_tv.frame import ChannelConfig
from uni6d_tv.models import Uni6DOptions, Uni6DRoIHeads, Uni6DTransform
from uni6d_tv.models.object_points import object_points_table, resample_points


def test_defaults_are_normalised_to_their_stored_types():
    options = Uni6DOptions(channels="rgbd+uv", symmetric_classes=np.array([2, 5]), mask_head_layers=[8, 4])
    assert options.channels == ChannelConfig.parse("rgbd+uv")
    assert options.symmetric_classes == (2, 5) and all(type(c) is int for c in options.symmetric_classes)
    assert options.mask_head_layers == (8, 4)
    assert Uni6DOptions(loss_weights={"rt": 2}).loss_weights == {"rt": 2.0}
    with pytest.raises(AttributeError):
        options.num_model_points = 3  # frozen


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(channels=8), TypeError, "channels must be a ChannelConfig or a spec string"),
        (dict(object_points=3.0), TypeError, "object_points must be a tensor, a list or a dict"),
        (dict(symmetric_classes=[1.5]), TypeError, "symmetric_classes must be int class ids"),
        (dict(symmetric_classes=4), TypeError, "symmetric_classes must be an iterable"),
        (dict(num_model_points=0), ValueError, r"num_model_points=0 is out of range: expected an int in \[1, 100000\]"),
        (dict(num_model_points=2.0), TypeError, "num_model_points=2.0 must be an int"),
        (dict(loss_weights={"pose": 1.0}), ValueError, "unknown loss weights"),
        (dict(loss_weights={"rt": -1.0}), ValueError, "non-negative"),
        (dict(return_obj_coords="yes"), TypeError, "return_obj_coords='yes' must be True or False"),
        (dict(abc_input_colour=1), TypeError, "abc_input_colour=1 must be True or False"),
        (dict(pose_source="icp"), ValueError, "pose_source must be one of"),
        (dict(rotation_representation="euler"), ValueError, "rotation_representation must be one of"),
        (dict(abc_rois_per_image=0), ValueError, "abc_rois_per_image=0 is out of range"),
        (dict(representation_size=10**9), ValueError, r"representation_size=1000000000 is out of range"),
        (dict(representation_size=True), TypeError, "representation_size=True must be an int"),
        (dict(mask_head_layers=()), ValueError, r"mask_head_layers=\(\) is out of range"),
        (dict(mask_head_layers=[256] * 17), ValueError, "up to 16 ints"),
        (dict(mask_head_layers="256"), TypeError, "mask_head_layers='256' must be a non-empty list"),
    ],
)
def test_each_option_is_checked_at_construction(kwargs, error, match):
    with pytest.raises(error, match=match):
        Uni6DOptions(**kwargs)


def test_the_model_refuses_a_bad_option_before_building_a_head(monkeypatch):
    """Uni6D checks its options first: no head is constructed for a refused value."""
    from uni6d_tv.models import uni6d

    built = []
    monkeypatch.setattr(uni6d, "TwoMLPHead", lambda *a: built.append(a))
    backbone = torch.nn.Module()
    backbone.out_channels = 8
    with pytest.raises(TypeError, match="rt_input_geometry='no' must be True or False"):
        uni6d.Uni6D(backbone, 3, rt_input_geometry="no")
    assert built == []


def test_farthest_point_resampling_spreads_and_cycling_keeps_every_point():
    line = torch.linspace(0, 1, 11, dtype=torch.float64)[:, None].repeat(1, 3)
    # from the first point: the farthest (the other end), then the middle
    assert resample_points(line, 3).tolist() == [[0.0] * 3, [1.0] * 3, [0.5] * 3]
    cycled = resample_points(line[:4], 6)
    assert cycled.dtype == torch.float32 and torch.equal(cycled, line[[0, 1, 2, 3, 0, 1]].float())
    assert torch.equal(resample_points(line, 11), line.float())


def test_seeded_resampling_is_the_datasets_draw():
    points = torch.rand(50, 3)
    index = np.sort(np.random.default_rng(7).choice(50, size=10, replace=False))
    assert torch.equal(resample_points(points, 10, seed=7), points[torch.from_numpy(index)])
    grown = resample_points(points[:3], 8, seed=7)  # with replacement when there are fewer
    assert grown.shape == (8, 3) and set(map(tuple, grown.tolist())) <= set(map(tuple, points[:3].tolist()))


@pytest.mark.parametrize(
    "points, num_points, match",
    [(torch.zeros(0, 3), 4, "non-empty"), (torch.zeros(5, 2), 4, r"\[n, 3\]"), (torch.zeros(5, 3), 0, "num_points")],
)
def test_resampling_refuses_bad_input(points, num_points, match):
    with pytest.raises(ValueError, match=match):
        resample_points(points, num_points)


def test_dataset_classes_resample_with_the_same_function():
    """DatasetClasses.object_points draws each class's subset seeded by its object id."""
    points = {1: torch.rand(30, 3) * 0.1, 2: torch.rand(12, 3) * 0.1}
    classes = DatasetClasses(eval_points={}, symmetric=(), diameters={}, names={}, obj_ids={1: 5, 2: 9}, points=points)
    table = classes.object_points(12)
    assert torch.equal(table[1], resample_points(points[1], 12, seed=5))
    assert torch.equal(table[2], points[2])  # already 12 points: kept as they are
    assert torch.equal(object_points_table({1: points[1], 2: points[2]}, 3, 12)[1], resample_points(points[1], 12))


def test_extend_takes_over_the_torchvision_modules_it_is_given():
    torch.manual_seed(0)
    box_head, box_predictor = torch.nn.Linear(4, 4), torch.nn.Linear(4, 4)
    base = RoIHeads(torch.nn.Identity(), box_head, box_predictor, 0.5, 0.4, 64, 0.25, None, 0.05, 0.5, 10)
    with pytest.raises(ValueError, match="needs mask_roi_pool"):
        Uni6DRoIHeads.extend(base, **_pose_heads())
    base.mask_roi_pool, base.mask_head, base.mask_predictor = torch.nn.Identity(), torch.nn.Identity(), torch.nn.Identity()
    heads = Uni6DRoIHeads.extend(base, **_pose_heads())
    assert heads.box_head is box_head and heads.proposal_matcher is base.proposal_matcher
    assert heads.fg_bg_sampler.batch_size_per_image == 64 and heads.detections_per_img == 10
    assert [name for name, _ in heads.named_children()][-4:] == ["rt_head", "rt_predictor", "abc_head", "abc_predictor"]
    assert "rt_head" not in dict(base.named_children())  # the registries were copied, not shared

    transform = GeneralizedRCNNTransform(32, 64, [0.0] * 3, [1.0] * 3, size_divisible=8, fixed_size=(40, 30))
    channels = ChannelConfig.parse("rgbd")
    extended = Uni6DTransform.extend(transform, channels)
    assert isinstance(extended, Uni6DTransform) and extended.channels == channels
    assert (extended.size_divisible, extended.fixed_size) == (8, (40, 30))
    assert extended.image_mean == list(channels.image_mean) and extended.image_std == list(channels.image_std)


def _pose_heads():
    return dict(
        rt_head=torch.nn.Identity(),
        rt_predictor=torch.nn.Identity(),
        abc_head=torch.nn.Identity(),
        abc_predictor=torch.nn.Identity(),
        symmetric=torch.zeros(3, dtype=torch.bool),
    )
