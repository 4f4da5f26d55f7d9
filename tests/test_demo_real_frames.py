"""``uni6d demo --real-frames``: a YCB-Video root rendered here, checked, written as a BOP test
split at the demo's size, the missing-parts errors, and a tiny run end to end."""

import json
import os
import shutil
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import trimesh

from uni6d_tv.cli.demo import settings_from_args
from uni6d_tv.datasets import BOPDataset
from uni6d_tv.demo import DemoSettings, run_demo
from uni6d_tv.demo.real_frames import REAL_SPLIT, open_real_frames, write_real_split
from uni6d_tv.renderer import RaycastRenderer
from uni6d_tv.synth.bop_writer import write_models
from uni6d_tv.synth.objects import load_models_dir

WIDTH, HEIGHT = 96, 72
K = np.array([[110.0, 0.0, 47.5], [0.0, 108.0, 35.5], [0.0, 0.0, 1.0]])
# classes.txt names four; the frames show 1 and 3, and the models folder has no 104
CLASSES = ("101_box", "102_cylinder", "103_cone", "104_absent")
FACTOR_DEPTH = 10000

# the tiny run's sizes: 64x48 keeps the frames' 4:3
TINY = {
    "data": {"image_size": [64, 48], "num_train": 6, "num_test": 2, "eval_points": 100, "num_overlays": 1,
             "num_real": 3, "objects_per_image": [1, 2]},
    "train": {"epochs": 1, "batch_size": 2, "lr_milestones": [], "rt_weights": [1], "rt_weight_milestones": [0]},
    "model": {"num_model_points": 64},
}  # fmt: skip


def _meshes():
    meshes = {
        1: trimesh.creation.box(extents=(0.07, 0.05, 0.04)),
        2: trimesh.creation.cylinder(radius=0.025, height=0.08, sections=20),
        3: trimesh.creation.cone(radius=0.03, height=0.07, sections=20),
    }
    for obj_id, mesh in meshes.items():  # vertex colours: the meshes bring their own appearance
        rng = np.random.default_rng(obj_id)
        mesh.visual.vertex_colors = rng.integers(40, 255, (len(mesh.vertices), 4)).astype(np.uint8)
    return meshes


