"""The models package's redesign changes no behaviour: the old code and this checkout, given the
same seed, build bit-identical weights and compute identical losses and detections.

Each side runs in its own interpreter (``PYTHONPATH`` picks the sources), builds
``uni6d_resnet18_fpn`` for a few small configurations, takes one training forward (the losses)
and one eval forward (every output, all pose sources included), resamples a dataset's model
points (and YCB-Video's, where the reference data is present), and saves it all; the test
compares the two files. The old code is an untouched copy of main before the redesign.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

TESTS = Path(__file__).resolve().parent
SRC = TESTS.parent / "src"
# the old side: the `src` of a checkout of the revision to compare against, e.g. from `git archive`
OLD_SRC = Path(os.environ.get("UNI6D_OLD_SRC", "/nonexistent"))
YCBV_MODELS = TESTS.parents[1] / "shared" / "data" / "ycbv" / "models"  # used where present

# one training and one eval forward per configuration; the seed fixes init, sampling and the scene
SCRIPT = r"""
import sys
import numpy as np
import torch

sys.path.insert(0, sys.argv[2])  # the tests folder, for conftest's analytic scenes
from conftest import FEW_PROPOSALS, Primitive, make_scene
from uni6d_tv.models import uni6d_resnet18_fpn

torch.set_num_threads(1)
K = torch.tensor([[90.0, 0, 31.5], [0, 90.0, 23.5], [0, 0, 1]], dtype=torch.float64)
cube = Primitive("cuboid", (0.04, 0.03, 0.02), torch.eye(3, dtype=torch.float64),
                 torch.tensor([0.01, 0.0, 0.5], dtype=torch.float64), 1)
ball = Primitive("sphere", (0.03,), torch.eye(3, dtype=torch.float64),
                 torch.tensor([-0.06, 0.02, 0.55], dtype=torch.float64), 2)
plane = (torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 0.8)
scene = make_scene(48, 64, K=K, objects=[cube, ball], plane=plane, hole_fraction=0.0)
keys = ("boxes", "labels", "masks", "rotations", "translations", "obj_coords")
target = {k: scene.target[k] for k in keys}
points = {1: np.random.default_rng(1).uniform(-0.04, 0.04, (300, 3)), 2: np.random.default_rng(2).normal(0, 0.02, (40, 3))}
common = dict(
    num_classes=3, weights_backbone=None, object_points=points, symmetric_classes=[2], num_model_points=64,
    fpn_channels=16, representation_size=32, mask_head_layers=(16, 16), min_size=48, max_size=80,
    box_detections_per_img=6, box_score_thresh=0.0, **FEW_PROPOSALS,
)
configs = {
    "default": {},
    "variants": dict(channels="rgbd+uv+pe", abc_input_colour=True, rotation_representation="6d",
                     abc_rois_per_image=None, loss_weights={"rt": 2.0, "abc": 0.5}),
    "paper_heads": dict(channels="rgbd", rt_input_geometry=False, trainable_backbone_layers=2,
                        pose_source="rt", return_obj_coords=True),
}
saved = {}
for name, extra in configs.items():
    torch.manual_seed(0)
    model = uni6d_resnet18_fpn(**{**common, **extra})
    saved[name + "/state"] = {k: v.clone() for k, v in model.state_dict().items()}
    model.train()
    torch.manual_seed(1)
    losses = model([scene.frame], [target])
    saved[name + "/losses"] = {k: v.detach() for k, v in losses.items()}
    model.eval()
    model.return_pose_candidates = name != "paper_heads"
    with torch.no_grad():
        (detections,) = model([scene.frame])
    saved[name + "/eval"] = detections
# the datasets' seeded resampling of model points, to fewer and to more points
from uni6d_tv.datasets import DatasetClasses

generator = torch.Generator().manual_seed(3)
dataset_points = {1: torch.rand(40, 3, generator=generator), 2: torch.rand(7, 3, generator=generator)}
classes = DatasetClasses(
    eval_points={}, symmetric=(), diameters={}, names={}, obj_ids={1: 4, 2: 11}, points=dataset_points
)
saved["datasets/object_points"] = {"table": classes.object_points(16)}
if len(sys.argv) > 3:  # YCB-Video's evaluation points, subsampled to the model points
    from uni6d_tv.datasets import load_ycbv_models

    models = load_ycbv_models(sys.argv[3], meshes=False, num_points=64)
    saved["datasets/ycbv_points"] = {str(i): models[i].points for i in sorted(models)}
torch.save(saved, sys.argv[1])
"""


def _run(src: Path, out: Path) -> dict:
    subprocess.run(
        [sys.executable, "-c", SCRIPT, str(out), str(TESTS)] + ([str(YCBV_MODELS)] if YCBV_MODELS.is_dir() else []),
        check=True,
        env={**os.environ, "PYTHONPATH": str(src), "OMP_NUM_THREADS": "1"},
        timeout=600,
    )
    return torch.load(out, weights_only=True)


@pytest.mark.skipif(not (OLD_SRC / "uni6d_tv").is_dir(), reason="set UNI6D_OLD_SRC to the src/ of the revision to compare against")
def test_same_seed_gives_the_old_weights_losses_and_detections(tmp_path):
    old = _run(OLD_SRC, tmp_path / "old.pt")
    new = _run(SRC, tmp_path / "new.pt")
    assert sorted(new) == sorted(old)
    for part in old:
        assert list(new[part]) == list(old[part]), f"{part}: keys differ"
        for key, value in old[part].items():
            assert new[part][key].dtype == value.dtype, f"{part}[{key}]"
            assert torch.equal(new[part][key], value), f"{part}[{key}] differs"
    assert ("datasets/ycbv_points" in old) == YCBV_MODELS.is_dir()
    # the comparison saw detections and pose candidates, not empty outputs
    assert old["default/eval"]["boxes"].shape[0] > 0
    assert any(key.startswith("rotations_") and key != "rotations_rt" for key in old["default/eval"])
