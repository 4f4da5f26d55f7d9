"""Scenes like real ones: target cameras from BOP and YCB-Video files, lights, camera effects,
distractors, stable resting poses, and what ``uni6d synth`` turns on by default."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import trimesh

from uni6d_tv.cli import main
from uni6d_tv.synth.camera import TargetCamera, read_camera
from uni6d_tv.synth.compose import ImageSynthesizer
from uni6d_tv.synth.objects import procedural_objects
from uni6d_tv.synth.realism import Lighting, Realism, camera_effects, shade
from uni6d_tv.synth.scene import SceneConfig
from uni6d_tv.synth.sensor import DepthNoise

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"
K_TEST = np.array([[520.5, 0.0, 31.2], [0.0, 518.0, 24.7], [0.0, 0.0, 1.0]])


def _ycbv_frame(folder: Path, K=K_TEST, size=(64, 48)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    meta = folder / "000007-meta.mat"
    scipy.io.savemat(meta, {"cls_indexes": np.array([[1]]), "poses": np.zeros((3, 4, 1)), "intrinsic_matrix": K,
                            "factor_depth": np.array([[10000.0]])})  # fmt: skip
    cv2.imwrite(str(folder / "000007-color.png"), np.zeros((size[1], size[0], 3), np.uint8))
    return meta


def _bop_scene(root: Path, K=K_TEST, size=(64, 48), image=True) -> Path:
    scene = root / "test" / "000002"
    (scene / "rgb").mkdir(parents=True, exist_ok=True)
    doubled = K * np.array([[2.0], [2.0], [1.0]])
    cameras = {"3": {"cam_K": K.ravel().tolist(), "depth_scale": 0.1}, "5": {"cam_K": doubled.ravel().tolist()}}
    (scene / "scene_camera.json").write_text(json.dumps(cameras))
    if image:
        cv2.imwrite(str(scene / "rgb" / "000003.png"), np.zeros((size[1], size[0], 3), np.uint8))
    return scene / "scene_camera.json"


def test_camera_from_a_ycbv_meta_file(tmp_path):
    camera = read_camera(_ycbv_frame(tmp_path / "0048"))
    np.testing.assert_allclose(camera.matrix, K_TEST)
    assert (camera.width, camera.height) == (64, 48)
    (tmp_path / "0048" / "000007-color.png").unlink()
    with pytest.raises(ValueError, match="000007-color.png beside it"):
        read_camera(tmp_path / "0048" / "000007-meta.mat")


@pytest.mark.skipif(not (SHARED / "ycbv" / "real_video").is_dir(), reason="needs ../shared/data/ycbv/real_video")
def test_camera_of_the_real_ycbv_frames():
    meta = SHARED / "ycbv" / "real_video" / "0000" / "000001-meta.mat"
    camera = read_camera(meta)
    np.testing.assert_allclose(camera.matrix, scipy.io.loadmat(meta)["intrinsic_matrix"])
    assert (camera.width, camera.height) == (640, 480)


def test_camera_from_a_bop_scene_camera_json(tmp_path):
    path = _bop_scene(tmp_path)
    camera = read_camera(path)  # the first image, 3
    np.testing.assert_allclose(camera.matrix, K_TEST)
    assert (camera.width, camera.height) == (64, 48)
    # image 5 has no rgb/ file: the dataset's camera.json tells the size
    (tmp_path / "camera.json").write_text(json.dumps({"width": 640, "height": 480, "fx": 1.0}))
    other = read_camera(path, image_id=5)
    np.testing.assert_allclose(other.matrix[:2], 2 * K_TEST[:2])
    assert (other.width, other.height) == (640, 480)


def test_camera_files_that_cannot_tell_are_refused(tmp_path):
    path = _bop_scene(tmp_path, image=False)
    with pytest.raises(ValueError, match="to tell the image size"):
        read_camera(path)
    with pytest.raises(ValueError, match="no image 9"):
        read_camera(path, image_id=9)
    path.write_text(json.dumps({"0": {"cam_K": [1, 2, 3]}}))
    with pytest.raises(ValueError, match="9 numbers"):
        read_camera(path)
    path.write_text(json.dumps({"0": {"cam_K": [0, 0, 1, 0, 100, 1, 0, 0, 1]}}))
    with pytest.raises(ValueError, match="positive focal lengths"):
        read_camera(path)
    other = tmp_path / "camera.yaml"
    other.write_text("fx: 1")
    with pytest.raises(ValueError, match="expected a BOP scene_camera.json or a YCB-Video"):
        read_camera(other)
    with pytest.raises(FileNotFoundError):
        read_camera(tmp_path / "missing-meta.mat")


def test_resizing_a_camera_keeps_the_projection_of_points():
    camera = TargetCamera(tuple(K_TEST.ravel()), 64, 48)
    half = camera.resized(32, 24)
    point = np.array([0.03, -0.02, 0.5])
    uv, uv_half = (camera.matrix @ point)[:2] / point[2], (half.matrix @ point)[:2] / point[2]
    # pixel centres at integers: u maps to (u + 0.5) s - 0.5
    np.testing.assert_allclose(uv_half, (uv + 0.5) * 0.5 - 0.5)
    np.testing.assert_allclose(half.resized(64, 48).matrix, camera.matrix)


def test_blinn_phong_shading():
    lighting = Lighting(directions=np.array([[0.0, 0.0, -1.0]], np.float32), colors=np.array([[0.5, 0.5, 0.5]], np.float32),
                        ambient=np.full(3, 0.2, np.float32), specular=0.3, shininess=20.0)  # fmt: skip
    albedo = np.array([[0.5, 0.4, 0.2]] * 3, dtype=np.float32)
    tilted = np.array([np.sin(0.3), 0.0, -np.cos(0.3)])
    normals = np.array([[0.0, 0.0, -1.0], tilted, [0.0, 0.0, 1.0]], dtype=np.float32)  # facing, tilted, away
    views = np.array([[0.0, 0.0, -1.0]] * 3, dtype=np.float32)
    out = shade(albedo, normals, views, lighting)
    np.testing.assert_allclose(out[0], albedo[0] * (0.2 + 0.5) + 0.3 * 0.5, rtol=1e-5)  # the mirror direction
    highlight = np.cos(0.3) ** 20.0
    np.testing.assert_allclose(out[1], albedo[1] * (0.2 + 0.5 * np.cos(0.3)) + 0.3 * 0.5 * highlight, rtol=1e-5)
    np.testing.assert_allclose(out[2], albedo[2] * 0.2, rtol=1e-5)  # lit from behind: ambient only, no highlight


def test_camera_noise_grows_with_the_square_root_of_the_signal():
    realism = Realism(blur=(0.0, 0.0), motion_blur=(0.0, 0.0), shot_noise=(0.04, 0.04), read_noise=(0.0, 0.0),
                      brightness=0.0, contrast=0.0, saturation=0.0, white_balance=0.0)  # fmt: skip
    spreads = []
    for level in (0.2, 0.8):
        image = np.full((200, 200, 3), level, dtype=np.float32)
        out = camera_effects(image, np.random.default_rng(0), realism)
        assert abs(float(out.mean()) - level) < 0.002
        spreads.append(float((out - level).std()))
    assert spreads[0] == pytest.approx(0.04 * np.sqrt(0.2), rel=0.03)
    assert spreads[1] / spreads[0] == pytest.approx(2.0, rel=0.05)


def test_stable_poses_of_a_box_are_its_faces():
    box = procedural_objects()[0]  # 0.16 x 0.06 x 0.21 m
    rotations, probabilities = box.stable_poses()
    assert len(rotations) == 6 and probabilities.sum() == pytest.approx(1.0)
    heights = sorted({round(float(np.ptp((box.hull_vertices @ R.T)[:, 2])), 4) for R in rotations})
    assert heights == [0.06, 0.16, 0.21]
    # the largest faces (0.16 x 0.21, lying flat at 0.06 m high) are the likeliest
    flat = [p for R, p in zip(rotations, probabilities) if np.ptp((box.hull_vertices @ R.T)[:, 2]) < 0.07]
    assert min(flat) > max(p for p in probabilities if p not in flat)


def test_realistic_scenes_label_the_objects_only_and_rest_them_on_the_plane():
    objects = procedural_objects()[:3]
    config = SceneConfig(objects_per_image=(2, 3), realism=Realism(distractors=(2, 2)), background="surfaces")
    synthesizer = ImageSynthesizer(objects, (96, 72), seed=3, scene_config=config, depth_noise=DepthNoise.structured_light())
    seen_distractor = False
    for index in range(3):
        image = synthesizer(index)
        scene, render = image.scene, image.render
        assert len(scene.distractor_ids) == 2 and not set(scene.distractor_ids) & {o.obj_id for o in objects}
        assert render.silhouettes.shape[0] == len(scene.obj_ids)
        assert render.instance.max() < len(scene.obj_ids)
        # distractor pixels: depth in the scene, but no label
        unlabelled_object = (render.instance < 0) & (render.depth > 0)
        seen_distractor |= bool(unlabelled_object.any())
        np.testing.assert_array_equal(render.obj_coords[unlabelled_object], 0.0)
        # every object and distractor rests on the plane z = 0 of the world
        camera_to_world = np.linalg.inv(scene.world_to_camera)
        shapes = {o.obj_id: o for o in procedural_objects()}
        for obj_id, R, t in zip(scene.obj_ids + scene.distractor_ids,
                                np.concatenate((scene.rotations, scene.distractor_rotations)),
                                np.concatenate((scene.translations, scene.distractor_translations))):  # fmt: skip
            shape = shapes[obj_id if obj_id < 1000 else obj_id - 1000 - max(o.obj_id for o in objects)]
            world = (shape.hull_vertices @ R.T + t) @ camera_to_world[:3, :3].T + camera_to_world[:3, 3]
            assert world[:, 2].min() == pytest.approx(0.0, abs=1e-6)
        assert image.rgb.dtype == np.uint8 and image.rgb.shape == (72, 96, 3)
    assert seen_distractor
    # the same seed gives the same image
    np.testing.assert_array_equal(synthesizer(1).rgb, ImageSynthesizer(objects, (96, 72), seed=3, scene_config=config,
                                                                       depth_noise=DepthNoise.structured_light())(1).rgb)  # fmt: skip


def test_realism_and_scene_config_refuse_bad_ranges():
    with pytest.raises(ValueError, match="blur must be a"):
        Realism(blur=(1.0, 0.5))
    with pytest.raises(ValueError, match="lights must be an integer"):
        Realism(lights=(0, 2))
    with pytest.raises(ValueError, match="intrinsics must be 9 finite numbers"):
        SceneConfig(intrinsics=(1.0, 2.0))
    assert "realism" not in SceneConfig().settings() and "intrinsics" not in SceneConfig().settings()


def _textured_models(folder: Path) -> Path:
    from PIL import Image

    (folder / "crate").mkdir(parents=True)
    box = trimesh.creation.box(extents=(0.08, 0.06, 0.1))
    texture = np.random.default_rng(0).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    box.visual = trimesh.visual.TextureVisuals(uv=(box.vertices[:, :2] > 0).astype(float) * 0.9 + 0.05,
                                               image=Image.fromarray(texture))  # fmt: skip
    box.export(folder / "crate" / "textured.obj")
    return folder


def test_synth_cli_turns_realism_on_for_meshes_with_their_own_appearance(tmp_path, capsys):
    models = _textured_models(tmp_path / "models")
    meta = _ycbv_frame(tmp_path / "video", K=np.array([[120.0, 0, 47.5], [0, 120.0, 35.5], [0, 0, 1]]), size=(96, 72))
    base = ["synth", "--models", str(models), "--num-images", "1", "--workers", "1", "--no-progress"]
    assert main([*base, "--out", str(tmp_path / "real"), "--camera", str(meta)]) == 0
    assert "realistic scenes" in capsys.readouterr().out
    info = json.loads((tmp_path / "real" / "synth_info.json").read_text())
    assert (info["width"], info["height"]) == (96, 72)
    assert info["scene_config"]["background"] == "surfaces" and "realism" in info["scene_config"]
    assert info["depth_noise"] == DepthNoise.structured_light().settings()
    camera = json.loads((tmp_path / "real" / "camera.json").read_text())
    assert (camera["fx"], camera["cx"], camera["width"]) == (120.0, 47.5, 96)
    gt_camera = json.loads((tmp_path / "real" / "train_synt" / "000000" / "scene_camera.json").read_text())
    np.testing.assert_allclose(gt_camera["0"]["cam_K"], [120.0, 0, 47.5, 0, 120.0, 35.5, 0, 0, 1])

    # --size with --camera resamples the camera; --realism off gives the plain scenes
    assert main([*base, "--out", str(tmp_path / "plain"), "--camera", str(meta), "--size", "48x36", "--realism", "off"]) == 0
    info = json.loads((tmp_path / "plain" / "synth_info.json").read_text())
    assert "realism" not in info["scene_config"] and info["depth_noise"] == DepthNoise().settings()
    assert json.loads((tmp_path / "plain" / "camera.json").read_text())["cx"] == pytest.approx(23.5)


def test_synth_cli_needs_a_size_or_a_camera(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["synth", "--out", str(tmp_path / "out"), "--num-images", "1", "--workers", "1"])
    assert exc.value.code == 2
    assert "--size WxH, or a camera file with --camera" in capsys.readouterr().err


def test_realistic_datasets_are_the_same_whatever_the_workers(tmp_path):
    from uni6d_tv.synth.generate import generate_dataset

    config = SceneConfig(objects_per_image=(1, 2), realism=Realism(distractors=(1, 1)), background="surfaces")
    kwargs = dict(num_images=2, size=(64, 48), objects=procedural_objects()[:2], seed=5, scene_config=config,
                  depth_noise=DepthNoise.structured_light(), progress=False)  # fmt: skip
    generate_dataset(tmp_path / "one", workers=1, **kwargs)
    generate_dataset(tmp_path / "two", workers=2, **kwargs)
    files = sorted(p.relative_to(tmp_path / "one") for p in (tmp_path / "one").rglob("*") if p.is_file())
    assert any("rgb" in f.parts for f in files)
    for name in files:
        assert (tmp_path / "one" / name).read_bytes() == (tmp_path / "two" / name).read_bytes(), name
