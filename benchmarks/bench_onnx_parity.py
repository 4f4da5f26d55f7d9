"""The exported ONNX graph against the eager model, on a demo's checkpoint, at four frame sizes.

Exports a trained demo checkpoint (``uni6d demo`` writes ``<demo>/train/last.pt``) and runs
onnxruntime and the eager model on the real YCB-Video frame ``real_frames/000001`` of
``../shared/data`` and on the demo's last held-out image, each resized as uni6d's v2 resize
does (RGB bilinear, geometry nearest) to 480x640, 240x320, 600x800 and 720x1280. Printed per
frame and size: the detection counts, and the largest differences of the boxes (px), of the RT
head's pose and of the ``abc`` pose against the eager model's own ``abc`` source (degrees,
millimetres), and whether the fallbacks agree.

    python benchmarks/bench_onnx_parity.py --demo uni6d_demo [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import warnings
from pathlib import Path

import numpy as np
import scipy.io
import torch
import torch.nn.functional as F
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import REPO_ROOT, start_run  # noqa: E402
from uni6d_tv import encode_rgbd  # noqa: E402
from uni6d_tv.datasets import BOPDataset  # noqa: E402
from uni6d_tv.engine.checkpoint import load_model  # noqa: E402
from uni6d_tv.export import TensorOutputs, export_onnx  # noqa: E402

REAL_FRAME = REPO_ROOT.parent / "shared" / "data" / "ycbv" / "real_frames" / "000001"
SIZES = ((480, 640), (240, 320), (600, 800), (720, 1280))


def real_frame(prefix: Path) -> torch.Tensor:
    rgb = torch.from_numpy(np.array(Image.open(f"{prefix}-color.png").convert("RGB"))).permute(2, 0, 1)
    meta = scipy.io.loadmat(f"{prefix}-meta.mat")
    depth = np.array(Image.open(f"{prefix}-depth.png")).astype(np.float32) / float(meta["factor_depth"].squeeze())
    K = torch.tensor(meta["intrinsic_matrix"], dtype=torch.float32)
    return encode_rgbd(rgb, torch.from_numpy(depth), K).as_subclass(torch.Tensor)


def at_size(frame: torch.Tensor, height: int, width: int) -> torch.Tensor:
    rgb = F.interpolate(frame[None, :3], size=(height, width), mode="bilinear", antialias=True)[0].clamp(0, 1)
    return torch.cat((rgb, F.interpolate(frame[None, 3:], size=(height, width), mode="nearest")[0]))


def degrees(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Rotation angle between rotations, from the chord: exact near 0, where arccos is flat."""
    return torch.rad2deg(2 * torch.asin(((a.double() - b.double()).flatten(1).norm(dim=-1) / 8**0.5).clamp(max=1)))


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demo", type=Path, default=Path("uni6d_demo"), help="a finished demo's folder")
    parser.add_argument("--real-frame", type=Path, default=REAL_FRAME, help="a YCB-Video frame prefix")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--device", default="cpu")
    args, _ = start_run(parser, argv)
    import onnxruntime

    warnings.simplefilter("ignore")
    model, _, _ = load_model(args.demo / "train" / "last.pt", arch_prefix="uni6d")
    model.eval()
    frames = [("real " + args.real_frame.name, real_frame(args.real_frame))]
    demo = BOPDataset(args.demo / "data", "train_synt")
    frames.append(("demo held-out image", demo[len(demo) - 1][0].as_subclass(torch.Tensor)))
    with tempfile.TemporaryDirectory() as folder:
        path = export_onnx(model, Path(folder) / "model.onnx", example_frame=frames[0][1])
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        names = TensorOutputs(model).output_names
        worst = np.zeros(5)
        for label, base in frames:
            for height, width in SIZES:
                frame = base if tuple(base.shape[-2:]) == (height, width) else at_size(base, height, width)
                model.pose_source = "abc"
                with torch.no_grad():
                    eager = model([frame])[0]
                model.pose_source = None
                graph = dict(zip(names, map(torch.from_numpy, session.run(list(names), {"frame": frame.numpy()}))))
                line = f"{label} {height}x{width}: detections eager {len(eager['boxes'])}, onnx {len(graph['boxes'])}"
                if len(eager["boxes"]) == len(graph["boxes"]) and len(eager["boxes"]):
                    figures = np.array([
                        (eager["boxes"] - graph["boxes"]).abs().max().item(),
                        degrees(eager["rotations_rt"], graph["rotations"]).max().item(),
                        1000 * (eager["translations_rt"] - graph["translations"]).norm(dim=-1).max().item(),
                        degrees(eager["rotations"], graph["rotations_abc"]).max().item(),
                        1000 * (eager["translations"] - graph["translations_abc"]).norm(dim=-1).max().item(),
                    ])  # fmt: skip
                    worst = np.maximum(worst, figures)
                    same = torch.equal(eager["pose_fallback"], graph["pose_fallback_abc"].bool())
                    line += (f"; boxes {figures[0]:.3g} px, RT {figures[1]:.3g}° / {figures[2]:.3g} mm, "
                             f"abc {figures[3]:.3g}° / {figures[4]:.3g} mm, same fallbacks: {same}")  # fmt: skip
                print(line)
    print(f"largest: boxes {worst[0]:.3g} px, RT {worst[1]:.3g}° / {worst[2]:.3g} mm, abc {worst[3]:.3g}° / {worst[4]:.3g} mm")


if __name__ == "__main__":
    main()
