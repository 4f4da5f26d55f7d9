"""examples/torchvision_references.py: torchvision's detection reference train.py on a BOP folder.

The end-to-end tests run the example against a checkout of torchvision's
``references/detection`` named by ``TORCHVISION_REFERENCES``; they skip without one (the
references are not in the torchvision package, and CI has no network). The functions the
example puts in place of the references' (the dataset and the model line) are tested here
directly, without the references.
"""

import argparse
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from conftest import FEW_PROPOSALS
from torchvision.transforms import v2

from uni6d_tv.transforms import Uni6DPresetEval, Uni6DPresetTrain
from uni6d_tv.tv_tensors import RGBDFrame

REPO = Path(__file__).resolve().parents[1]
EXAMPLE = REPO / "examples" / "torchvision_references.py"
WIDTH, HEIGHT = 128, 96


def _load_example():
    spec = importlib.util.spec_from_file_location("torchvision_references_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


example = _load_example()


@pytest.fixture(scope="module")
def bop_root(tmp_path_factory):
    from uni6d_tv.synth.generate import generate_dataset
    from uni6d_tv.synth.objects import procedural_objects
    from uni6d_tv.synth.scene import SceneConfig

    root = tmp_path_factory.mktemp("bop")
    for split, num_images, seed in (("train_synt", 4, 0), ("test_synt", 2, 1)):
        generate_dataset(root, num_images=num_images, size=(WIDTH, HEIGHT), objects=procedural_objects()[:3],
                         seed=seed, workers=1, scene_config=SceneConfig(objects_per_image=(2, 3)), split=split,
                         progress=False)  # fmt: skip
    return root


def _args(root, **kwargs):
    return argparse.Namespace(data_path=str(root), train_split="train_synt", val_split="test_synt", **kwargs)


class StandInReferences:
    """What the example uses of the references' ``train`` module: ``get_transform``.

    It returns the transforms the references' v2 presets are made of (``--use-v2``, the
    'hflip' policy, flipping every time here), so the chain is checked without a checkout.
    """

    @staticmethod
    def get_transform(is_train, args):
        flip = [v2.RandomHorizontalFlip(p=1.0)] if is_train else []
        return v2.Compose([*flip, v2.ToImage(), v2.ToDtype(torch.float, scale=True),
                           v2.ConvertBoundingBoxFormat("XYXY"), v2.SanitizeBoundingBoxes(), v2.ToPureTensor()])  # fmt: skip


def test_get_dataset_without_v2_gives_uni6d_presets(bop_root):
    args = _args(bop_root, use_v2=False)
    train, num_classes = example.get_dataset(True, args, references=StandInReferences)
    test, _ = example.get_dataset(False, args, references=StandInReferences)
    assert (len(train), len(test)) == (4, 2) and num_classes == train.classes.num_classes == 4  # obj_ids 1-3 + background
    assert isinstance(train.transforms, Uni6DPresetTrain) and isinstance(test.transforms, Uni6DPresetEval)
    frame, _ = test[0]
    assert isinstance(frame, RGBDFrame) and frame.shape == (8, HEIGHT, WIDTH)


def test_get_dataset_with_v2_runs_the_references_v2_chain_on_frames(bop_root):
    from uni6d_tv.datasets import BOPDataset

    train, _ = example.get_dataset(True, _args(bop_root, use_v2=True), references=StandInReferences)
    frame, target = train[0]
    plain_frame, plain_target = BOPDataset(bop_root, "train_synt")[0]
    # ToPureTensor unwrapped everything; the flip moved the frame, masks and object coordinates alike
    assert type(frame) is torch.Tensor and type(target["obj_coords"]) is torch.Tensor
    torch.testing.assert_close(frame, plain_frame.as_subclass(torch.Tensor).flip(-1))
    torch.testing.assert_close(target["masks"], plain_target["masks"].as_subclass(torch.Tensor).flip(-1))
    torch.testing.assert_close(target["obj_coords"], plain_target["obj_coords"].as_subclass(torch.Tensor).flip(-1))
    torch.testing.assert_close(target["rotations"], plain_target["rotations"])
    assert len({len(target[key]) for key in ("boxes", "labels", "masks", "rotations", "translations")}) == 1


def test_build_model_passes_the_datasets_objects_and_trains_a_step(bop_root):
    train, num_classes = example.get_dataset(True, _args(bop_root, use_v2=True), references=StandInReferences)
    torch.manual_seed(0)
    # what train.py passes to get_model for --model bop_uni6d_resnet18_fpn --data-augmentation hflip
    model = example.build_model("uni6d_resnet18_fpn", train, weights=None, weights_backbone=None,
                                num_classes=num_classes, trainable_backbone_layers=None, **FEW_PROPOSALS)  # fmt: skip
    points = model.roi_heads.object_points
    assert points.shape[0] == num_classes and points[1:].abs().amax() > 0
    dataset_points = train.classes.object_points().to(points.dtype)
    for label in range(1, num_classes):  # the model keeps a subset of each class's points
        distances = torch.cdist(points[label], dataset_points[label], compute_mode="donot_use_mm_for_euclid_dist")
        assert distances.amin(1).max() < 1e-6
    assert model.roi_heads.symmetric.nonzero()[:, 0].tolist() == sorted(train.classes.symmetric)
    assert tuple(model.transform.min_size) == (HEIGHT,) and model.transform.max_size == WIDTH
    # normalised with the frames' own depths, not ChannelConfig's 1 m default
    frame = train[0][0]
    depth = frame[3][frame[3] > 0]
    assert model.channels.depth_mean != 1.0 and depth.min() < model.channels.depth_mean < depth.max()

    images, targets = zip(*(train[i] for i in range(2)))  # the references' collate_fn
    model.train()
    losses = model(list(images), list(targets))
    assert {"loss_rt", "loss_abc", "loss_mask"} <= set(losses)
    assert all(torch.isfinite(value) for value in losses.values())
    sum(losses.values()).backward()


def test_register_builders_adds_the_model_names_train_py_asks_for(bop_root):
    import torchvision
    from torchvision.models._api import BUILTIN_MODELS

    from uni6d_tv.datasets import BOPDataset

    names = [f"bop_{arch}" for arch in example.ARCHS]
    try:
        example.register_builders(BOPDataset(bop_root, "train_synt"))
        model = torchvision.models.get_model(names[0], weights=None, weights_backbone=None, num_classes=4,
                                             trainable_backbone_layers=None, _skip_resize=True)  # fmt: skip
        assert model.roi_heads.object_points.shape[0] == 4 and model.transform._skip_resize
    finally:
        for name in names:
            BUILTIN_MODELS.pop(name, None)


def test_import_references_names_what_it_expected(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"references/detection folder \(expected train.py and engine.py"):
        example.import_references(tmp_path)


# --- end to end, with a references checkout ----------------------------------------------------------


def _references_dir():
    folder = os.environ.get(example.REFERENCES_ENV)
    if not folder or not (Path(folder) / "train.py").is_file():
        pytest.skip(
            f"no torchvision references checkout: set {example.REFERENCES_ENV} to the references/detection folder of "
            "a pytorch/vision checkout (the references are not in the torchvision package, and CI has no network)"
        )
    return folder


@pytest.mark.slow
@pytest.mark.parametrize("use_v2", [True, False], ids=["references_v2_presets", "uni6d_presets"])
def test_references_train_py_runs_one_epoch_on_a_bop_folder(bop_root, tmp_path, use_v2):
    references = _references_dir()
    out = tmp_path / "run"
    command = [sys.executable, str(EXAMPLE), "--references", references, "--data-path", str(bop_root),
               "--model", "bop_uni6d_resnet18_fpn", "--device", "cpu", "-j", "0", "--epochs", "1", "-b", "2",
               "--lr", "0.005", "--print-freq", "1", "--output-dir", str(out)] + (["--use-v2"] if use_v2 else [])  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
    result = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert result.returncode == 0, f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    # the references' own log: 4 images in batches of 2, then their pycocotools evaluation
    assert "Epoch: [0]  [1/2]" in result.stdout and "loss_rt" in result.stdout
    assert "IoU metric: bbox" in result.stdout and "IoU metric: segm" in result.stdout
    assert ("using uni6d_tv.transforms" in result.stdout) is not use_v2
    with torch.serialization.safe_globals([argparse.Namespace]):
        checkpoint = torch.load(out / "checkpoint.pth", weights_only=True)
    assert checkpoint["epoch"] == 0 and checkpoint["args"].model == "bop_uni6d_resnet18_fpn"
    assert checkpoint["model"]["roi_heads.object_points"].shape[0] == 4
