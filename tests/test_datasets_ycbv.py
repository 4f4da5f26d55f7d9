"""YCBVideoDataset on the two real YCB-Video frames and on a small dataset laid out as YCB-Video."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import torch
import trimesh
from torchvision import tv_tensors

from uni6d_tv import ObjectCoordinates, RGBDFrame, frame_points
from uni6d_tv.datasets import DepthHoleFilling, YCBVideoDataset, load_ycbv_models
from uni6d_tv.renderer import RaycastRenderer

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not (DATA / "ycbv").is_dir(), reason=f"reference data {DATA / 'ycbv'} is absent")


# --- the real frames ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_frames():
    models = load_ycbv_models(DATA / "ycbv" / "models", meshes=False, num_points=64)
    return YCBVideoDataset(DATA / "ycbv" / "real_frames", image_set=None, models=models)


@needs_data
def test_real_frames_depth_agrees_with_pose_and_object_coordinates(real_frames):
    assert len(real_frames) == 2
    expected = {0: [8, 14, 21], 1: [1, 3, 9, 11]}
    for index in range(2):
        frame, target = real_frames[index]
        assert isinstance(frame, RGBDFrame) and frame.shape == (8, 480, 640)
        assert real_frames.get_height_and_width(index) == (480, 640)
        assert target["labels"].tolist() == expected[index]
        sensor = frame_points(frame).numpy()  # [3, H, W] back-projected sensor depth
        coords = target["obj_coords"].numpy()
        for mask, R, t in zip(target["masks"].numpy().astype(bool), target["rotations"].numpy(), target["translations"].numpy()):
            pixels = mask & (sensor[2] > 0)
            assert pixels.sum() > 1000
            posed = R @ coords[:, pixels] + t[:, None]
            error = np.linalg.norm(posed - sensor[:, pixels], axis=0)
            assert np.median(error) < 3e-3, f"median |R abc + t - sensor| = {np.median(error) * 1e3:.2f} mm"


@needs_data
def test_real_frames_masks_match_the_label_image(real_frames):
    for index, stem in enumerate(("000001", "000002")):
        label = cv2.imread(str(DATA / "ycbv" / "real_frames" / f"{stem}-label.png"), cv2.IMREAD_UNCHANGED)
        _, target = real_frames[index]
        for mask, cls in zip(target["masks"].numpy(), target["labels"].tolist()):
            np.testing.assert_array_equal(mask.astype(bool), label == cls)
        union = target["masks"].numpy().any(axis=0)
        np.testing.assert_array_equal(union, label > 0)
        assert not target["obj_coords"].numpy()[:, ~union].any()


@needs_data
def test_real_frames_depth_fill_keeps_measured_depth(real_frames):
    filled = YCBVideoDataset(
        DATA / "ycbv" / "real_frames", image_set=None, models=real_frames.models, depth_fill=DepthHoleFilling("inpaint")
    )
    raw_depth, filled_depth = real_frames[0][0][3], filled[0][0][3]
    measured = raw_depth > 0
    assert (~measured).sum() > 1000 and (filled_depth > 0).all()
    assert torch.equal(raw_depth[measured], filled_depth[measured])


# --- a YCB-Video layout written here ------------------------------------------------------

WIDTH, HEIGHT = 80, 60
K = np.array([[90.0, 0.0, 39.5], [0.0, 90.0, 29.5], [0.0, 0.0, 1.0]])
CLASSES = ("101_box", "102_cylinder", "103_sphere")
FACTOR_DEPTH = 10000


def _meshes():
    return {
        1: trimesh.creation.box(extents=(0.07, 0.05, 0.04)),
        2: trimesh.creation.cylinder(radius=0.025, height=0.08, sections=20),
        3: trimesh.creation.icosphere(subdivisions=2, radius=0.03),
    }


def _rotation(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _write_frame(prefix, renderer, cls_indexes, rotations, translations, vertmap=True, factor_depth=FACTOR_DEPTH):
    prefix.parent.mkdir(parents=True, exist_ok=True)
    out = renderer.render(cls_indexes, rotations, translations, K, WIDTH, HEIGHT)
    label = np.zeros((HEIGHT, WIDTH), np.uint8)
    for j, cls in enumerate(cls_indexes):
        label[out.instance == j] = cls
    rgb = np.where(label[..., None] > 0, 180, 30).astype(np.uint8).repeat(3, axis=2)
    assert cv2.imwrite(str(prefix) + "-color.png", rgb)
    assert cv2.imwrite(str(prefix) + "-depth.png", np.round(out.depth * FACTOR_DEPTH).astype(np.uint16))
    assert cv2.imwrite(str(prefix) + "-label.png", label)
    meta = {
        "cls_indexes": np.array(cls_indexes, dtype=np.uint8)[:, None],
        "poses": np.concatenate((np.stack(rotations), np.array(translations)[:, :, None]), axis=2).transpose(1, 2, 0),
        "intrinsic_matrix": K,
        "factor_depth": np.array([[factor_depth]], dtype=np.uint16),
    }
    if vertmap:
        # garbage off the label: the loader must keep the vertmap only on the objects' pixels
        meta["vertmap"] = np.where(out.instance[..., None] >= 0, out.obj_coords, 7.0).astype(np.float32)
    scipy.io.savemat(str(prefix) + "-meta.mat", meta)
    return out


@pytest.fixture(scope="module")
def ycbv_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("YCB_Video_Dataset")
    meshes = _meshes()
    for cls, name in enumerate(CLASSES, start=1):
        folder = root / "models" / name
        folder.mkdir(parents=True)
        np.savetxt(folder / "points.xyz", meshes[cls].sample(300, seed=cls), fmt="%.6f")
        meshes[cls].export(folder / "textured.ply")
    (root / "image_sets").mkdir()
    (root / "image_sets" / "classes.txt").write_text("\n".join(CLASSES) + "\n")
    renderer = RaycastRenderer(meshes)
    renders = {
        "0000/000001": _write_frame(
            root / "data" / "0000" / "000001", renderer, [1, 3],
            [_rotation([1, 1, 0], 0.6), _rotation([0, 0, 1], 0.3)], [[-0.02, 0.0, 0.5], [0.025, 0.01, 0.55]],
        ),
        "0000/000002": _write_frame(
            root / "data" / "0000" / "000002", renderer, [2], [_rotation([1, 0, 0], 1.3)], [[0.0, 0.0, 0.4]],
        ),
        "syn/000000": _write_frame(
            root / "data_syn" / "000000", renderer, [2, 1],
            [_rotation([0, 1, 1], -0.7), _rotation([1, 0, 0], 0.2)], [[0.01, 0.0, 0.45], [-0.01, 0.01, 0.6]],
            vertmap=False,
        ),
    }  # fmt: skip
    (root / "image_sets" / "train.txt").write_text("0000/000001\n0000/000002\n")
    (root / "image_sets" / "keyframe.txt").write_text("0000/000002\n")
    return root, renders


def test_image_sets_classes_and_models(ycbv_root):
    root, _ = ycbv_root
    train = YCBVideoDataset(root, "train")
    assert len(train) == 2 and train.class_names == CLASSES and len(YCBVideoDataset(root, "keyframe")) == 1
    assert len(YCBVideoDataset(root, "syn")) == 1
    assert sorted(train.models) == [1, 2, 3] and train.models.symmetric_ids == ()
    assert YCBVideoDataset(root, "train", symmetric_ids=(3,)).models.symmetric_ids == (3,)
    assert train.label_map == {1: 1, 2: 2, 3: 3}


def test_vertmap_targets(ycbv_root):
    root, renders = ycbv_root
    ds = YCBVideoDataset(root, "train")
    frame, target = ds[0]
    out = renders["0000/000001"]
    assert target["labels"].tolist() == [1, 3] and target["image_id"] == 0
    assert isinstance(target["boxes"], tv_tensors.BoundingBoxes) and isinstance(target["obj_coords"], ObjectCoordinates)
    for j, mask in enumerate(target["masks"].numpy().astype(bool)):
        np.testing.assert_array_equal(mask, out.instance == j)
    coords = target["obj_coords"].numpy().transpose(1, 2, 0)
    valid = out.instance >= 0
    np.testing.assert_array_equal(coords[valid], out.obj_coords[valid])
    assert not coords[~valid].any()
    np.testing.assert_allclose(frame[3].numpy(), out.depth, atol=0.5 / FACTOR_DEPTH + 1e-6)
    np.testing.assert_allclose(target["translations"].numpy(), [[-0.02, 0.0, 0.5], [0.025, 0.01, 0.55]], atol=1e-7)


def test_synthetic_frames_without_vertmap_are_rendered(ycbv_root):
    root, renders = ycbv_root
    frame, target = YCBVideoDataset(root, "syn")[0]
    out = renders["syn/000000"]
    valid = out.instance >= 0
    coords = target["obj_coords"].numpy().transpose(1, 2, 0)
    np.testing.assert_allclose(coords[valid], out.obj_coords[valid], atol=1e-6)
    # R abc + t lands on the (clean) depth at every object pixel, up to the PNG's 0.1 mm steps
    for j, (R, t) in enumerate(zip(target["rotations"].numpy(), target["translations"].numpy())):
        pixels = out.instance == j
        z = (coords[pixels] @ R.T + t)[:, 2]
        np.testing.assert_allclose(z, frame[3].numpy()[pixels], atol=0.5 / FACTOR_DEPTH + 1e-6)


def test_frames_without_vertmap_or_meshes_are_refused(ycbv_root):
    root, _ = ycbv_root
    models = load_ycbv_models(root / "models", classes=CLASSES, meshes=False)
    with pytest.raises(ValueError, match=r"000000-meta\.mat has no vertmap.*meshes"):
        YCBVideoDataset(root, "syn", models=models)[0]


def test_bad_ycbv_input_names_the_file(ycbv_root, tmp_path):
    root, _ = ycbv_root
    with pytest.raises(FileNotFoundError, match=r"image set 'val'.*val\.txt"):
        YCBVideoDataset(root, "val")
    with pytest.raises(FileNotFoundError, match=r"no YCB-Video frames .* in " + str(tmp_path)):
        YCBVideoDataset(tmp_path, None, models=None)
    renderer = RaycastRenderer(_meshes())
    prefix = tmp_path / "000001"
    _write_frame(prefix, renderer, [2], [np.eye(3)], [[0.0, 0.0, 0.4]], factor_depth=10)
    ds = YCBVideoDataset(tmp_path, None, models=root / "models", class_names=CLASSES)
    with pytest.raises(ValueError, match=r"depth in .*000001-depth\.png disagrees.*factor_depth"):
        ds[0]
    meta = scipy.io.loadmat(str(prefix) + "-meta.mat")
    meta["factor_depth"] = np.array([[FACTOR_DEPTH]])
    scipy.io.savemat(str(prefix) + "-meta.mat", {k: v for k, v in meta.items() if not k.startswith("__")})
    ds[0]
    meta["cls_indexes"] = np.array([[9]])
    scipy.io.savemat(str(prefix) + "-meta.mat", {k: v for k, v in meta.items() if not k.startswith("__")})
    with pytest.raises(ValueError, match=r"000001-meta\.mat has class ids \[9\] outside 1\.\.3"):
        ds[0]
    scipy.io.savemat(str(prefix) + "-meta.mat", {k: v for k, v in meta.items() if k not in ("poses",) and not k.startswith("__")})
    with pytest.raises(ValueError, match=r"malformed YCB-Video meta file .*000001-meta\.mat: missing \['poses'\]"):
        ds[0]
    meta["cls_indexes"] = np.array([[2]])
    scipy.io.savemat(str(prefix) + "-meta.mat", {k: v for k, v in meta.items() if not k.startswith("__")})
    Path(str(prefix) + "-label.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"000001-label\.png"):
        ds[0]
