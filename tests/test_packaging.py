"""Packaging: torch.hub on a local clone, the py.typed marker, the message for unpublished weights."""

from pathlib import Path

import pytest
import torch

from test_model import FAST, light_heads
from uni6d_tv.models import Uni6D, uni6d_resnet50_fpn

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("builder", ["uni6d_resnet18_fpn", "uni6d_resnet50_fpn"])
def test_hub_load_builds_each_model_from_the_clone(builder):
    model = torch.hub.load(str(REPO), builder, source="local", weights_backbone=None, channels="rgbd+uv",
                           **light_heads(), **FAST)  # fmt: skip
    assert isinstance(model, Uni6D)
    assert model.backbone.body.conv1.in_channels == 6
    assert type(model.backbone.body.layer1[0]).__name__ == ("BasicBlock" if "18" in builder else "Bottleneck")


def test_py_typed_marker_is_package_data():
    assert (REPO / "src" / "uni6d_tv" / "py.typed").is_file()
    assert 'uni6d_tv = ["py.typed"]' in (REPO / "pyproject.toml").read_text()


def test_unpublished_weights_point_to_load_model():
    """A `uni6d train` checkpoint holds its weights under ["model"]: load_state_dict(torch.load(path)) fails on it."""
    with pytest.raises(ValueError, match="no trained") as error:
        uni6d_resnet50_fpn(weights="COCO_V1", weights_backbone=None)
    assert "uni6d_tv.load_model(path)" in str(error.value)
    assert "torch.load" not in str(error.value)
