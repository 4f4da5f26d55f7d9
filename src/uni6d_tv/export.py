"""Export a Uni6D model to ONNX, and check the exported graph against the eager model.

Tracing and ONNX need tensors in and tuples of tensors out, so :class:`TensorOutputs` wraps the
model: one ``encode_rgbd`` frame in, the detections' tensors out in the order of its
``output_names``. :func:`export_onnx` traces it (``torch.onnx.export(dynamo=False)``) with a
dynamic frame size and detection count; :func:`compare_onnx` runs the file in onnxruntime and
returns the largest difference to the eager model per output.

Example::

    model, _, _ = uni6d_tv.load_model("runs/r18/last.pt")
    export_onnx(model, "uni6d.onnx", example_frame=frame)
    print(compare_onnx("uni6d.onnx", model, other_frame))  # {"boxes": 3e-05, ...}

Needs the ``export`` extra (``pip install uni6d-tv[export]``: onnx, onnxruntime) for ONNX.

Convention: the outputs are those of :class:`~uni6d_tv.models.Uni6D` in eval mode, for one
image: boxes ``[N, 4]`` in pixels, labels ``[N]``, scores ``[N]``, masks ``[N, 1, H, W]``,
rotations ``[N, 3, 3]`` and translations ``[N, 3]`` (the RT head's; metres;
``x_cam = R x_obj + t``), quaternions ``[N, 4]`` ``(w, x, y, z)``, the ``abc`` pose
(rotations_abc ``[N, 3, 3]``, translations_abc ``[N, 3]``, pose_fallback_abc ``[N]``, see
:func:`abc_pose`), and obj_coords ``[N, 3, M, M]`` when the model returns them.
"""

import contextlib
import os
import warnings
from pathlib import Path
from typing import Dict, Iterator, Tuple, Union

import torch
from torch import nn, Tensor

__all__ = [
    "DETECTION_OUTPUTS",
    "ABC_POSE_OUTPUTS",
    "EXPORT_TOLERANCES",
    "TensorOutputs",
    "abc_pose",
    "export_onnx",
    "compare_onnx",
]

#: The per-detection outputs of every Uni6D model, in the order :class:`TensorOutputs` returns them.
DETECTION_OUTPUTS = ("boxes", "labels", "scores", "masks", "rotations", "translations", "quaternions")

#: The largest absolute difference to eager that ``uni6d export`` accepts per output, in the
#: output's units: boxes in pixels; a rotation-matrix or quaternion entry of 1e-3 is about 0.06
#: degrees; translations and object coordinates in metres (0.5 mm); mask and score probabilities.
EXPORT_TOLERANCES = {
    "boxes": 0.5,
    "labels": 0.0,
    "scores": 1e-3,
    "masks": 1e-2,
    "rotations": 1e-3,
    "translations": 5e-4,
    "quaternions": 1e-3,
    "obj_coords": 5e-4,
    "rotations_abc": 1e-3,
    "translations_abc": 5e-4,
    "pose_fallback_abc": 0.0,
}


#: The outputs of the ``abc`` pose that :class:`TensorOutputs` adds (``abc_pose=True``):
#: ``uni6d_tv.models.pose_output_keys("abc")``.
ABC_POSE_OUTPUTS = ("rotations_abc", "translations_abc", "pose_fallback_abc")


class TensorOutputs(nn.Module):
    """A Uni6D model as a function of one frame returning a tuple of tensors.

    Its ``rotations`` / ``translations`` / ``quaternions`` are the RT head's
    (``pose_source="rt"``, the paper's path), whatever the model's ``pose_source``: ICP and the
    other sources' searches use operators that ONNX lacks and shapes that a trace freezes. With
    ``abc_pose`` it adds the ``abc`` source's pose, :func:`abc_pose` of the model's own outputs,
    which only uses operators ONNX has.

    Args:
        model (Uni6D): the model, in eval mode when it runs.
        abc_pose (bool): add :data:`ABC_POSE_OUTPUTS` (runs the abc head).

    Attributes:
        output_names (tuple[str, ...]): the keys of the detections dict, in output order:
            :data:`DETECTION_OUTPUTS`, then :data:`ABC_POSE_OUTPUTS` with ``abc_pose``, then
            ``obj_coords`` when ``model.return_obj_coords``.
    """

    def __init__(self, model: nn.Module, *, abc_pose: bool = True):
        super().__init__()
        self.model = model
        self.abc_pose = abc_pose
        self.output_names = (
            DETECTION_OUTPUTS
            + (ABC_POSE_OUTPUTS if abc_pose else ())
            + (("obj_coords",) if model.return_obj_coords else ())
        )

    def forward(self, frame: Tensor) -> Tuple[Tensor, ...]:
        """Detect in one frame.

        Args:
            frame (Tensor): ``[8, H, W]`` ``encode_rgbd`` frame.

        Returns:
            tuple[Tensor, ...]: the detections' tensors, in the order of ``output_names``.
        """
        returns_obj_coords = self.model.return_obj_coords
        with _rt_head_poses(self.model), _obj_coords_returned(self.model, returns_obj_coords or self.abc_pose):
            (detections,) = self.model([frame])
        if self.abc_pose:
            detections.update(zip(ABC_POSE_OUTPUTS, abc_pose(frame, detections)))
        return tuple(detections[name] for name in self.output_names)


