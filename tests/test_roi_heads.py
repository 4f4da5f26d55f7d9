"""Uni6D's RoI heads inside the model: what the RT and abc heads read (pooled features, the
RoI-aligned network input), on which RoIs they train, and their widths.

The losses themselves are tested in tests/test_model_losses.py, the pose sources the heads feed
in tests/test_model_pose_sources.py.
"""

import pytest
import torch

from test_model import batch, small_model  # noqa: F401 - batch is the scenes' fixture
from uni6d_tv.models.roi_heads import _pool_input


def test_training_rt_head_reads_the_box_pool_rows_of_its_positives(batch):
    """In training the RT head takes the box pooler's rows of the positive RoIs instead of pooling
    them again: the same values as a second RoI-Align of the positives."""
    frames, targets = batch
    model = small_model().train()
    heads = model.roi_heads
    pool_calls, pose_calls = [], []
    heads.box_roi_pool.register_forward_hook(lambda module, args, output: pool_calls.append(args))
    forward_pose = heads._forward_pose

    def recorded_forward_pose(pooled, rois, *args):
        pose_calls.append((pooled, rois))
        return forward_pose(pooled, rois, *args)

    heads._forward_pose = recorded_forward_pose
    losses = model(frames, targets)
    assert len(pool_calls) == 1 and len(pose_calls) == 1  # one RoI-Align on the box pooler's grid
    (features, _, image_shapes), (pooled, rois) = pool_calls[0], pose_calls[0]
    assert sum(len(b) for b in rois.boxes) > 0
    with torch.no_grad():
        repooled = heads.box_roi_pool(features, rois.boxes, image_shapes)
    torch.testing.assert_close(pooled, repooled, rtol=0, atol=0)
    sum(losses.values()).backward()
    assert heads.rt_head.fc6.weight.grad.abs().sum() > 0


def test_rt_head_reads_the_roi_aligned_input_geometry(batch):
    frames, targets = batch
    model = small_model()
    names = model.channels.names
    geometry = model.roi_heads.rt_input_channels
    assert [names[i] for i in geometry] == [n for n in names if n not in ("red", "green", "blue")]
    assert model.roi_heads.rt_head.fc6.in_features == (256 + len(geometry)) * 7 * 7
    model.train()
    sum(model(frames, targets).values()).backward()
    assert not hasattr(model.roi_heads, "network_input")  # an argument, never module state
    grad = model.roi_heads.rt_head.fc6.weight.grad
    assert grad[:, 256 * 49 :].abs().sum() > 0  # the geometry columns learn
    # the RoI heads on their own say what they miss
    with pytest.raises(ValueError, match="network_input"):
        _roi_heads_without_network_input(model, frames)


def _roi_heads_without_network_input(model, frames):
    """The RoI heads at inference, called as plain MaskRCNN calls them: without network_input."""
    images, _ = model.transform(frames, None)
    features = model.backbone(images.tensors)
    model.eval()
    proposals, _ = model.rpn(images, features)
    return model.roi_heads(features, proposals, images.image_sizes)


def test_paper_rt_head_without_input_geometry(batch):
    frames, targets = batch
    model = small_model(rt_input_geometry=False)
    assert model.roi_heads.rt_input_channels == [] and model.roi_heads.rt_head.fc6.in_features == 256 * 7 * 7
    model.train()
    assert torch.isfinite(model(frames, targets)["loss_rt"])
    model.eval()
    assert model(frames)[0]["translations"].shape[-1] == 3


@pytest.mark.parametrize("per_image", [1, None])
def test_abc_head_trains_on_a_subset_of_positive_rois(batch, per_image):
    frames, targets = batch
    model = small_model(abc_rois_per_image=per_image)
    seen = {}
    model.roi_heads.abc_head.register_forward_hook(lambda m, args, out: seen.update(abc=args[0].shape[0]))
    model.roi_heads.mask_head.register_forward_hook(lambda m, args, out: seen.update(mask=args[0].shape[0]))
    model.train()
    losses = model(frames, targets)
    assert torch.isfinite(losses["loss_abc"]) and losses["loss_abc"] > 0
    assert seen["mask"] > len(frames)  # several positive RoIs per image
    assert seen["abc"] == (len(frames) if per_image == 1 else seen["mask"])


def test_abc_head_reads_the_roi_aligned_colour(batch):
    """With abc_input_colour the abc head's input is the pooled features and, after them, the
    network input's RGB RoI-aligned on the same boxes; its filters on the colour train."""
    frames, targets = batch
    model = small_model(abc_input_colour=True, return_obj_coords=True)
    heads = model.roi_heads
    width = model.backbone.out_channels
    assert heads.abc_input_channels == [0, 1, 2]
    assert heads.abc_head[0][0].in_channels == width + 3 and heads.mask_head[0][0].in_channels == width
    seen = {}
    heads.abc_head.register_forward_hook(lambda m, args, out: seen.update(abc=args[0]))
    model.train()
    losses = model(frames, targets)
    assert torch.isfinite(losses["loss_abc"]) and losses["loss_abc"] > 0
    sum(losses.values()).backward()
    assert heads.abc_head[0][0].weight.grad[:, width:].abs().sum() > 0
    model.zero_grad()
    model.eval()
    with torch.no_grad():
        detections = model(frames[:1])[0]
        network_input = model.transform(frames[:1])[0].tensors
    assert len(detections["boxes"]) > 0 and detections["obj_coords"].shape[1:] == (3, 14, 14)
    expected = _pool_input(network_input, [0, 1, 2], [detections["boxes"]], 14, "test")
    torch.testing.assert_close(seen["abc"][:, width:], expected)


def test_abc_input_colour_needs_the_network_input(batch):
    frames, _ = batch
    model = small_model(abc_input_colour=True, return_obj_coords=True, rt_input_geometry=False)
    with pytest.raises(ValueError, match="the abc head reads network input channels"):
        _roi_heads_without_network_input(model, frames)


def test_abc_rois_per_image_validated():
    with pytest.raises(ValueError, match="abc_rois_per_image"):
        small_model(abc_rois_per_image=0)


def test_head_widths():
    model = small_model(representation_size=48, mask_head_layers=(24, 16))
    heads = model.roi_heads
    assert heads.box_head.fc7.out_features == heads.rt_head.fc7.out_features == 48
    assert heads.box_predictor.cls_score.in_features == heads.rt_predictor.translation.in_features == 48
    assert [layer[0].out_channels for layer in heads.mask_head] == [layer[0].out_channels for layer in heads.abc_head] == [24, 16]
    assert heads.mask_predictor.conv5_mask.in_channels == heads.abc_predictor.coords.in_channels == 16
    with pytest.raises(ValueError, match="mask_head_layers"):
        small_model(mask_head_layers=())
