"""Predict 6D poses on one RGB-D image pair and save an overlay.

Loads a uni6d_tv checkpoint (from ``uni6d train``, ``uni6d demo`` or
``examples/train_torchvision_style.py``), reads a colour PNG and a registered depth PNG with
their intrinsics, prints each detection's class, score and pose, and draws the masks and the
posed models' 3D boxes::

    python examples/predict_rgbd.py --checkpoint uni6d_demo/train/last.pt \\
        --rgb uni6d_demo/data/train_synt/000001/rgb/000000.png \\
        --depth uni6d_demo/data/train_synt/000001/depth/000000.png \\
        --K 172.8,172.8,95.5,71.5 --depth-scale 0.0001 --out overlay.png

``--K`` takes ``fx,fy,cx,cy`` or a JSON file (a 3x3 matrix, BOP's ``cam_K``, or ``fx``/``fy``/
``cx``/``cy``); ``--depth-scale`` is metres per depth unit (0.001 for millimetre PNGs; the
datasets of ``uni6d synth`` store 0.1 mm).

Convention: poses map object to camera, ``x_cam = R x_obj + t``, ``t`` in metres.
"""

import argparse

import torch

from uni6d_tv.engine import load_model, parse_intrinsics, predict, read_rgbd
from uni6d_tv.overlay import draw_frame_poses, save_png


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a uni6d_tv checkpoint (.pt)")
    parser.add_argument("--rgb", required=True, help="colour image")
    parser.add_argument("--depth", required=True, help="registered depth image (16-bit PNG, or float metres)")
    parser.add_argument("--K", required=True, help="intrinsics: fx,fy,cx,cy or a JSON file")
    parser.add_argument("--depth-scale", type=float, default=0.001, help="metres per depth unit (default 0.001)")
    parser.add_argument("--score-threshold", type=float, default=0.5)
    parser.add_argument("--out", default="overlay.png", help="overlay PNG to write")
    args = parser.parse_args(argv)

    model, spec, checkpoint = load_model(args.checkpoint, arch_prefix="uni6d")
    class_names = (checkpoint.get("metadata") or {}).get("class_names")
    K = parse_intrinsics(args.K)
    frame = read_rgbd(args.rgb, args.depth, K, depth_scale=args.depth_scale)

    device = torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")
    (prediction,) = predict(model, [frame], device=device)

    keep = prediction["scores"] >= args.score_threshold
    print(f"{int(keep.sum())} detections with score >= {args.score_threshold} ({spec.arch})")
    for label, score, t, q in zip(
        prediction["labels"][keep], prediction["scores"][keep], prediction["translations"][keep],
        prediction["quaternions"][keep],
    ):  # fmt: skip
        name = (class_names or {}).get(int(label), str(int(label)))
        print(f"  {name:<24} score {score:.2f}  t = {[round(x, 4) for x in t.tolist()]} m  "
              f"q (w, x, y, z) = {[round(x, 4) for x in q.tolist()]}")  # fmt: skip

    picture = draw_frame_poses(
        frame,
        prediction,
        K=K,
        object_points=model.object_points,
        style="box",
        class_names=class_names,
        score_threshold=args.score_threshold,
    )
    print(f"saved {save_png(picture, args.out)}")


if __name__ == "__main__":
    main()
