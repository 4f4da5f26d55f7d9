"""The two Uni6D heads added to Mask R-CNN: the RT head and the abc head.

Each head is torchvision's layers followed by a Uni6D predictor: the RT head is a
:class:`~torchvision.models.detection.faster_rcnn.TwoMLPHead` (two shared FC layers, its own
instance, on the box RoI-pooled features) then :class:`RTPredictor`; the abc head is a
:class:`~torchvision.models.detection.mask_rcnn.MaskRCNNHeads` (four 3x3 convolutions on the
mask RoI-pooled features) then :class:`ABCPredictor`. The predictors are per class, like
torchvision's box and mask predictors: the roi heads select the prediction of each RoI's label.
"""

from typing import Sequence, Tuple

import torch
from torch import nn, Tensor

__all__ = ["RTPredictor", "ABCPredictor", "ROTATION_REPRESENTATIONS", "rotation_size"]

#: the RT predictor's rotation outputs and the numbers of values each regresses per class
ROTATION_REPRESENTATIONS = {"quaternion": 4, "6d": 6}


def rotation_size(rotation_representation: str) -> int:
    """The values per class of ``rotation_representation``, one of :data:`ROTATION_REPRESENTATIONS`.

    Raises:
        ValueError: another representation.
    """
    if rotation_representation not in ROTATION_REPRESENTATIONS:
        raise ValueError(
            f"rotation_representation must be one of {list(ROTATION_REPRESENTATIONS)}, got {rotation_representation!r}"
        )
    return ROTATION_REPRESENTATIONS[rotation_representation]


class RTPredictor(nn.Module):
    """The RT head's two independent branches: a per-class rotation and translation.

    The rotation is the paper's unit quaternion, or with ``rotation_representation="6d"``
    the continuous 6D representation of Zhou et al. (CVPR 2019, "On the Continuity of
    Rotation Representations in Neural Networks"): two 3-vectors that Gram-Schmidt turns
    into the first two columns of ``R`` (:func:`~uni6d_tv.geometry.rotation_6d_to_matrix`).
    Every quaternion and its negative are one rotation, so no continuous map reaches all
    rotations through quaternions; the 6D representation has no such seam.

    *Convention:* quaternions are ``(w, x, y, z)`` (scalar first) of the rotation ``R`` in
    ``x_cam = R x_obj + t``; translations are ``t`` in metres in the OpenCV camera frame.

    The translation branch regresses ``t`` in units of the data's spread,
    ``t = translation_mean + translation_scale * fc(x)``, as torchvision's box coder normalises
    box deltas, so that the layer learns unit-sized outputs at the learning rate the rest of
    the network uses. The quaternion branch starts at the identity rotation for every class and
    the translation at ``translation_mean``, with small weights (as torchvision initialises
    ``bbox_pred``), so the first predictions are well defined and normalising the quaternion
    is stable.

    Args:
        in_channels (int): width of the shared representation.
        num_classes (int): number of classes, background included.
        translation_mean (sequence of 3 floats): ``t`` of a zero output, metres.
        translation_scale (sequence of 3 floats): metres per unit of output, per axis (> 0).
        rotation_representation (str): ``"quaternion"`` (the paper's, ``[K, C, 4]`` outputs) or
            ``"6d"`` (``[K, C, 6]``). The RoI heads read which from the last dimension.
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int,
        *,
        translation_mean: Sequence[float] = (0.0, 0.0, 0.0),
        translation_scale: Sequence[float] = (1.0, 1.0, 1.0),
        rotation_representation: str = "quaternion",
    ):
        super().__init__()
        size = rotation_size(rotation_representation)
        mean = torch.as_tensor(translation_mean, dtype=torch.float32)
        scale = torch.as_tensor(translation_scale, dtype=torch.float32)
        if mean.shape != (3,) or scale.shape != (3,) or not bool((scale > 0).all()):
            raise ValueError(
                f"translation_mean and translation_scale must be 3 floats, the scale positive (metres), "
                f"got {translation_mean} and {translation_scale}"
            )
        self.num_classes = num_classes
        self.rotation_representation = rotation_representation
        # the quaternion layer keeps its name with either representation: checkpoints load as before
        self.quaternion = nn.Linear(in_channels, num_classes * size)
        self.translation = nn.Linear(in_channels, num_classes * 3)
        for layer in (self.quaternion, self.translation):
            nn.init.normal_(layer.weight, std=0.001)
            nn.init.zeros_(layer.bias)
        with torch.no_grad():
            # the identity rotation: w = 1, or the columns (1, 0, 0) and (0, 1, 0)
            start = torch.tensor([1.0, 0, 0, 0] if size == 4 else [1.0, 0, 0, 0, 1, 0])
            self.quaternion.bias.view(num_classes, size)[:] = start
        self.register_buffer("translation_mean", mean)
        self.register_buffer("translation_scale", scale)

    def forward(self, x: Tensor) -> Tuple[Tensor, Tensor]:
        """Predict every class's pose for each RoI.

        Args:
            x (Tensor): ``[K, in_channels]`` RoI representations.

        Returns:
            tuple[Tensor, Tensor]: unit quaternions ``[K, num_classes, 4]`` (or the 6D
            representation ``[K, num_classes, 6]``) and translations ``[K, num_classes, 3]``
            (metres), float32 also under autocast.
        """
        x = x.flatten(start_dim=1)
        # float32 from here whatever autocast ran the layers in: unit norm and millimetres need it
        size = ROTATION_REPRESENTATIONS[self.rotation_representation]
        rotations = self.quaternion(x).float().view(-1, self.num_classes, size)
        if self.rotation_representation == "quaternion":
            rotations = rotations / rotations.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        translations = self.translation(x).float().view(-1, self.num_classes, 3)
        return rotations, translations * self.translation_scale + self.translation_mean


class ABCPredictor(nn.Module):
    """The abc head's 1x1 convolution: per-class object coordinates on the RoI grid.

    *Convention:* object coordinates are ``(a, b, c)`` in metres in the object's model frame,
    the points ``x_obj`` with ``x_cam = R x_obj + t``.

    Args:
        in_channels (int): channels of the abc head's last convolution.
        num_classes (int): number of classes, background included.
    """

    def __init__(self, in_channels: int, num_classes: int):
        super().__init__()
        self.num_classes = num_classes
        self.coords = nn.Conv2d(in_channels, num_classes * 3, kernel_size=1)
        # coordinates are metres around the model origin: start near 0, like bbox_pred
        nn.init.normal_(self.coords.weight, std=0.001)
        nn.init.zeros_(self.coords.bias)

    def forward(self, x: Tensor) -> Tensor:
        """Predict every class's object coordinates.

        Args:
            x (Tensor): ``[K, in_channels, M, M]`` abc head features.

        Returns:
            Tensor: ``[K, num_classes, 3, M, M]`` object coordinates (metres).
        """
        coords = self.coords(x)
        return coords.view(coords.shape[0], self.num_classes, 3, *coords.shape[-2:])