def abc_pose(frame: Tensor, detections: Dict[str, Tensor]) -> Tuple[Tensor, Tensor, Tensor]:
    """The ``abc`` pose of each detection from a model's outputs, with operators ONNX has.

    A robust rigid fit (:func:`uni6d_tv.pose.fit_rigid_horn_irls`, the re-weighting and
    constants of the eager ``abc`` source) of each detection's object coordinates to the
    frame's camera points on the same ``M x M`` RoI grid of its box:

    - camera points: the frame's ``(x, y, depth)`` channels at full resolution, sampled at
      the nearest pixel of each cell centre of the box (:func:`uni6d_tv.pose.sample_roi_grid`,
      RoI-Align's grid);
    - weights: the pasted mask probability ``p`` sampled the same way, times ``p >= 0.5``,
      times measured depth (``depth > 0``);
    - a detection with fewer than 16 distinct weighted pixels keeps the RT head's pose (``fallback``).

    Convention: ``x_cam = R x_obj + t``, metres; boxes in the frame's pixels.

    Args:
        frame (Tensor): ``[8, H, W]`` ``encode_rgbd`` frame.
        detections (dict[str, Tensor]): the model's eval outputs for that frame with
            ``obj_coords`` ``[N, 3, M, M]`` (``return_obj_coords=True``): ``boxes [N, 4]``,
            ``masks [N, 1, H, W]`` probabilities, ``rotations [N, 3, 3]``, ``translations [N, 3]``.

    Returns:
        tuple[Tensor, Tensor, Tensor]: ``rotations [N, 3, 3]``, ``translations [N, 3]`` and
        ``fallback [N]`` bool.
    """
    from .frame import FRAME_LAYOUT
    from .models.pose_sources import abc_correspondences, fit_abc_pose
    from .pose import fit_rigid_horn_irls, roi_grid_pixels, sample_roi_grid

    if "obj_coords" not in detections:
        raise ValueError("abc_pose needs the detections' obj_coords: run the model with return_obj_coords=True")
    coords, boxes = detections["obj_coords"], detections["boxes"]
    grid = coords.shape[-1]
    count = boxes.shape[0]
    depth = FRAME_LAYOUT.depth
    points = torch.stack((frame[FRAME_LAYOUT.xy.start], frame[FRAME_LAYOUT.xy.start + 1], frame[depth]))
    first_image = torch.zeros(count, dtype=torch.int64, device=boxes.device)
    observed = sample_roi_grid(points[None], first_image, boxes, grid).flatten(2).transpose(1, 2)
    own_mask = torch.arange(count, device=boxes.device)
    probability = sample_roi_grid(detections["masks"], own_mask, boxes, grid).flatten(1)
    estimate = fit_abc_pose(
        abc_correspondences(coords, observed, probability),
        roi_grid_pixels(boxes, grid, points.shape[-2:]),
        detections["rotations"],
        detections["translations"],
        fit=fit_rigid_horn_irls,
    )
    return estimate.rotations, estimate.translations, estimate.fallback


@contextlib.contextmanager
def _obj_coords_returned(model: nn.Module, returned: bool) -> Iterator[None]:
    """The model returns ``obj_coords`` (runs the abc head) inside the block when ``returned``."""
    saved = model.return_obj_coords
    model.return_obj_coords = returned
    try:
        yield
    finally:
        model.return_obj_coords = saved


@contextlib.contextmanager
def _rt_head_poses(model: nn.Module) -> Iterator[None]:
    """The model returns the RT head's poses (``pose_source="rt"``) inside the block.

    ICP and the searches of the other pose sources use operators that ONNX lacks (quantiles)
    and shapes that tracing freezes; the abc fit is added by :func:`abc_pose` instead.
    """
    heads = model.roi_heads
    saved = heads.requested_pose_source  # None (the default) is restored as None
    heads.pose_source = "rt"
    try:
        yield
    finally:
        heads.pose_source = saved


