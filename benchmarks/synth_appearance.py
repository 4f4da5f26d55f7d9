"""How unlike the background the objects look, and how much their surface varies, per design.

For each appearance design (the objects' colouring and the background) it renders the same
random scenes of the demo's objects and compares the object pixels with the background
pixels on two per-pixel features: HSV saturation and local contrast (the standard deviation
of the luminance in a 5x5 window). It prints the overlap of the two pixel populations' joint
histograms (histogram intersection: 1 = indistinguishable, 0 = disjoint) and the spread of
each object's own luminance (0 for a flat colour under one light would be only shading),
with ratios against the 0.2.0 design (flat colours on the saturated noise background).

    python benchmarks/synth_appearance.py [--images 40] [--size 192 144]
"""

from __future__ import annotations

import argparse
import dataclasses

import cv2
import numpy as np

from uni6d_tv.demo import DEMO_OBJECTS
from uni6d_tv.synth.compose import ImageSynthesizer
from uni6d_tv.synth.objects import flat_color, ycb_objects
from uni6d_tv.synth.scene import SceneConfig
from uni6d_tv.synth.shading import Appearance

_BINS = 16


def features(rgb: np.ndarray) -> np.ndarray:
    """``[H, W, 2]`` per-pixel saturation and 5x5 luminance standard deviation, both in [0, 1]."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    luminance = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
    mean = cv2.blur(luminance, (5, 5))
    contrast = np.sqrt(np.maximum(cv2.blur(luminance**2, (5, 5)) - mean**2, 0.0))
    return np.stack((hsv[..., 1] / 255.0, np.clip(contrast * 4.0, 0.0, 1.0)), axis=-1)


def measure(objects, background: str, images: int, size) -> dict:
    config = SceneConfig(objects_per_image=(2, 4), background=background)
    synthesizer = ImageSynthesizer(objects, size, seed=0, scene_config=config)
    object_features, background_features, spreads = [], [], []
    for index in range(images):
        image = synthesizer(index)
        values = features(image.rgb)
        instance = image.render.instance
        # leave out the 2-pixel rims, where the 5x5 window mixes object and background
        inside = cv2.erode((instance >= 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        outside = cv2.erode((instance < 0).astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        object_features.append(values[inside])
        background_features.append(values[outside])
        luminance = image.rgb.mean(axis=2) / 255.0
        spreads += [float(luminance[inside & (instance == i)].std()) for i in range(len(image.scene.obj_ids))
                    if (inside & (instance == i)).sum() > 20]  # fmt: skip
    edges = np.linspace(0.0, 1.0 + 1e-6, _BINS + 1)
    histograms = []
    for values in (np.concatenate(object_features), np.concatenate(background_features)):
        histogram, *_ = np.histogram2d(values[:, 0], values[:, 1], bins=(edges, edges))
        histograms.append(histogram / histogram.sum())
    return {"overlap": float(np.minimum(*histograms).sum()), "object_spread": float(np.median(spreads))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=40)
    parser.add_argument("--size", type=int, nargs=2, default=(192, 144), metavar=("W", "H"))
    parser.add_argument("--cycles", type=float, nargs="+", default=(1.0, 2.0, 4.0), help="pattern cycles to try")
    args = parser.parse_args()
    flat = [dataclasses.replace(o, appearance=Appearance.flat(flat_color(o.obj_id))) for o in ycb_objects(DEMO_OBJECTS)]
    designs = [("flat colours, noise background (0.2.0)", flat, "noise")]
    for cycles in args.cycles:
        patterned = ycb_objects(DEMO_OBJECTS, pattern_cycles=cycles)
        designs += [(f"pattern {cycles:g} cycles, noise background", patterned, "noise"),
                    (f"pattern {cycles:g} cycles, desaturated background", patterned, "desaturated")]  # fmt: skip
    print(f"{args.images} scenes of {', '.join(DEMO_OBJECTS)} at {args.size[0]}x{args.size[1]}, seed 0")
    print(f"{'design':<48} {'overlap':>8} {'ratio':>6} {'object lum. std':>16} {'ratio':>6}")
    reference = None
    for name, objects, background in designs:
        result = measure(objects, background, args.images, tuple(args.size))
        reference = reference or result
        print(f"{name:<48} {result['overlap']:8.3f} {result['overlap'] / reference['overlap']:6.2f} "
              f"{result['object_spread']:16.3f} {result['object_spread'] / reference['object_spread']:6.2f}")  # fmt: skip


if __name__ == "__main__":
    main()
