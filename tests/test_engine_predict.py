"""Prediction I/O, overlays, K recovery, and the evaluation plumbing with an oracle model."""

import csv
import json
import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import nn

from uni6d_tv import encode_rgbd
from uni6d_tv.engine.checkpoint import CHECKPOINT_FORMAT, load_model, save_checkpoint
from uni6d_tv.engine.model_spec import ModelSpec
from uni6d_tv.datasets import DatasetClasses
from uni6d_tv.engine.evaluate import evaluate
from uni6d_tv.overlay import (
    BOX_EDGES,
    box_corners,
    class_colour,
    draw_poses,
    frame_rgb,
    intrinsics_from_frame,
    legend_bar,
    side_by_side,
    title_font_size,
    titled_panel,
)
from uni6d_tv.overlay import _place_captions
from uni6d_tv.engine.predict import (
    PREDICTION_CSV_COLUMNS,
    detection_records,
    parse_intrinsics,
    read_rgbd,
    write_predictions,
)
from uni6d_tv.geometry import project, quaternion_to_rotation_matrix, transform_points

K = torch.tensor([[90.0, 0.0, 41.5], [0.0, 95.0, 30.25], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _prediction(n=1, label=1, t=(0.0, 0.0, 0.6)):
    R = quaternion_to_rotation_matrix(torch.tensor([[0.9, 0.1, -0.3, 0.2]] * n, dtype=torch.float64)).float()
    return {
        "boxes": torch.tensor([[20.0, 15.0, 50.0, 45.0]] * n),
        "labels": torch.full((n,), label, dtype=torch.int64),
        "scores": torch.linspace(0.9, 0.6, n),
        "masks": torch.zeros(n, 1, 64, 80).index_fill_(2, torch.arange(20, 40), 1.0),
        "rotations": R,
        "translations": torch.tensor([list(t)] * n),
    }


# --- intrinsics --------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(
    fx=st.floats(40, 400), fy=st.floats(40, 400), cx=st.floats(10, 70), cy=st.floats(10, 50), skew=st.floats(-2, 2)
)
def test_intrinsics_are_recovered_from_a_frame(fx, fy, cx, cy, skew):
    K_true = torch.tensor([[fx, skew, cx], [0, fy, cy], [0, 0, 1]], dtype=torch.float64)
    depth = torch.rand(60, 80, generator=torch.Generator().manual_seed(0)) + 0.3
    depth[::7, ::5] = 0  # holes are ignored
    frame = encode_rgbd(torch.zeros(3, 60, 80), depth, K_true)
    assert torch.allclose(intrinsics_from_frame(frame), K_true, rtol=1e-4, atol=1e-3)


def test_intrinsics_need_depth():
    frame = encode_rgbd(torch.zeros(3, 8, 8), torch.zeros(8, 8).index_fill_(0, torch.tensor([0]), 0.0) + 0.5, K)
    frame[3] = 0
    with pytest.raises(ValueError, match="fewer than 3 pixels with depth"):
        intrinsics_from_frame(frame)


def test_parse_intrinsics_accepts_every_documented_form(tmp_path):
    expected = torch.tensor([[600.0, 0, 320], [0, 610, 240], [0, 0, 1]], dtype=torch.float64)
    assert torch.equal(parse_intrinsics("600,610,320,240"), expected)
    forms = {
        "matrix.json": expected.tolist(),
        "bop.json": {"cam_K": expected.flatten().tolist(), "depth_scale": 1.0},
        "keys.json": {"fx": 600, "fy": 610, "cx": 320, "cy": 240},
        "K.json": {"K": expected.tolist()},
    }
    for name, content in forms.items():
        (tmp_path / name).write_text(json.dumps(content))
        assert torch.equal(parse_intrinsics(tmp_path / name), expected), name
        assert torch.equal(parse_intrinsics(str(tmp_path / name)), expected), name


@pytest.mark.parametrize(
    "value, error, message",
    [
        ("600,610,320", ValueError, "four numbers"),
        ("600,a,320,240", ValueError, "four numbers"),
        ("-600,610,320,240", ValueError, "positive focal"),
        ("missing.json", FileNotFoundError, "does not exist"),
    ],
)
def test_parse_intrinsics_rejects_bad_values(value, error, message):
    with pytest.raises(error, match=message):
        parse_intrinsics(value)


def test_read_rgbd_reads_png_pairs(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 255, (12, 16, 3), dtype=np.uint8)
    depth_mm = np.full((12, 16), 750, dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "d.png"), depth_mm)
    frame = read_rgbd(tmp_path / "c.png", tmp_path / "d.png", K, depth_scale=0.001)
    assert torch.equal(frame_rgb(frame), torch.from_numpy(rgb).permute(2, 0, 1))
    assert torch.allclose(frame[3], torch.full((12, 16), 0.75))
    with pytest.raises(ValueError, match="integer pixels"):
        read_rgbd(tmp_path / "c.png", tmp_path / "d.png", K)
    with pytest.raises(ValueError, match="millimetres"):
        read_rgbd(tmp_path / "c.png", tmp_path / "d.png", K, depth_scale=1.0)
    with pytest.raises(FileNotFoundError, match="depth image"):
        read_rgbd(tmp_path / "c.png", tmp_path / "none.png", K, depth_scale=0.001)


