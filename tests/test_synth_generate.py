"""The synthetic generator: a tiny BOP folder's files and JSON, clean labels, determinism."""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from uni6d_tv.synth.bop_writer import DEPTH_SCALE
from uni6d_tv.synth.compose import ImageSynthesizer
from uni6d_tv.synth.generate import generate_dataset
from uni6d_tv.synth.objects import procedural_objects
from uni6d_tv.renderer import pixel_rays
from uni6d_tv.synth.scene import SceneConfig
from uni6d_tv.synth.sensor import DepthNoise

SIZE = (96, 72)


def _digest(root: Path):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    generate_dataset(
        out, num_images=5, size=SIZE, objects=procedural_objects(), seed=3, workers=1,
        images_per_scene=3, save_clean_depth=True, save_obj_coords=True, progress=False,
    )  # fmt: skip
    return out


def test_bop_layout_and_json(dataset):
    split = dataset / "train_synt"
    assert sorted(p.name for p in split.iterdir()) == ["000000", "000001"]
    info = json.loads((dataset / "models" / "models_info.json").read_text())
    assert sorted(info, key=int) == [str(i) for i in range(1, 7)]
    for obj_id, entry in info.items():
        assert (dataset / "models" / f"obj_{int(obj_id):06d}.ply").is_file()
        assert entry["diameter"] > max(entry["size_x"], entry["size_y"], entry["size_z"]) - 1e-6
    assert "symmetries_continuous" in info["4"] and len(info["1"]["symmetries_discrete"]) == 3
    camera = json.loads((dataset / "camera.json").read_text())
    assert (camera["width"], camera["height"], camera["depth_scale"]) == (*SIZE, DEPTH_SCALE)

    seen_images = 0
    for scene_dir in sorted(split.iterdir()):
        gt = json.loads((scene_dir / "scene_gt.json").read_text())
        cam = json.loads((scene_dir / "scene_camera.json").read_text())
        gt_info = json.loads((scene_dir / "scene_gt_info.json").read_text())
        assert gt.keys() == cam.keys() == gt_info.keys()
        for im_id, annotations in gt.items():
            seen_images += 1
            name = f"{int(im_id):06d}"
            assert len(annotations) == len(gt_info[im_id]) >= 1
            K = np.array(cam[im_id]["cam_K"]).reshape(3, 3)
            assert cam[im_id]["depth_scale"] == DEPTH_SCALE and K[2].tolist() == [0, 0, 1]
            rgb = cv2.imread(str(scene_dir / "rgb" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
            depth = cv2.imread(str(scene_dir / "depth" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
            assert rgb.shape == (SIZE[1], SIZE[0], 3) and depth.dtype == np.uint16
            for gt_index, (annotation, entry) in enumerate(zip(annotations, gt_info[im_id])):
                R = np.array(annotation["cam_R_m2c"]).reshape(3, 3)
                np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
                assert 100 < annotation["cam_t_m2c"][2] < 2000  # millimetres
                assert 1 <= annotation["obj_id"] <= 6
                full = cv2.imread(str(scene_dir / "mask" / f"{name}_{gt_index:06d}.png"), cv2.IMREAD_UNCHANGED)
                visib = cv2.imread(str(scene_dir / "mask_visib" / f"{name}_{gt_index:06d}.png"), cv2.IMREAD_UNCHANGED)
                assert set(np.unique(full)) <= {0, 255} and not (visib > full).any()
                assert entry["px_count_all"] == (full > 0).sum()
                assert entry["px_count_visib"] == (visib > 0).sum()
                assert entry["px_count_valid"] == ((full > 0) & (depth > 0)).sum()
                if entry["px_count_visib"]:
                    x, y, w, h = entry["bbox_visib"]
                    rows, cols = np.nonzero(visib)
                    assert (x, y, x + w - 1, y + h - 1) == (cols.min(), rows.min(), cols.max(), rows.max())
                    assert entry["visib_fract"] == pytest.approx(entry["px_count_visib"] / entry["px_count_all"])
    assert seen_images == 5


def test_clean_depth_and_obj_coords_agree_with_poses(dataset):
    """R * obj_coords + t is the back-projected clean depth at every object pixel."""
    scene_dir = dataset / "train_synt" / "000000"
    gt = json.loads((scene_dir / "scene_gt.json").read_text())
    cam = json.loads((scene_dir / "scene_camera.json").read_text())
    for im_id, annotations in gt.items():
        name = f"{int(im_id):06d}"
        stored = np.load(scene_dir / "obj_coords" / f"{name}.npz")
        clean = cv2.imread(str(scene_dir / "depth_clean" / f"{name}.png"), cv2.IMREAD_UNCHANGED) * DEPTH_SCALE / 1000.0
        K = np.array(cam[im_id]["cam_K"]).reshape(3, 3)
        v, u = np.nonzero(stored["gt_index"] >= 0)
        assert len(u) > 0
        index = stored["gt_index"][v, u]
        R = np.stack([np.reshape(a["cam_R_m2c"], (3, 3)) for a in annotations])[index]
        t = np.stack([np.array(a["cam_t_m2c"]) / 1000.0 for a in annotations])[index]
        camera_points = np.einsum("nij,nj->ni", R, stored["obj_coords"][v, u]) + t
        # the PNG holds 0.1 mm units, so 5e-5 m of rounding
        np.testing.assert_allclose(camera_points, pixel_rays(K, u, v) * clean[v, u, None], atol=1e-4)


def test_noise_is_applied_after_the_clean_labels():
    objects = procedural_objects()
    clean = ImageSynthesizer(objects, SIZE, seed=5, depth_noise=DepthNoise.none())(0)
    noisy = ImageSynthesizer(objects, SIZE, seed=5)(0)
    np.testing.assert_array_equal(clean.render.instance, noisy.render.instance)
    np.testing.assert_array_equal(clean.depth_clean, noisy.depth_clean)
    np.testing.assert_array_equal(clean.depth, clean.depth_clean)
    measured = (noisy.depth > 0) & (noisy.depth_clean > 0)
    assert (noisy.depth_clean > 0).sum() > measured.sum()  # dropouts
    error = np.abs(noisy.depth - noisy.depth_clean)[measured]
    assert 0 < np.median(error) < 0.01
    hit = clean.render.instance >= 0
    assert (clean.depth_clean[hit] == clean.render.depth[hit]).all()
    assert (clean.depth_clean[~hit] >= 0).all() and (clean.depth_clean[~hit] > 0).any()  # the plane


def test_same_seed_same_files_whatever_the_workers(tmp_path):
    objects = procedural_objects()[:4]
    kwargs = dict(num_images=6, size=(64, 48), objects=objects, seed=11, progress=False, images_per_scene=4)
    generate_dataset(tmp_path / "one", workers=1, **kwargs)
    generate_dataset(tmp_path / "two", workers=2, **kwargs)
    generate_dataset(tmp_path / "other", workers=1, **{**kwargs, "seed": 12})
    one, two = _digest(tmp_path / "one"), _digest(tmp_path / "two")
    assert len(one) > 40 and one == two
    assert one != _digest(tmp_path / "other")


def test_existing_output_is_kept(tmp_path):
    kwargs = dict(num_images=1, size=(32, 24), objects=procedural_objects(), workers=1, progress=False)
    generate_dataset(tmp_path, **kwargs)
    with pytest.raises(FileExistsError, match="already holds data"):
        generate_dataset(tmp_path, **kwargs)
    assert (tmp_path / "train_synt" / "000000" / "rgb" / "000000.png").is_file()
    generate_dataset(tmp_path, overwrite=True, **kwargs)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(size=(4, 4)), "at least 8x8"),
        (dict(size="640x480"), "size"),
        (dict(num_images=0), "num_images"),
        (dict(workers=0), "workers"),
        (dict(split="../x"), "split"),
    ],
)
def test_bad_arguments(tmp_path, kwargs, match):
    base = dict(num_images=1, size=(32, 24), objects=procedural_objects(), workers=1, progress=False)
    with pytest.raises(ValueError, match=match):
        generate_dataset(tmp_path, **{**base, **kwargs})


def test_scene_config_is_checked():
    with pytest.raises(ValueError, match="objects_per_image"):
        SceneConfig(objects_per_image=(4, 2))
    with pytest.raises(ValueError, match="camera_elevation"):
        SceneConfig(camera_elevation=(10.0, 90.0))
