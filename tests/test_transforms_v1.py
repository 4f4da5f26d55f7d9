"""v1 transforms on an RGBDFrame fail with an error that names the v1 step and what to use instead.

torchvision's detection references build their presets from joint ``(image, target)`` ops
that call the v1 functionals (``torchvision.transforms.functional``) unless run with
``--use-v2``. The two ops below follow that pattern (written here, so the tests need no
references checkout): a PIL-to-tensor conversion, and a flip that moves the image, boxes and
masks but knows nothing of ``obj_coords``.
"""

import numpy as np
import pytest
import torch
from torchvision.transforms import functional as F_v1
from torchvision.transforms import transforms as T_v1
from torchvision.transforms import v2

import uni6d_tv.transforms as T
from uni6d_tv.datasets.targets import build_sample
from uni6d_tv.tv_tensors import RGBDFrame


class PILToTensor(torch.nn.Module):
    def forward(self, image, target):
        return F_v1.pil_to_tensor(image), target


class JointHorizontalFlip(T_v1.RandomHorizontalFlip):
    def forward(self, image, target):
        if torch.rand(1) < self.p:
            image = F_v1.hflip(image)
            width = F_v1.get_dimensions(image)[-1]
            target["boxes"][:, [0, 2]] = width - target["boxes"][:, [2, 0]]
            target["masks"] = target["masks"].flip(-1)
        return image, target


class JointCompose:
    def __init__(self, transforms):
        self.transforms = transforms

    def __call__(self, image, target):
        for transform in self.transforms:
            image, target = transform(image, target)
        return image, target


def test_a_v1_op_fails_naming_the_v1_step_and_the_v2_alternatives(scene):
    preset = JointCompose([PILToTensor()])
    with pytest.raises(TypeError) as caught:
        T.apply_transforms(preset, scene.frame, dict(scene.target))
    message = str(caught.value)
    assert "PILToTensor -> torchvision.transforms.functional.pil_to_tensor" in message
    assert "pic should be PIL Image" in message  # torchvision's own words, kept
    assert "--use-v2" in message and "Uni6DPresetTrain" in message
    assert isinstance(caught.value.__cause__, TypeError)


def test_a_v1_class_is_refused_before_it_moves_the_frame_without_obj_coords(scene):
    # this flip would return quietly, the frame flipped and obj_coords not: refused by its v1 base class
    target = dict(scene.target)
    preset = JointCompose([JointCompose([JointHorizontalFlip(p=1.0)]), PILToTensor()])
    refused = r"^JointHorizontalFlip \(a torchvision.transforms.RandomHorizontalFlip\) is a v1"
    with pytest.raises(TypeError, match=refused):
        T.apply_transforms(preset, scene.frame, target)
    assert target["boxes"] is scene.target["boxes"] and torch.equal(target["boxes"], scene.target["boxes"])
    with pytest.raises(TypeError, match=r"^Compose is a v1 transform.*torchvision.transforms.v2"):
        T.apply_transforms(T_v1.Compose([T_v1.ColorJitter(0.2)]), scene.frame, target)


def test_v2_transforms_pass_including_to_pure_tensor(scene):
    frame, target = T.apply_transforms(
        v2.Compose([v2.RandomHorizontalFlip(p=1.0), v2.ToPureTensor()]), scene.frame, dict(scene.target)
    )
    assert type(frame) is torch.Tensor and type(target["obj_coords"]) is torch.Tensor
    torch.testing.assert_close(target["obj_coords"], scene.target["obj_coords"].as_subclass(torch.Tensor).flip(-1))


def test_other_errors_propagate_unchanged(scene):
    def broken(frame, target):
        raise ValueError("boom")

    with pytest.raises(ValueError, match="^boom$"):
        T.apply_transforms(broken, scene.frame, dict(scene.target))


def test_the_loaders_apply_transforms_through_the_check():
    masks = np.zeros((1, 16, 20), dtype=bool)
    masks[0, 2:8, 3:9] = True
    fields = dict(masks=masks, labels=[1], rotations=np.eye(3)[None], translations=np.array([[0.0, 0.0, 0.5]]),
                  obj_coords=np.zeros((16, 20, 3)), image_id=0)  # fmt: skip
    K = np.array([[20.0, 0, 9.5], [0, 20.0, 7.5], [0, 0, 1]])
    rgb, depth = np.zeros((16, 20, 3), dtype=np.uint8), np.full((16, 20), 0.5, dtype=np.float32)
    with pytest.raises(TypeError, match="PILToTensor -> torchvision.transforms.functional.pil_to_tensor"):
        build_sample(rgb, depth, K, transforms=JointCompose([PILToTensor()]), **fields)