# --- records and files -------------------------------------------------------------------------


def test_records_round_trip_through_json_and_csv(tmp_path):
    prediction = _prediction(n=2)
    prediction["quaternions"] = torch.tensor([[0.9, 0.1, -0.3, 0.2]] * 2) / math.sqrt(0.95)
    records = detection_records(prediction, image="img", class_names={1: "mug"}, obj_ids={1: 7}, score_threshold=0.7)
    assert len(records) == 1 and records[0]["class"] == "mug" and records[0]["obj_id"] == 7
    R = torch.tensor(records[0]["R"], dtype=torch.float64)
    q = torch.tensor(records[0]["quaternion"], dtype=torch.float64)
    assert torch.allclose(quaternion_to_rotation_matrix(q), R, atol=1e-6)

    write_predictions(records, tmp_path / "p.json")
    assert json.loads((tmp_path / "p.json").read_text()) == records
    write_predictions(records, tmp_path / "p.csv", format="csv")
    rows = list(csv.DictReader((tmp_path / "p.csv").open()))
    assert list(rows[0]) == PREDICTION_CSV_COLUMNS
    assert float(rows[0]["tz"]) == records[0]["t"][2] and float(rows[0]["r23"]) == records[0]["R"][1][2]
    with pytest.raises(ValueError, match="format must be"):
        write_predictions(records, tmp_path / "p.xml", format="xml")


# --- overlays ----------------------------------------------------------------------------------


def test_box_corners_and_edges_form_a_box():
    points = torch.rand(50, 3, dtype=torch.float64) - 0.5
    corners = box_corners(points)
    assert torch.equal(corners.amin(0), points.amin(0)) and torch.equal(corners.amax(0), points.amax(0))
    for a, b in BOX_EDGES:  # each edge changes exactly one coordinate
        assert int((corners[a] != corners[b]).sum()) == 1


def test_draw_poses_draws_the_projected_box_corners():
    image = torch.zeros(3, 64, 80, dtype=torch.uint8)
    prediction = _prediction()
    points = torch.zeros(3, 20, 3)
    points[1] = (torch.rand(20, 3, generator=torch.Generator().manual_seed(0)) - 0.5) * 0.1
    out = draw_poses(image, prediction, K, object_points=points, style="box")
    assert out.shape == image.shape and out.dtype == torch.uint8 and image.sum() == 0  # input untouched
    R, t = prediction["rotations"][0].double(), prediction["translations"][0].double()
    corners = project(transform_points(R, t, box_corners(points[1].double())), K)
    for u, v in corners.round().long().tolist():
        if 0 <= u < 80 and 0 <= v < 64:
            assert out[:, v, u].any(), (u, v)
    masked = draw_poses(image, prediction, K)  # no points: masks and boxes only
    assert masked[:, 21:39, 30].any() and not masked[:, 5, 5].any()
    none = draw_poses(image, prediction, K, score_threshold=0.95)  # "no detections" across the middle
    assert none[:, 28:36].any() and not none[:, :10].any() and not none[:, -10:].any()
    with pytest.raises(ValueError, match="style"):
        draw_poses(image, prediction, K, style="axes")


def _pixels_of(image: torch.Tensor, colour) -> torch.Tensor:
    return (image == torch.tensor(colour, dtype=torch.uint8)[:, None, None]).all(0)