def _plain(frame: Tensor) -> Tensor:
    """The frame as a plain float32 tensor (tracing records no tensor subclass)."""
    if not isinstance(frame, Tensor) or frame.ndim != 3:
        raise ValueError(f"expected one [8, H, W] encode_rgbd frame, got {getattr(frame, 'shape', type(frame))}")
    return frame.detach().as_subclass(Tensor).to(torch.float32)


def export_onnx(
    model: nn.Module,
    path: Union[str, os.PathLike],
    *,
    example_frame: Tensor,
    opset_version: int = 17,
) -> Path:
    """Export the model's inference path to an ONNX file through :class:`TensorOutputs`.

    The graph takes one frame ``"frame"`` ``[8, H, W]`` of any ``H, W`` and returns one output
    per name of ``TensorOutputs.output_names``, each with a dynamic detection count ``N``. Its
    poses are the RT head's (``pose_source="rt"``, the paper's path) and the ``abc`` fit's
    (:func:`abc_pose`), whatever the model's ``pose_source``: ICP and the searches use
    operators that ONNX lacks. The model's thresholds (score, NMS, detections per image) and sizes (``min_size``,
    ``max_size``) are constants of the graph, as in torchvision's ONNX export of Mask R-CNN.

    Args:
        model (Uni6D): the model to export; it is traced in eval mode on the CPU.
        path (str or PathLike): the ``.onnx`` file to write.
        example_frame (Tensor): ``[8, H, W]`` ``encode_rgbd`` frame to trace with.
        opset_version (int): the ONNX opset (at least 11, for torchvision's RoI ops).

    Returns:
        Path: ``path``.
    """
    wrapper = TensorOutputs(model).eval()
    names = wrapper.output_names
    dynamic_axes = {"frame": {1: "height", 2: "width"}, **{name: {0: "detections"} for name in names}}
    dynamic_axes["masks"].update({2: "height", 3: "width"})
    path = Path(path)
    with torch.no_grad(), warnings.catch_warnings():
        # the tracer's warnings name the shape checks and constants it records; the graph is
        # checked against eager by compare_onnx, not by reading them
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            wrapper,
            (_plain(example_frame),),
            str(path),
            dynamo=False,
            opset_version=opset_version,
            input_names=["frame"],
            output_names=list(names),
            dynamic_axes=dynamic_axes,
        )
    return path


def compare_onnx(path: Union[str, os.PathLike], model: nn.Module, frame: Tensor) -> Dict[str, float]:
    """Run an exported file in onnxruntime and the eager model on one frame; compare outputs.

    Args:
        path (str or PathLike): a file written by :func:`export_onnx` for ``model``.
        model (Uni6D): the eager model.
        frame (Tensor): ``[8, H, W]`` ``encode_rgbd`` frame, of any size.

    Returns:
        dict[str, float]: per output, the largest absolute difference (0.0 for no detections),
        against the eager :class:`TensorOutputs` (RT-head and abc poses, as exported).

    Raises:
        ImportError: onnxruntime is not installed.
        ValueError: the two disagree on the number of detections or on an output's shape.
    """
    try:
        import onnxruntime
    except ImportError as exc:
        raise ImportError("checking an ONNX export needs onnxruntime: pip install uni6d-tv[export]") from exc
    wrapper = TensorOutputs(model).eval()
    frame = _plain(frame)
    with torch.no_grad():
        expected = wrapper(frame)
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(list(wrapper.output_names), {"frame": frame.numpy()})
    if len(expected[0]) == 0:
        warnings.warn(
            f"the eager model finds no detections in the {list(frame.shape)} frame compared: only the "
            "(empty) outputs' shapes were checked; compare on a frame with objects the model detects",
            stacklevel=2,
        )
    differences = {}
    for name, eager, exported in zip(wrapper.output_names, expected, got):
        exported = torch.from_numpy(exported)
        if exported.shape != eager.shape:
            raise ValueError(
                f"the ONNX graph gives {name} of shape {list(exported.shape)} but the eager model "
                f"{list(eager.shape)} on a {list(frame.shape)} frame"
            )
        difference = (exported.to(torch.float64) - eager.to(torch.float64)).abs()  # bool fallbacks too
        differences[name] = difference.max().item() if difference.numel() else 0.0
    return differences
