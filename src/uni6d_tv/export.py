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
rotations ``[N, 3, 3]`` and translations ``[N, 3]`` (metres; ``x_cam = R x_obj + t``),
quaternions ``[N, 4]`` ``(w, x, y, z)``, and obj_coords ``[N, 3, M, M]`` when the model
returns them.
"""

import contextlib
import os
import warnings
from pathlib import Path
from typing import Dict, Iterator, Tuple, Union

import torch
from torch import nn, Tensor

__all__ = ["DETECTION_OUTPUTS", "EXPORT_TOLERANCES", "TensorOutputs", "export_onnx", "compare_onnx"]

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
}


class TensorOutputs(nn.Module):
    """A Uni6D model as a function of one frame returning a tuple of tensors.

    Its poses are the RT head's (``pose_source="rt"``, the paper's path), whatever the model's
    ``pose_source``: the fits and ICP of the other sources use operators that ONNX lacks and
    shapes that a trace freezes.

    Args:
        model (Uni6D): the model, in eval mode when it runs.

    Attributes:
        output_names (tuple[str, ...]): the keys of the detections dict, in output order:
            :data:`DETECTION_OUTPUTS`, then ``obj_coords`` when ``model.return_obj_coords``.
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model
        self.output_names = DETECTION_OUTPUTS + (("obj_coords",) if model.return_obj_coords else ())

    def forward(self, frame: Tensor) -> Tuple[Tensor, ...]:
        """Detect in one frame.

        Args:
            frame (Tensor): ``[8, H, W]`` ``encode_rgbd`` frame.

        Returns:
            tuple[Tensor, ...]: the detections' tensors, in the order of ``output_names``.
        """
        with _rt_head_poses(self.model):
            (detections,) = self.model([frame])
        return tuple(detections[name] for name in self.output_names)


@contextlib.contextmanager
def _rt_head_poses(model: nn.Module) -> Iterator[None]:
    """The model returns the RT head's poses (``pose_source="rt"``) inside the block.

    The fits and ICP of the other pose sources use operators that ONNX lacks (SVD,
    quantiles) and shapes that tracing freezes, so the exported graph is the paper's path.
    """
    heads = model.roi_heads
    saved = heads._pose_source  # None (the default) is restored as None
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
    poses are the RT head's (``pose_source="rt"``, the paper's path), whatever the model's
    ``pose_source``: the fits and ICP use operators that ONNX lacks. The
    model's thresholds (score, NMS, detections per image) and sizes (``min_size``,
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
        against the eager model's RT-head poses, as exported.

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
        difference = (exported.to(eager.dtype) - eager).abs()
        differences[name] = difference.max().item() if difference.numel() else 0.0
    return differences