def test_3d_boxes_and_captions_take_the_class_colour():
    image = torch.zeros(3, 144, 192, dtype=torch.uint8)
    K_big = torch.tensor([[180.0, 0.0, 95.5], [0.0, 180.0, 71.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    prediction = {**_prediction(2), "labels": torch.tensor([1, 2]), "boxes": torch.tensor([[60.0, 50, 120, 110]] * 2)}
    del prediction["masks"]
    points = torch.zeros(3, 20, 3)
    points[1:] = (torch.rand(2, 20, 3, generator=torch.Generator().manual_seed(0)) - 0.5) * 0.1
    out = draw_poses(image, prediction, K_big, object_points=points, class_names={1: "box", 2: "can"})
    R, t = prediction["rotations"][0].double(), prediction["translations"][0].double()
    u, v = project(transform_points(R, t, box_corners(points[1].double())), K_big).mean(0).round().long().tolist()
    for label in (1, 2):  # each class's own colour is there (box edges, captions), not white
        assert _pixels_of(out, class_colour(label)).sum() > 50
    assert _pixels_of(out, (255, 255, 255)).sum() < _pixels_of(out, class_colour(1)).sum()
    # the two captions of the same box do not overlap: the second moves off the first
    caption_rows = [torch.nonzero(_pixels_of(out, class_colour(label)).any(1)).flatten() for label in (1, 2)]
    assert caption_rows[0].min() != caption_rows[1].min()
    assert not out[:, v, u].any()  # the box's inside stays clear


def test_titled_panels_side_by_side():
    image = torch.full((3, 60, 80), 128, dtype=torch.uint8)
    truth, model = titled_panel(image, "ground truth"), titled_panel(image, "Uni6D (abc+icp)")
    assert truth.shape[0] == 3 and truth.shape[2] == 80 and truth.shape[1] > 60
    assert truth.shape == model.shape  # one bar height whatever the letters
    bar = truth[:, : truth.shape[1] - 60]
    assert _pixels_of(bar, (255, 255, 255)).any() and not torch.equal(bar, model[:, : bar.shape[1]])  # the text
    assert torch.equal(truth[:, bar.shape[1] :], image)
    row = side_by_side([truth, model, image], gap=4)
    assert row.shape == (3, truth.shape[1], 3 * 80 + 8)
    assert (row[:, 60:, -80:] == 255).all()  # the untitled panel is padded white below
    with pytest.raises(ValueError, match="uint8"):
        titled_panel(image.float(), "x")


def test_captions_do_not_cover_small_objects():
    """A caption above a small box at the top edge was pushed down onto it (issue 24)."""
    boxes = [[10.0, 2.0, 18.0, 10.0], [60.0, 40.0, 68.0, 48.0], [60.0, 40.0, 68.0, 48.0]]
    corners = _place_captions(boxes, [(40, 12)] * 3, 100, 80)
    rects = [(x, y, x + 40, y + 12) for x, y in corners]
    for rect in rects:
        for x1, y1, x2, y2 in boxes:
            assert rect[2] <= x1 or x2 <= rect[0] or rect[3] <= y1 or y2 <= rect[1], (rect, boxes)
    assert all(0 <= x <= 60 and 0 <= y <= 68 for x, y in corners)
    second, third = rects[1:]  # the two captions of one box do not overlap either
    assert second[3] <= third[1] or third[3] <= second[1] or second[2] <= third[0] or third[2] <= second[0]


def test_legend_bar_lists_each_class_colour_and_wraps():
    image = torch.zeros(3, 60, 80, dtype=torch.uint8)
    out = legend_bar(image, [2, 1, 2], class_names={1: "cracker box", 2: "mug"})
    assert out.shape[1] > 60 and torch.equal(out[:, :60], image)
    bar = out[:, 60:]
    for label in (1, 2):
        assert _pixels_of(bar, class_colour(label)).sum() > 10
    many = legend_bar(image, range(1, 9), class_names={n: f"object {n}" for n in range(1, 9)})
    assert many.shape[1] - 60 > 2 * (out.shape[1] - 60) - 8  # wrapped onto several lines
    assert legend_bar(image, []) is image


def test_predict_overlays_carry_a_title_and_say_when_nothing_is_detected(tmp_path, capsys):
    from conftest import FEW_PROPOSALS
    from uni6d_tv.cli import main

    spec = ModelSpec(
        "uni6d_resnet18_fpn",
        {"num_classes": 3, "weights_backbone": None, "min_size": 48, "max_size": 64, "channels": "rgbd+uv+pe",
         "object_points": torch.rand(3, 8, 3) * 0.05, "num_model_points": 8, "representation_size": 32,
         "mask_head_layers": [8], "box_score_thresh": 0.0, "box_detections_per_img": 4, **FEW_PROPOSALS},
    )  # fmt: skip
    torch.manual_seed(0)
    save_checkpoint({"format": CHECKPOINT_FORMAT, "model_spec": spec.to_dict(), "model": spec.build().state_dict()},
                    tmp_path / "last.pt")  # fmt: skip
    rgb = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    cv2.imwrite(str(tmp_path / "c.png"), rgb[:, :, ::-1])
    cv2.imwrite(str(tmp_path / "d.png"), np.full((48, 64), 750, dtype=np.uint16))
    arguments = ["predict", "--checkpoint", str(tmp_path / "last.pt"), "--rgb", str(tmp_path / "c.png"), "--depth",
                 str(tmp_path / "d.png"), "--K", "60,60,31.5,23.5", "--depth-scale", "0.001", "--no-progress",
                 "--pose-source", "rt"]  # fmt: skip
    assert main([*arguments, "--score-threshold", "2", "--out", str(tmp_path / "none")]) == 0
    assert "uni6d predict: 0 detections (score >= 2) in 1 image\n" in capsys.readouterr().out
    picture = torch.from_numpy(cv2.imread(str(tmp_path / "none" / "overlays" / "c.png"))[:, :, ::-1].copy())
    assert picture.shape[0] > 48  # the title bar
    assert (picture[:10] == 32).all(-1).sum() > 100  # the title bar's dark grey
    plain = torch.from_numpy(rgb)
    middle = picture[-48:][20:28]
    assert not torch.equal(middle, plain[20:28])  # "no detections" written on the picture

    assert main([*arguments, "--score-threshold", "0", "--out", str(tmp_path / "all")]) == 0
    printed = capsys.readouterr().out
    assert "uni6d predict: 4 detections (score >= 0) in 1 image\n" in printed
    picture = cv2.imread(str(tmp_path / "all" / "overlays" / "c.png"))
    assert picture.shape[0] > 48 + 20  # title above, legend below


def test_a_long_title_shrinks_to_fit_a_small_picture():
    from PIL import Image, ImageDraw

    from uni6d_tv.overlay import _font

    title = "000000_000000: poses abc+icp, score >= 0.5"
    assert title_font_size(title, 2000, largest=18) == 18
    size = title_font_size(title, 192, largest=18)
    assert 8 <= size < 18
    assert ImageDraw.Draw(Image.new("RGB", (1, 1))).textbbox((0, 0), title, font=_font(size))[2] + 12 <= 192


def test_version_option(capsys):
    from uni6d_tv import __version__
    from uni6d_tv.cli import main

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0 and capsys.readouterr().out == f"uni6d {__version__} (uni6d_tv)\n"


# --- evaluation plumbing -----------------------------------------------------------------------


class _ObjectModel:
    def __init__(self, name, points, symmetric):
        self.name, self.eval_points, self.points, self.symmetric = name, points, points, symmetric
        self.diameter = float(torch.cdist(points, points).max())


class _PoseDataset(torch.utils.data.Dataset):
    """Two images, poses known; models and keys as BOPDataset exposes them."""

    def __init__(self):
        g = torch.Generator().manual_seed(0)
        self.models = {5: _ObjectModel("can", torch.rand(30, 3, generator=g) * 0.1, False)}
        self.label_map = {5: 1}
        self.classes = DatasetClasses.from_models(self.models, self.label_map)
        self.image_keys = [(3, 10), (3, 11)]
        self.samples = []
        for i in range(2):
            depth = torch.full((32, 40), 0.7)
            mask = torch.zeros(1, 32, 40, dtype=torch.uint8)
            mask[0, 8:20, 10:25] = 1
            target = {
                "boxes": torch.tensor([[10.0, 8.0, 25.0, 20.0]]),
                "labels": torch.tensor([1]),
                "masks": mask,
                "rotations": quaternion_to_rotation_matrix(torch.randn(1, 4, generator=g)),
                "translations": torch.tensor([[0.01 * i, 0.0, 0.7]]),
                "image_id": i,
                "area": torch.tensor([180.0]),
                "iscrowd": torch.tensor([0]),
            }
            self.samples.append((encode_rgbd(torch.rand(3, 32, 40, generator=g), depth, K), target))

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


class _Oracle(nn.Module):
    """Returns the ground truth of the images in order, shifted by ``offset`` metres."""

    def __init__(self, dataset, offset=0.0):
        super().__init__()
        self.targets = [t for _, t in dataset.samples]
        self.offset = offset
        self.calls = 0

    def forward(self, images):
        outputs = []
        for _ in images:
            t = self.targets[self.calls]
            self.calls += 1
            outputs.append(
                {
                    "boxes": t["boxes"], "labels": t["labels"], "scores": torch.tensor([0.9]),
                    "masks": t["masks"][:, None].float(), "rotations": t["rotations"],
                    "translations": t["translations"] + torch.tensor([self.offset, 0.0, 0.0]),
                }
            )  # fmt: skip
        return outputs


def test_evaluate_scores_an_oracle_perfectly_and_exports_bop_ids():
    dataset = _PoseDataset()
    result = evaluate(_Oracle(dataset), dataset)
    assert result.report.pooled.add_s_auc == pytest.approx(1.0, abs=1e-6)
    assert result.report.pooled.add_or_add_s_accuracy == 1.0
    assert result.coco["bbox"]["AP"] == pytest.approx(1.0) and result.coco["segm"]["AP"] == pytest.approx(1.0)
    assert [(r.scene_id, r.im_id, r.obj_id) for r in result.bop_results] == [(3, 10, 5), (3, 11, 5)]
    assert torch.allclose(result.bop_results[1].t, torch.tensor([0.01, 0.0, 0.7], dtype=torch.float64), atol=1e-6)
    summary = result.summary()
    assert summary["add_s_auc"] == pytest.approx(1.0, abs=1e-6) and summary["segm_AP"] == pytest.approx(1.0)

    shifted = evaluate(_Oracle(dataset, offset=0.05), dataset)  # every pose 5 cm off
    assert 0.0 < shifted.report.pooled.add_or_add_s_auc < 1.0
    assert shifted.report.pooled.add_s_accuracy == 0.0  # ADD-S < 2 cm fails
    assert shifted.report.pooled.translation_error == pytest.approx(0.05, abs=1e-6)


def test_evaluate_refuses_models_without_poses_and_empty_data():
    dataset = _PoseDataset()

    class Detector(_Oracle):
        def forward(self, images):
            outputs = super().forward(images)
            return [{k: v for k, v in out.items() if k not in ("rotations", "translations")} for out in outputs]

    with pytest.raises(ValueError, match="without rotations/translations"):
        evaluate(Detector(dataset), dataset)
    with pytest.raises(ValueError, match="evaluation dataset is empty"):
        evaluate(_Oracle(dataset), torch.utils.data.Subset(dataset, []), classes=dataset.classes)
    with pytest.raises(ValueError, match="Subset has no classes"):
        evaluate(_Oracle(dataset), torch.utils.data.Subset(dataset, [0]))


# --- checkpoints of pretrained-backbone models ----------------------------------------------------


def test_load_model_rebuilds_frozen_norm_layers_without_the_weights_file(tmp_path):
    """A model trained from ImageNet weights has FrozenBatchNorm2d; it loads without the file."""
    from torchvision.ops import FrozenBatchNorm2d

    spec = ModelSpec(
        "uni6d_resnet18_fpn",
        {"num_classes": 2, "weights_backbone": None, "min_size": 32, "max_size": 40, "channels": "rgbd",
         "object_points": torch.rand(2, 8, 3), "num_model_points": 8},
    )  # fmt: skip
    model = spec.build()
    # as torchvision builds it with weights_backbone set: frozen norm layers with ImageNet stats
    for name, module in list(model.backbone.body.named_modules()):
        if isinstance(module, nn.BatchNorm2d):
            frozen = FrozenBatchNorm2d(module.num_features)
            frozen.running_mean.uniform_(-0.1, 0.1)
            parent, _, child = name.rpartition(".")
            setattr(model.backbone.body.get_submodule(parent), child, frozen)
    state = {"format": CHECKPOINT_FORMAT, "model_spec": spec.to_dict(), "model": model.state_dict()}
    save_checkpoint(state, tmp_path / "c.pt")
    loaded, _, _ = load_model(tmp_path / "c.pt")
    assert isinstance(loaded.backbone.body.bn1, FrozenBatchNorm2d)
    frame = encode_rgbd(torch.rand(3, 32, 40), torch.full((32, 40), 0.6), K)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model([frame])[0]["scores"], loaded([frame])[0]["scores"])
