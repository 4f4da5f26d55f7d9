"""Refine a perturbed pose on one real RGB-D frame's depth, and draw the model's outline before and after.

Reads a YCB-Video frame (``<prefix>-color.png``, ``-depth.png``, ``-label.png``, ``-meta.mat``)
with the project's loader, takes one instance's ground-truth pose, turns it by ``--degrees``
about a random axis and moves it by ``--cm`` in a random direction, refines it with
:func:`uni6d_tv.pose.refine_on_depth` on the depth inside the instance's mask, and writes a
picture with the model's outline at the start (red), after the refinement (green) and at the
ground truth (white)::

    python examples/refine_real_frame.py --frame ../shared/data/ycbv/real_video/0001/000001 \\
        --models ../shared/data/ycbv/models --out refined.png

Convention: poses map object to camera, ``x_cam = R x_obj + t``, metres.
"""

import argparse
import math
from pathlib import Path

import cv2
import numpy as np
import torch
from torchvision.models.detection.roi_heads import project_masks_on_boxes

from uni6d_tv.datasets import YCBV_SYMMETRIC_IDS, YCBVideoDataset
from uni6d_tv.frame import frame_points
from uni6d_tv.geometry import project, quaternion_to_rotation_matrix, transform_points
from uni6d_tv.metrics import add_or_add_s_error
from uni6d_tv.overlay import frame_rgb, intrinsics_from_frame
from uni6d_tv.pose import refine_on_depth

COLOURS = {"start": (0, 0, 255), "refined": (0, 220, 0), "ground truth": (255, 255, 255)}  # BGR


def outline(vertices: torch.Tensor, faces: np.ndarray, R: torch.Tensor, t: torch.Tensor, K: torch.Tensor, size) -> list:
    """The contours of the silhouette of the posed mesh, as OpenCV polygons."""
    uv = project(transform_points(R.double(), t.double(), vertices), K.double()).round().numpy().astype(np.int32)
    silhouette = np.zeros(size, np.uint8)
    cv2.fillPoly(silhouette, list(uv[faces]), 255)
    contours, _ = cv2.findContours(silhouette, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return list(contours)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frame", type=Path, required=True, help="a YCB-Video frame prefix, e.g. .../0001/000001")
    parser.add_argument("--models", type=Path, required=True, help="the YCB-Video models folder (<name>/textured.obj)")
    parser.add_argument("--instance", type=int, default=0, help="which instance of the frame (default 0)")
    parser.add_argument("--degrees", type=float, default=20.0, help="starting rotation error (default 20)")
    parser.add_argument("--cm", type=float, default=5.0, help="starting translation error in cm (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("refined.png"))
    args = parser.parse_args(argv)

    folder, name = args.frame.parent, args.frame.name
    dataset = YCBVideoDataset(folder, image_set=None, models=args.models)
    index = [f.name for f in dataset.frames].index(name)
    frame, target = dataset[index]
    if not 0 <= args.instance < len(target["labels"]):
        raise SystemExit(f"--instance must be in 0..{len(target['labels']) - 1}: the frame shows {len(target['labels'])}")
    k = args.instance
    label = int(target["labels"][k])
    mask = target["masks"][k].bool()
    rows, cols = torch.where(mask)
    box = torch.stack((cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)).float()[None]
    mask_probs = project_masks_on_boxes(mask[None].float(), box, torch.zeros(1, dtype=torch.int64), 28)
    points = dataset.classes.object_points(num_points=500)[label][None]
    R_true, t_true = target["rotations"][k : k + 1], target["translations"][k : k + 1]

    g = torch.Generator().manual_seed(args.seed)
    axis = torch.nn.functional.normalize(torch.randn(3, generator=g), dim=0)
    half = math.radians(args.degrees) / 2
    turn = quaternion_to_rotation_matrix(torch.cat((torch.tensor([math.cos(half)]), math.sin(half) * axis))[None])
    R0 = turn @ R_true
    t0 = t_true + args.cm / 100 * torch.nn.functional.normalize(torch.randn(1, 3, generator=g), dim=-1)
    fit = refine_on_depth(
        points, frame_points(frame.as_subclass(torch.Tensor))[None], mask_probs, box, torch.zeros(1, dtype=torch.int64), R0, t0
    )

    symmetric = label in YCBV_SYMMETRIC_IDS
    K = intrinsics_from_frame(frame)
    image = cv2.cvtColor(frame_rgb(frame).permute(1, 2, 0).numpy().copy(), cv2.COLOR_RGB2BGR)
    size = image.shape[:2]
    mesh = dataset.models[label].mesh
    vertices, faces = torch.from_numpy(np.asarray(mesh.vertices, dtype=np.float64)), np.asarray(mesh.faces)
    for what, (R, t) in {"ground truth": (R_true, t_true), "start": (R0, t0), "refined": (fit.rotations, fit.translations)}.items():
        error = float(add_or_add_s_error(R, t, R_true, t_true, points, symmetric))
        print(f"{what:>12}: ADD{'-S' if symmetric else ''} {100 * error:.2f} cm")
        cv2.drawContours(image, outline(vertices, faces, R[0], t[0], K, size), -1, COLOURS[what], 2)
    caption = f"{dataset.class_names[label - 1]}: start {args.degrees:g} deg / {args.cm:g} cm (red), refined (green), truth (white)"
    cv2.putText(image, caption, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), image)
    print(f"wrote {args.out} (valid fit: {bool(fit.valid[0])})")


if __name__ == "__main__":
    main()