def _rotation(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _write_frame(prefix, renderer, cls_indexes, rotations, translations):
    prefix.parent.mkdir(parents=True, exist_ok=True)
    out = renderer.render(cls_indexes, rotations, translations, K, WIDTH, HEIGHT)
    label = np.zeros((HEIGHT, WIDTH), np.uint8)
    for j, cls in enumerate(cls_indexes):
        label[out.instance == j] = cls
    rgb = np.where(label[..., None] > 0, 40 * label[..., None] + 60, 30).astype(np.uint8).repeat(3, axis=2)
    table = np.where(out.depth > 0, out.depth, 0.7)  # a wall behind the objects, as a sensor sees one
    assert cv2.imwrite(str(prefix) + "-color.png", rgb)
    assert cv2.imwrite(str(prefix) + "-depth.png", np.round(table * FACTOR_DEPTH).astype(np.uint16))
    assert cv2.imwrite(str(prefix) + "-label.png", label)
    meta = {
        "cls_indexes": np.array(cls_indexes, dtype=np.uint8)[:, None],
        "poses": np.concatenate((np.stack(rotations), np.array(translations)[:, :, None]), axis=2).transpose(1, 2, 0),
        "intrinsic_matrix": K,
        "factor_depth": np.array([[FACTOR_DEPTH]], dtype=np.uint16),
    }
    scipy.io.savemat(str(prefix) + "-meta.mat", meta)
    return label, table


def _make_root(root: Path) -> dict:
    """A YCB-Video root: three frames of video 0007 (two in the keyframe set), three models."""
    meshes = _meshes()
    for cls, name in enumerate(CLASSES[:3], start=1):
        folder = root / "models" / name
        folder.mkdir(parents=True)
        np.savetxt(folder / "points.xyz", meshes[cls].sample(300, seed=cls), fmt="%.6f")
        meshes[cls].export(folder / "textured.ply")
    (root / "classes.txt").write_text("\n".join(CLASSES) + "\n")
    renderer = RaycastRenderer(meshes)
    frames = {
        "0007/000001": ([1, 3], [_rotation([1, 1, 0], 0.6), _rotation([1, 0, 0], 2.0)], [[-0.03, 0.0, 0.4], [0.035, 0.01, 0.45]]),
        "0007/000002": ([3], [_rotation([0, 1, 0], 1.3)], [[0.0, 0.0, 0.35]]),
        "0007/000003": ([1], [_rotation([0, 0, 1], 0.4)], [[0.01, -0.01, 0.38]]),
    }  # fmt: skip
    written = {key: _write_frame(root / "data" / key, renderer, *value) for key, value in frames.items()}
    (root / "image_sets").mkdir()
    (root / "image_sets" / "keyframe.txt").write_text("0007/000001\n0007/000003\n")
    (root / "image_sets" / "train.txt").write_text("0007/000002\n")
    return {"frames": frames, "written": written}


@pytest.fixture(scope="module")
def ycbv_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("YCB_Video_Dataset")
    return root, _make_root(root)


# --- reading and writing the real frames -------------------------------------------------------


def test_open_real_frames_finds_the_objects_camera_and_frames(ycbv_root):
    root, _ = ycbv_root
    real = open_real_frames(root, max_frames=10)  # no test set: keyframe is chosen
    assert real.layout == "ycbv" and real.image_set == "keyframe"
    assert [(scene, im) for scene, im, _ in real.frames] == [(7, 1), (7, 3)]
    assert real.names == {1: "101_box", 3: "103_cone"}  # only what the frames show, by class id
    assert (real.camera.width, real.camera.height) == (WIDTH, HEIGHT)
    np.testing.assert_allclose(real.camera.matrix, K)
    objects = real.objects()
    assert [(o.obj_id, o.name, o.appearance.kind) for o in objects] == [(1, "101_box", "vertex"), (3, "103_cone", "vertex")]
    assert [(s, i) for s, i, _ in open_real_frames(root, image_set="train", max_frames=10).frames] == [(7, 2)]


def test_max_frames_spreads_the_frames_over_the_set(ycbv_root, tmp_path):
    root, _ = ycbv_root
    (tmp_path / "image_sets").mkdir()
    listing = "\n".join(f"0007/00000{i}" for i in (1, 2, 3)) + "\n"
    for name in ("data", "models", "classes.txt"):
        (tmp_path / name).symlink_to(root / name)
    (tmp_path / "image_sets" / "all.txt").write_text(listing)
    assert [i for _, i, _ in open_real_frames(tmp_path, image_set="all", max_frames=2).frames] == [1, 3]
    assert [i for _, i, _ in open_real_frames(tmp_path, image_set="all", max_frames=1).frames] == [1]


def test_load_models_dir_takes_ids_from_class_names(ycbv_root):
    root, _ = ycbv_root
    objects = load_models_dir(root / "models", class_names=("x", "103_cone", "101_box"))
    assert [(o.obj_id, o.name) for o in objects] == [(3, "101_box"), (2, "103_cone")]  # 102 is not named: left out
    assert [o.obj_id for o in load_models_dir(root / "models")] == [1, 2, 3]  # sorted name order, as before


def test_real_split_holds_the_frames_at_the_demo_size(ycbv_root, tmp_path):
    root, made = ycbv_root
    real = open_real_frames(root, max_frames=10)
    objects = real.objects()
    write_models(tmp_path, objects)
    size = (48, 36)  # half the frames' size
    split_dir = write_real_split(real, tmp_path, size, objects)
    assert split_dir == tmp_path / REAL_SPLIT
    dataset = BOPDataset(tmp_path, REAL_SPLIT)
    assert dataset.image_keys == [(7, 1), (7, 3)]
    for index, key in enumerate(("0007/000001", "0007/000003")):
        frame, target = dataset[index]
        assert frame.shape[-2:] == (size[1], size[0])
        image = dataset.images[index]
        # half the size: f / 2 and (c + 0.5) / 2 - 0.5, pixel centres at integers
        expected_K = K.copy()
        expected_K[:2, :2] /= 2
        expected_K[:2, 2] = (K[:2, 2] + 0.5) / 2 - 0.5
        np.testing.assert_allclose(image.K, expected_K)
        cls_indexes, rotations, translations = made["frames"][key]
        assert [inst.obj_id for inst in image.instances] == cls_indexes
        np.testing.assert_allclose(np.stack([inst.rotation for inst in image.instances]), np.stack(rotations), atol=1e-9)
        np.testing.assert_allclose(np.stack([inst.translation for inst in image.instances]), translations, atol=1e-9)
        label, depth = made["written"][key]
        # the pixel (u, v) of the half-size image is the source pixel (2u + 0.5, 2v + 0.5), rounded
        label_half, depth_half = label[1::2, 1::2], depth[1::2, 1::2]
        for mask, cls in zip(target["masks"].numpy(), target["labels"].tolist()):
            np.testing.assert_array_equal(mask.astype(bool), label_half == cls)
        np.testing.assert_allclose(frame[3].numpy(), depth_half, atol=1e-4)  # 0.1 mm depth units
        fractions = [inst.visib_fract for inst in image.instances]
        assert all(0.5 < f <= 1.0 for f in fractions), fractions  # the objects barely occlude each other


def test_a_bop_root_is_read_as_well(ycbv_root, tmp_path):
    root, _ = ycbv_root
    real = open_real_frames(root, max_frames=10)
    objects = real.objects()
    write_models(tmp_path, objects)
    write_real_split(real, tmp_path, (WIDTH, HEIGHT), objects)  # a BOP dataset: models/ and a test split
    bop = open_real_frames(tmp_path, max_frames=10)
    assert bop.layout == "bop" and bop.image_set == REAL_SPLIT
    assert [(s, i) for s, i, _ in bop.frames] == [(7, 1), (7, 3)] and sorted(bop.names) == [1, 3]
    np.testing.assert_allclose(bop.camera.matrix, K)
    (tmp_path / "models" / "models_info.json").rename(tmp_path / "models_info.json")
    with pytest.raises(FileNotFoundError, match=r"has no models/models_info.json \(expected the models' diameters"):
        open_real_frames(tmp_path, max_frames=10)
    (tmp_path / "models_info.json").rename(tmp_path / "models" / "models_info.json")
    again = tmp_path / "again"
    write_models(again, bop.objects())
    write_real_split(bop, again, (WIDTH, HEIGHT), bop.objects())
    first, second = BOPDataset(tmp_path, REAL_SPLIT), BOPDataset(again, REAL_SPLIT)
    for index in range(2):
        np.testing.assert_array_equal(first[index][0].numpy(), second[index][0].numpy())


# --- missing parts -------------------------------------------------------------------------------


def _broken(root: Path, tmp_path: Path, damage) -> Path:
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    damage(copy)
    return copy


@pytest.mark.parametrize(
    "damage, error, message",
    [
        (lambda r: shutil.rmtree(r / "data"), FileNotFoundError, r"has no data/ folder \(expected data/<video>"),
        (lambda r: (r / "classes.txt").unlink(), FileNotFoundError, r"has no classes.txt \(expected the class names"),
        (lambda r: shutil.rmtree(r / "models" / "103_cone"), FileNotFoundError,
         r"the real frames show 103_cone but .*103_cone lacks a mesh or points.xyz"),
        (lambda r: (r / "models" / "101_box" / "points.xyz").unlink(), FileNotFoundError, r"show 101_box but"),
        (lambda r: shutil.rmtree(r / "models"), FileNotFoundError, r"has no models/ folder \(expected models/<class name>"),
        (lambda r: (r / "image_sets" / "keyframe.txt").write_text("\n"), ValueError,
         r"keyframe.txt lists no frames \(expected lines such as"),
        (lambda r: (r / "data" / "0007" / "000003-label.png").unlink(), FileNotFoundError, r"has no 000003-label.png"),
        (lambda r: [shutil.rmtree(r / "data"), shutil.rmtree(r / "image_sets")], FileNotFoundError,
         r"is neither a YCB-Video root .* nor a BOP dataset"),
    ],
    ids=["no-data", "no-classes", "no-model-folder", "no-points", "no-models", "empty-set", "no-label", "neither"],
)  # fmt: skip
def test_a_root_missing_a_part_is_refused_before_anything_is_written(ycbv_root, tmp_path, damage, error, message):
    root, _ = ycbv_root
    broken = _broken(root, tmp_path, damage)
    out = tmp_path / "demo"
    with pytest.raises(error, match=message):
        run_demo(out, settings=DemoSettings.from_dict(TINY), real_frames=broken, real_set="keyframe", progress=False)
    assert not out.exists()


def test_missing_image_set_names_it(ycbv_root, tmp_path):
    root, _ = ycbv_root
    with pytest.raises(FileNotFoundError, match=r"image set 'val'"):
        open_real_frames(root, image_set="val", max_frames=5)
    with pytest.raises(ValueError, match=r"--real-set syn is YCB-Video's synthetic frames"):
        open_real_frames(root, image_set="syn", max_frames=5)
    (root / "image_sets" / "flat.txt").write_text("000001\n")
    try:
        with pytest.raises(ValueError, match=r"lists 000001: expected <video>/<frame> numbers such as 0048/000001"):
            open_real_frames(root, image_set="flat", max_frames=5)
    finally:
        (root / "image_sets" / "flat.txt").unlink()
    no_sets = _broken(root, tmp_path, lambda r: shutil.rmtree(r / "image_sets"))
    with pytest.raises(FileNotFoundError, match=r"holds no split \(expected image_sets/\*.txt\)"):
        open_real_frames(no_sets, max_frames=5)
    with pytest.raises(FileNotFoundError, match=r"real frames folder .*nowhere does not exist"):
        open_real_frames(root / "nowhere", max_frames=5)


def test_an_image_size_of_another_aspect_ratio_is_refused(ycbv_root, tmp_path):
    root, _ = ycbv_root
    settings = DemoSettings.from_dict({**TINY, "data": {**TINY["data"], "image_size": [64, 64]}})
    with pytest.raises(ValueError, match=r"64x64 does not have the real frames' aspect ratio \(96x72\).*e.g. 64x48"):
        run_demo(tmp_path / "demo", settings=settings, real_frames=root, progress=False)
    assert not (tmp_path / "demo").exists()


def test_real_frames_settings():
    args = Namespace(quick=False, settings=None, workers=None, real_frames="root")
    assert settings_from_args(args) == DemoSettings.real()
    quick = settings_from_args(Namespace(quick=True, settings=None, workers=None, real_frames="root"))
    assert quick == DemoSettings.real_quick()
    real = DemoSettings.real().data
    assert quick.data.num_train < real.num_train and quick.data.num_real < real.num_real
    assert real.image_size[0] * 3 == real.image_size[1] * 4  # YCB-Video's 4:3


# --- a tiny run ----------------------------------------------------------------------------------


def test_tiny_real_frames_demo_end_to_end(ycbv_root, tmp_path):
    root, _ = ycbv_root
    out = tmp_path / "demo"
    result = subprocess.run(
        [sys.executable, "-m", "uni6d_tv.cli", "demo", "--real-frames", str(root), "--out", str(out), "--seed", "1",
         "--no-progress", "--threads", "1", "--settings", json.dumps(TINY)],
        capture_output=True, text=True, env={**os.environ, "OMP_WAIT_POLICY": "PASSIVE"}, timeout=300,
    )  # fmt: skip
    assert result.returncode in (0, 1), result.stderr[-3000:]
    text = result.stdout
    assert "using --real-set keyframe" in text
    assert "Sim-to-real: the same model on 2 real frames" in text and "Every pose source on the real frames" in text

    summary = json.loads((out / "summary.json").read_text())
    real = summary["real"]
    assert {"model", "baseline", "pose_sources", "coco", "bop"} <= set(real)
    assert set(real["pose_sources"]) == set(summary["pose_sources"]) == {"rt", "abc", "rt+icp", "abc+icp", "auto"}
    assert set(real["model"]) == set(summary["model"]) and set(real["baseline"]) == set(summary["baseline"])
    assert 0.0 <= real["coco"]["bbox"]["AP50"] <= 1.0 and 0.0 <= real["bop"]["bop_ar"] <= 1.0
    # the BOP targets are the keyframes' instances: two boxes and a cone (None: all of them)
    assert real["frames"] == 2 and {row["obj_id"]: row["targets"] for row in real["bop"]["per_object"]} == {1: 2, 3: 1, None: 3}
    # the synthetic scenes are the realistic ones, of the frames' objects, with the frames' camera
    info = json.loads((out / "data" / "synth_info.json").read_text())
    assert info["objects"] == {"1": "101_box", "3": "103_cone"} and "realism" in info["scene_config"]
    assert info["scene_config"]["background"] == "surfaces" and info["depth_noise"]["edge_width"] > 0
    np.testing.assert_allclose(np.reshape(info["scene_config"]["intrinsics"], (3, 3))[0, 0], K[0, 0] * 64 / WIDTH)
    assert [Path(p).name for p in real["overlays"]] == ["real_0000.png"]
    assert all(Path(p).is_file() for p in real["overlays"])
    assert (out / "data" / REAL_SPLIT / "000007" / "scene_gt.json").is_file()
    from uni6d_tv.metrics import bop_results_filename

    real_results = Path(summary["paths"]["bop_results_real"])
    assert real_results.name == bop_results_filename("uni6d-demo", "data", REAL_SPLIT) and str(real_results) in text
    if real_results.exists():  # written when the model detected anything on the real frames
        rows = [line.split(",") for line in real_results.read_text().splitlines()[1:]]
        assert {(int(r[0]), int(r[1])) for r in rows} <= {(7, 1), (7, 3)} and {int(r[2]) for r in rows} <= {1, 3}


# --- the shared real frames ----------------------------------------------------------------------

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ycbv"


@pytest.mark.skipif(not (DATA / "real_video").is_dir(), reason=f"reference data {DATA / 'real_video'} is absent")
def test_real_ycbv_frames_written_at_the_demo_size_keep_depth_on_the_posed_models(tmp_path):
    root = tmp_path / "ycbv"
    (root / "data").mkdir(parents=True)
    (root / "image_sets").mkdir()
    for video in ("0000", "0001"):
        (root / "data" / video).symlink_to(DATA / "real_video" / video)
    (root / "models").symlink_to(DATA / "models")
    (root / "classes.txt").symlink_to(DATA / "classes.txt")
    (root / "image_sets" / "keyframe.txt").write_text("0000/000005\n0001/000010\n")
    real = open_real_frames(root, max_frames=10)
    assert real.names == {1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 5: "006_mustard_bottle",
                          8: "009_gelatin_box", 14: "025_mug", 21: "061_foam_brick"}  # fmt: skip
    assert (real.camera.width, real.camera.height) == (640, 480)
    objects = real.objects()
    assert all(obj.appearance.kind == "texture" for obj in objects)
    write_models(tmp_path / "demo", objects)
    size = (256, 192)
    write_real_split(real, tmp_path / "demo", size, objects)
    dataset = BOPDataset(tmp_path / "demo", REAL_SPLIT)
    renderer = RaycastRenderer({obj.obj_id: obj.mesh for obj in objects})
    for index, image in enumerate(dataset.images):
        frame, target = dataset[index]
        sensor = frame[3].numpy()
        for mask, inst in zip(target["masks"].numpy().astype(bool), image.instances):
            rendered = renderer.render([inst.obj_id], inst.rotation[None], inst.translation[None], image.K, *size).depth
            pixels = mask & (sensor > 0) & (rendered > 0)
            assert pixels.sum() > 50, (image.im_id, inst.obj_id)
            # the masked sensor depth lies on the posed model at the resized intrinsics
            residual = np.median(np.abs(sensor[pixels] - rendered[pixels]))
            assert residual < 5e-3, f"image {image.im_id} object {inst.obj_id}: median {residual * 1e3:.1f} mm"
