"""BOPDataset: a hand-written BOP folder, a ``uni6d_tv.synth`` folder round trip, units, bad input."""

import json
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from torchvision import tv_tensors

from uni6d_tv import ObjectCoordinates, RGBDFrame
from uni6d_tv.datasets import BOPDataset, read_bop_test_targets
from uni6d_tv.synth.generate import generate_dataset
from uni6d_tv.synth.objects import procedural_objects
from uni6d_tv.renderer import RaycastRenderer

WIDTH, HEIGHT = 96, 72
K = np.array([[100.0, 0.0, 47.5], [0.0, 100.0, 35.5], [0.0, 0.0, 1.0]])


def _rotation(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _meshes():
    """Object frame, metres: a box and a cylinder (symmetric about z)."""
    return {
        2: trimesh.creation.box(extents=(0.08, 0.05, 0.06)),
        5: trimesh.creation.cylinder(radius=0.03, height=0.07, sections=24),
    }


# two images: the cylinder partly behind the box in the first; only the box in the second
SCENE = {
    0: ([2, 5], [_rotation([1, 2, 0.5], 0.7), _rotation([1, 0, 0], 1.2)], [[-0.02, 0.0, 0.5], [0.03, 0.01, 0.6]]),
    1: ([2], [_rotation([0, 1, 0], -0.5)], [[0.0, 0.01, 0.45]]),
}


def _write_png(path, image):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def write_bop_folder(root, depth_scale=0.1, split="train"):
    """A BOP folder (mm, as the format wants) rendered with RaycastRenderer; returns the renders."""
    root = Path(root)
    meshes = _meshes()
    (root / "models").mkdir(parents=True)
    info = {}
    for obj_id, mesh in meshes.items():
        mm = mesh.copy()
        mm.apply_scale(1000.0)
        mm.export(root / "models" / f"obj_{obj_id:06d}.ply")
        lo, size = mm.bounds[0], mm.extents
        info[str(obj_id)] = {
            "diameter": float(np.linalg.norm(mm.extents)) if obj_id == 2 else float(np.hypot(60.0, 70.0)),
            "min_x": lo[0], "min_y": lo[1], "min_z": lo[2], "size_x": size[0], "size_y": size[1], "size_z": size[2],
        }  # fmt: skip
    info["5"]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    (root / "models" / "models_info.json").write_text(json.dumps(info))

    scene_dir = root / split / "000003"
    renderer = RaycastRenderer(meshes)
    scene_gt, scene_camera, scene_info, renders = {}, {}, {}, {}
    for im_id, (obj_ids, rotations, translations) in SCENE.items():
        out = renderer.render(obj_ids, np.stack(rotations), np.array(translations), K, WIDTH, HEIGHT)
        renders[im_id] = out
        rgb = np.full((HEIGHT, WIDTH, 3), 40, np.uint8)
        rgb[out.instance >= 0] = (200, 120, 60)
        _write_png(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)
        _write_png(scene_dir / "depth" / f"{im_id:06d}.png", np.round(out.depth * 1000.0 / depth_scale).astype(np.uint16))
        for gt, _ in enumerate(obj_ids):
            _write_png(scene_dir / "mask_visib" / f"{im_id:06d}_{gt:06d}.png", (out.instance == gt).astype(np.uint8) * 255)
            _write_png(scene_dir / "mask" / f"{im_id:06d}_{gt:06d}.png", out.silhouettes[gt].astype(np.uint8) * 255)
        scene_gt[str(im_id)] = [
            {"cam_R_m2c": np.asarray(R).reshape(-1).tolist(), "cam_t_m2c": (np.asarray(t) * 1000.0).tolist(), "obj_id": o}
            for o, R, t in zip(obj_ids, rotations, translations)
        ]
        scene_camera[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": depth_scale}
        scene_info[str(im_id)] = [
            {"visib_fract": float((out.instance == gt).sum() / max(out.silhouettes[gt].sum(), 1)), "px_count_visib": int((out.instance == gt).sum())}
            for gt in range(len(obj_ids))
        ]
    for name, data in (("scene_gt", scene_gt), ("scene_camera", scene_camera), ("scene_gt_info", scene_info)):
        (scene_dir / f"{name}.json").write_text(json.dumps(data))
    return renders


@pytest.fixture(scope="module")
def bop_folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("bop")
    renders = write_bop_folder(root)
    return root, renders


def test_sample_contract(bop_folder):
    root, renders = bop_folder
    ds = BOPDataset(root, "train")
    assert len(ds) == 2 and ds.image_keys == [(3, 0), (3, 1)]
    assert ds.get_height_and_width(0) == (HEIGHT, WIDTH)
    frame, target = ds[0]
    assert isinstance(frame, RGBDFrame) and frame.shape == (8, HEIGHT, WIDTH)
    assert isinstance(target["boxes"], tv_tensors.BoundingBoxes) and target["boxes"].canvas_size == (HEIGHT, WIDTH)
    assert target["boxes"].dtype == torch.float32 and target["boxes"].format == tv_tensors.BoundingBoxFormat.XYXY
    assert isinstance(target["masks"], tv_tensors.Mask) and target["masks"].dtype == torch.uint8
    assert isinstance(target["obj_coords"], ObjectCoordinates) and target["obj_coords"].shape == (3, HEIGHT, WIDTH)
    assert target["labels"].tolist() == [2, 5] and target["labels"].dtype == torch.int64
    assert target["rotations"].shape == (2, 3, 3) and target["translations"].dtype == torch.float32
    assert target["iscrowd"].tolist() == [0, 0] and target["image_id"] == 0
    assert torch.equal(target["area"], target["masks"].flatten(1).sum(1).float())
    # metres at load: depth scale 0.1 mm per unit, translation from mm
    np.testing.assert_allclose(target["translations"].numpy(), np.array(SCENE[0][2]), atol=1e-6)
    np.testing.assert_allclose(frame[3].numpy(), renders[0].depth, atol=0.6e-4)


def test_masks_boxes_and_object_coordinates_match_the_render(bop_folder):
    root, renders = bop_folder
    ds = BOPDataset(root, "train")
    for index, out in renders.items():
        frame, target = ds[index]
        for j, mask in enumerate(target["masks"].numpy().astype(bool)):
            np.testing.assert_array_equal(mask, out.instance == j)
            rows, cols = np.nonzero(mask)
            assert target["boxes"][j].tolist() == [cols.min(), rows.min(), cols.max() + 1, rows.max() + 1]
        coords = target["obj_coords"].numpy().transpose(1, 2, 0)
        valid = out.instance >= 0
        np.testing.assert_allclose(coords[valid], out.obj_coords[valid], atol=1e-6)
        assert not coords[~valid].any()


def test_label_map_selection_and_full_masks(bop_folder):
    root, renders = bop_folder
    ds = BOPDataset(root, "train", label_map={5: 1}, mask_type="mask")
    classes = ds.classes
    assert classes.num_classes == 2 and classes.names == {1: "obj_000005"} and classes.symmetric == (1,)
    assert classes.obj_ids == {1: 5} and classes.label_map == {5: 1} and classes.diameters == {1: ds.models[5].diameter}
    assert classes.object_points().shape == (2, 1024, 3)
    _, target = ds[0]
    assert target["labels"].tolist() == [1]
    np.testing.assert_array_equal(target["masks"][0].numpy().astype(bool), renders[0].silhouettes[1])
    # the box occludes part of the cylinder: its coordinates stay only where the cylinder is seen
    coords = target["obj_coords"].numpy().transpose(1, 2, 0)
    assert not coords[renders[0].instance == 0].any()
    _, second = ds[1]
    assert len(second["labels"]) == 0 and second["boxes"].shape == (0, 4) and second["masks"].shape == (0, HEIGHT, WIDTH)


def test_visibility_filters_and_test_targets(bop_folder, tmp_path):
    root, renders = bop_folder
    fract = (renders[0].instance == 1).sum() / renders[0].silhouettes[1].sum()
    ds = BOPDataset(root, "train", min_visib_fract=float(fract) + 1e-3)
    assert ds[0][1]["labels"].tolist() == [2]
    ds = BOPDataset(root, "train", min_visible_pixels=int((renders[0].instance == 1).sum()) + 1)
    assert ds[0][1]["labels"].tolist() == [2]
    targets = tmp_path / "test_targets_bop19.json"
    targets.write_text(json.dumps([{"scene_id": 3, "im_id": 1, "obj_id": 2, "inst_count": 1}]))
    assert read_bop_test_targets(targets) == [(3, 1)]
    ds = BOPDataset(root, "train", targets_file=targets)
    assert ds.image_keys == [(3, 1)]


def test_transforms_are_applied(bop_folder):
    root, _ = bop_folder
    seen = []

    def transforms(frame, target):
        seen.append(frame.shape)
        return frame[:, :10], {**target, "flag": True}

    frame, target = BOPDataset(root, "train", transforms=transforms)[1]
    assert seen == [(8, HEIGHT, WIDTH)] and frame.shape[1] == 10 and target["flag"]


def rewrite_depth_scale(src, dst, depth_scale):
    """Copy a BOP folder, re-storing every depth image with another ``depth_scale`` (mm per unit)."""
    shutil.copytree(src, dst)
    for camera_path in Path(dst).glob("*/*/scene_camera.json"):
        cameras = json.loads(camera_path.read_text())
        for im_id, camera in cameras.items():
            depth_path = camera_path.parent / "depth" / f"{int(im_id):06d}.png"
            mm = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED).astype(np.float64) * camera["depth_scale"]
            assert cv2.imwrite(str(depth_path), np.round(mm / depth_scale).astype(np.uint16))
            camera["depth_scale"] = depth_scale
        camera_path.write_text(json.dumps(cameras))


def assert_same_metric_samples(a, b, depth_atol):
    assert len(a) == len(b)
    for i in range(len(a)):
        (frame_a, target_a), (frame_b, target_b) = a[i], b[i]
        np.testing.assert_allclose(frame_a[3].numpy(), frame_b[3].numpy(), atol=depth_atol)
        np.testing.assert_allclose(frame_a[6:].numpy(), frame_b[6:].numpy(), atol=depth_atol)
        for key in ("boxes", "labels", "masks", "rotations", "translations", "obj_coords"):
            torch.testing.assert_close(target_a[key].as_subclass(torch.Tensor), target_b[key].as_subclass(torch.Tensor))


def test_depth_scales_load_to_the_same_metres(bop_folder, tmp_path):
    root, renders = bop_folder
    rewrite_depth_scale(root, tmp_path / "mm", 1.0)
    whole_mm = BOPDataset(tmp_path / "mm", "train")
    tenth_mm = BOPDataset(root, "train")
    assert_same_metric_samples(whole_mm, tenth_mm, depth_atol=0.5e-3 + 1e-6)
    depth = whole_mm[0][0][3].numpy()
    # stored twice: rounded to 0.1 mm, then to 1 mm
    assert np.abs(depth - renders[0].depth).max() <= 0.55e-3 + 1e-6 and depth.max() > 0.4


# --- bad input ----------------------------------------------------------------------------


@pytest.fixture
def broken(bop_folder, tmp_path):
    root = tmp_path / "broken"
    shutil.copytree(bop_folder[0], root)
    return root


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_missing_files_are_named(broken):
    scene = broken / "train" / "000003"
    (scene / "depth" / "000001.png").unlink()
    ds = BOPDataset(broken, "train")
    with pytest.raises(FileNotFoundError, match=r"depth.*000001\.png"):
        ds[1]
    (scene / "mask_visib" / "000000_000001.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"mask_visib.*000000_000001\.png"):
        ds[0]
    (scene / "scene_camera.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"scene_camera\.json"):
        BOPDataset(broken, "train")
    with pytest.raises(FileNotFoundError, match=r"models_eval.*models_info\.json"):
        BOPDataset(broken, "train", models_dir="models_eval")
    with pytest.raises(FileNotFoundError, match="test_primesense"):
        BOPDataset(broken, "test_primesense")


def test_malformed_json_is_named(broken):
    gt_path = broken / "train" / "000003" / "scene_gt.json"
    original = gt_path.read_text()
    _edit_json(gt_path, lambda d: d["1"][0].update(cam_t_m2c=[1.0, 2.0]))
    with pytest.raises(ValueError, match=r"scene_gt\.json image 1 instance 0.*cam_t_m2c.*3 finite numbers"):
        BOPDataset(broken, "train")
    gt_path.write_text(original[:-5])
    with pytest.raises(ValueError, match=r"malformed BOP scene_gt\.json .*scene_gt\.json: Expecting"):
        BOPDataset(broken, "train")
    gt_path.write_text(original)
    camera_path = broken / "train" / "000003" / "scene_camera.json"
    _edit_json(camera_path, lambda d: d["0"].update(cam_K="fx"))
    with pytest.raises(ValueError, match=r"scene_camera\.json image 0.*cam_K"):
        BOPDataset(broken, "train", scene_ids=[3])
    targets = broken / "test_targets_bop19.json"
    targets.write_text(json.dumps([{"scene": 3, "im_id": 0}]))
    with pytest.raises(ValueError, match=r"entry 0 of BOP test targets file .*test_targets_bop19\.json"):
        BOPDataset(broken, "train", targets_file="test_targets_bop19.json")


@pytest.mark.parametrize("factor", [1000.0, 0.001])
def test_depth_off_by_1000_is_caught_by_the_units_check(broken, factor):
    camera_path = broken / "train" / "000003" / "scene_camera.json"
    _edit_json(camera_path, lambda d: d["0"].update(depth_scale=d["0"]["depth_scale"] * factor))
    ds = BOPDataset(broken, "train")
    with pytest.raises(ValueError, match=r"depth in .*depth/000000\.png disagrees with the ground-truth poses.*depth_scale"):
        ds[0]
    ds[1]  # the other image keeps its scale


def test_units_check_can_be_turned_off(broken):
    camera_path = broken / "train" / "000003" / "scene_camera.json"
    # x0.1, not x0.001: encode_rgbd itself refuses a median depth below 1 cm
    _edit_json(camera_path, lambda d: d["0"].update(depth_scale=d["0"]["depth_scale"] * 0.1))
    with pytest.raises(ValueError, match="disagrees with the ground-truth poses"):
        BOPDataset(broken, "train")[0]
    frame, _ = BOPDataset(broken, "train", check_units=False)[0]
    assert 0 < frame[3].max() < 0.2  # unchecked, the wrong scale goes through


def test_object_missing_from_models_info_is_named(broken):
    _edit_json(broken / "models" / "models_info.json", lambda d: d.pop("5"))
    with pytest.raises(ValueError, match=r"scene_gt\.json image 0 instance 1 has obj_id 5, which is missing from .*models_info\.json"):
        BOPDataset(broken, "train")
    with pytest.raises(ValueError, match=r"object ids \[5\] are missing from .*models_info\.json"):
        from uni6d_tv.datasets import load_bop_models

        load_bop_models(broken / "models", obj_ids=[2, 5])


# --- a folder written by uni6d_tv.synth -----------------------------------------------------

SPLIT = "train_synt"
SYNTH_WIDTH, SYNTH_HEIGHT = 128, 96


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    generate_dataset(
        root, num_images=4, size=(SYNTH_WIDTH, SYNTH_HEIGHT), objects=procedural_objects(), seed=5, workers=1,
        images_per_scene=3, save_clean_depth=True, save_obj_coords=True, progress=False,
    )  # fmt: skip
    return root


def _rendered(root, scene_id, im_id):
    scene = root / SPLIT / f"{scene_id:06d}"
    saved = np.load(scene / "obj_coords" / f"{im_id:06d}.npz")
    clean = cv2.imread(str(scene / "depth_clean" / f"{im_id:06d}.png"), cv2.IMREAD_UNCHANGED)
    camera = json.loads((scene / "scene_camera.json").read_text())[str(im_id)]
    gt = json.loads((scene / "scene_gt.json").read_text())[str(im_id)]
    info = json.loads((scene / "scene_gt_info.json").read_text())[str(im_id)]
    return saved["obj_coords"], saved["gt_index"], clean * camera["depth_scale"] / 1000.0, gt, info


def test_generated_folder_round_trips(generated):
    ds = BOPDataset(generated, SPLIT)
    assert ds.image_keys == [(0, 0), (0, 1), (0, 2), (1, 0)]
    assert ds.classes.symmetric == (1, 2, 3, 4, 5, 6)  # procedural shapes all carry symmetries
    checked_pixels = 0
    for index, (scene_id, im_id) in enumerate(ds.image_keys):
        frame, target = ds[index]
        coords_rendered, gt_index, depth_clean, gt, info = _rendered(generated, scene_id, im_id)
        visible = [g for g in range(len(gt)) if (gt_index == g).any()]
        assert target["labels"].tolist() == [gt[g]["obj_id"] for g in visible]
        for n, g in enumerate(visible):
            np.testing.assert_array_equal(target["masks"][n].numpy().astype(bool), gt_index == g)
            x, y, w, h = info[g]["bbox_visib"]
            assert target["boxes"][n].tolist() == [x, y, x + w, y + h]
            np.testing.assert_allclose(target["rotations"][n].numpy().ravel(), gt[g]["cam_R_m2c"], atol=1e-6)
            np.testing.assert_allclose(target["translations"][n].numpy(), np.array(gt[g]["cam_t_m2c"]) / 1000, atol=1e-7)
        coords = target["obj_coords"].numpy().transpose(1, 2, 0)
        on_object = gt_index >= 0
        np.testing.assert_allclose(coords[on_object], coords_rendered[on_object], atol=2e-6)
        assert not coords[~on_object].any()
        # R abc + t is the clean depth at every object pixel (the PNG stores 0.01 mm steps)
        labels_map = np.full(gt_index.shape, -1)
        for n, g in enumerate(visible):
            labels_map[gt_index == g] = n
        R, t = target["rotations"].numpy(), target["translations"].numpy()
        pixels = np.nonzero(on_object)
        n = labels_map[pixels]
        z = np.einsum("pj,pj->p", R[n, 2], coords[pixels]) + t[n, 2]
        assert np.abs(z - depth_clean[pixels]).max() < 1e-4
        checked_pixels += len(z)
    assert checked_pixels > 500


def test_generated_and_rewritten_in_other_units_load_the_same(generated, tmp_path):
    rewrite_depth_scale(generated, tmp_path / "whole_mm", 1.0)
    assert_same_metric_samples(BOPDataset(generated, SPLIT), BOPDataset(tmp_path / "whole_mm", SPLIT), depth_atol=0.5e-3 + 1e-6)
    assert json.loads((tmp_path / "whole_mm" / SPLIT / "000000" / "scene_camera.json").read_text())["0"]["depth_scale"] == 1.0


def test_generated_folder_with_scaled_depth_is_refused(generated, tmp_path):
    root = tmp_path / "bad"
    shutil.copytree(generated, root)
    camera_path = root / SPLIT / "000001" / "scene_camera.json"
    cameras = json.loads(camera_path.read_text())
    cameras["0"]["depth_scale"] *= 1000
    camera_path.write_text(json.dumps(cameras))
    ds = BOPDataset(root, SPLIT)
    ds[0]
    with pytest.raises(ValueError, match=r"000001/depth/000000\.png disagrees"):
        ds[3]


def test_generated_dataset_batches_with_a_dataloader(generated):
    ds = BOPDataset(generated, SPLIT)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=1, collate_fn=lambda batch: tuple(zip(*batch)))
    frames, targets = next(iter(loader))
    assert len(frames) == 2 and frames[0].shape == (8, SYNTH_HEIGHT, SYNTH_WIDTH)
    assert [t["image_id"] for t in targets] == [0, 1]
    assert all(ds.get_height_and_width(i) == (SYNTH_HEIGHT, SYNTH_WIDTH) for i in range(len(ds)))
    # a dataset that has rendered once still pickles (spawned workers), and renders again there
    clone = pickle.loads(pickle.dumps(ds))
    torch.testing.assert_close(clone[1][1]["obj_coords"].as_subclass(torch.Tensor), ds[1][1]["obj_coords"].as_subclass(torch.Tensor))
