"""Synthetic RGB-D scenes from meshes, written as a BOP dataset.

:mod:`uni6d_tv.renderer` (shared with the datasets) ray-casts depth, instance ids and object
coordinates of meshes at given poses. Around it: :mod:`~uni6d_tv.synth.objects` (built-in YCB or procedural objects,
mesh folders), :mod:`~uni6d_tv.synth.symmetry` (the symmetries a mesh has, as BOP entries),
:mod:`~uni6d_tv.synth.scene` (random table-top scenes and cameras),
:mod:`~uni6d_tv.synth.realism` (lights, highlights and camera effects of realistic scenes),
:mod:`~uni6d_tv.synth.camera` (a real camera's intrinsics and size, read from its files),
:mod:`~uni6d_tv.synth.shading` (textures, procedural patterns, Lambert shading, backgrounds),
:mod:`~uni6d_tv.synth.sensor` (the depth sensor model),
:mod:`~uni6d_tv.synth.compose` (one image with its labels), :mod:`~uni6d_tv.synth.bop_writer`
(the BOP layout) and :mod:`~uni6d_tv.synth.generate` (the multi-process driver behind
``uni6d synth``).

Convention: metres; OpenCV camera frame; ``x_cam = R x_obj + t``; pixel ``(u, v) = (column,
row)`` with integer pixel centres (see :mod:`uni6d_tv.geometry`). The files written follow
BOP's conventions (millimetres, ``depth * depth_scale`` = mm).

Each name below loads its module on first use (:mod:`uni6d_tv._lazy`).
"""

from typing import TYPE_CHECKING

from .. import _lazy

if TYPE_CHECKING:
    from .bop_writer import DEFAULT_SPLIT, DEPTH_SCALE
    from .camera import TargetCamera, read_camera
    from .compose import ImageSynthesizer, SyntheticImage
    from .generate import generate_dataset
    from .objects import SynthObject, default_objects, load_models_dir, procedural_objects, ycb_objects
    from .realism import Realism
    from .scene import Scene, SceneConfig
    from .sensor import DepthNoise
    from .shading import Appearance

__all__ = [
    "SynthObject",
    "default_objects",
    "load_models_dir",
    "procedural_objects",
    "ycb_objects",
    "Appearance",
    "DepthNoise",
    "Scene",
    "SceneConfig",
    "Realism",
    "TargetCamera",
    "read_camera",
    "ImageSynthesizer",
    "SyntheticImage",
    "generate_dataset",
    "DEFAULT_SPLIT",
    "DEPTH_SCALE",
]

_lazy.install(__name__)
