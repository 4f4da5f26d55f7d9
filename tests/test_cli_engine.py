"""``uni6d synth -> train -> eval -> predict`` end to end, and bad input refused untouched."""

import csv
import json
import os
from pathlib import Path

import pytest
import torch

from uni6d_tv.cli import main
from uni6d_tv.engine import CHECKPOINT_FORMAT, ModelSpec, TrainConfig, load_checkpoint, save_checkpoint

# a deliberately small Uni6D: few proposals and detections keep a CPU step to seconds
TINY_MODEL = {
    "rpn_pre_nms_top_n_train": 100, "rpn_post_nms_top_n_train": 50, "rpn_pre_nms_top_n_test": 50,
    "rpn_post_nms_top_n_test": 20, "rpn_batch_size_per_image": 32, "box_batch_size_per_image": 16,
    "box_detections_per_img": 4, "box_score_thresh": 0.0,
}  # fmt: skip


@pytest.fixture(scope="module")
def synth_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "synth"
    status = main(
        ["synth", "--out", str(root), "--num-images", "2", "--size", "80x64", "--obj-ids", "2", "5",
         "--objects-per-image", "2", "2", "--workers", "1", "--no-progress"]
    )  # fmt: skip
    assert status == 0
    return root


def _train_args(data, out, *extra):
    return [
        "train", "--data", str(data), "--out", str(out), "--arch", "uni6d_resnet18_fpn", "--channels", "rgbd+uv+xy+pe",
        "--pe-dim", "8", "--num-points", "32", "--weights-backbone", "none", "--model-kwargs", json.dumps(TINY_MODEL),
        "--epochs", "2", "--batch-size", "2", "--device", "cpu", "--no-progress", *extra,
    ]  # fmt: skip


def _snapshot(root: Path):
    return sorted((str(p.relative_to(root)), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*"))


def _fails(argv, capsys, match):
    with pytest.raises(SystemExit) as excinfo:
        main(argv)
    assert excinfo.value.code == 2
    err = capsys.readouterr().err
    assert match in err, err
    return err


@pytest.mark.slow
def test_synth_train_eval_predict_end_to_end(synth_data, tmp_path, capsys):
    run = tmp_path / "run"
    # a run stopped after its first step, then resumed to the end
    assert main(_train_args(synth_data, run, "--max-iters", "1")) == 0
    assert "stopped early" in capsys.readouterr().out
    assert main(_train_args(synth_data, run, "--resume")) == 0
    assert "finished after 2/2 epochs, 2 steps" in capsys.readouterr().out
    checkpoint = load_checkpoint(run / "last.pt")
    assert checkpoint["model_spec"]["arch"] == "uni6d_resnet18_fpn" and checkpoint["epoch"] == 2
    assert checkpoint["metadata"]["obj_ids"] == {2: 2, 5: 5}
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["type"] for r in records] == ["iter", "epoch", "iter", "epoch"]
    # λ0 schedule stretched to 2 epochs: 5 from epoch 15/40 * 2 = 0.75, rounded up
    assert [r["rt_weight"] for r in records if r["type"] == "epoch"] == [1.0, 5.0]
    assert all("loss_rt" in r and "loss_abc" in r for r in records)

    evaluation = tmp_path / "eval"
    assert main(["eval", "--data", str(synth_data), "--split", "train_synt", "--checkpoint", str(run / "last.pt"),
                 "--out", str(evaluation), "--device", "cpu", "--no-progress", "--pose-source", "auto"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "ADD-S AUC" in printed and "ADD(S) AUC" in printed and "all (pooled)" in printed and "COCO segm" in printed
    assert "pose source auto" in printed and "Every pose source on the same detections" in printed
    assert all(f"\n{source} " in printed for source in ("rt", "abc", "rt+icp", "abc+icp", "auto"))
    rows = list(csv.DictReader((evaluation / "pose_metrics.csv").open()))
    assert {r["name"] for r in rows} >= {"all (pooled)", "mean over classes"}
    bop_csv = evaluation / "uni6d_synth-train-synt.csv"  # BOP: METHOD_DATASET-SPLIT-TYPE
    assert bop_csv.read_text().splitlines()[0] == "scene_id,im_id,obj_id,score,R,t,time"
    summary = json.loads((evaluation / "summary.json").read_text())
    assert summary["images"] == 2 and 0.0 <= summary["add_s_auc"] <= 1.0
    # the BOP 2019 average recall, on models/ (a synthetic folder has no models_eval/)
    assert "AR_MSSD" in printed and "metrics on models/" in printed and "5deg5cm" in printed
    assert summary["eval_models"] == "models" and 0.0 <= summary["bop_ar"] <= 1.0
    assert list(csv.DictReader((evaluation / "bop_scores.csv").open()))[-1]["name"] == "all (pooled)"
    coco_results = json.loads(bop_csv.with_suffix(".json").read_text())
    assert coco_results and {"scene_id", "image_id", "category_id", "score", "bbox", "segmentation"} <= set(coco_results[0])
    assert summary["pose_source"] == "auto" and set(summary["pose_sources"]) == {"rt", "abc", "rt+icp", "abc+icp", "auto"}
    assert summary["pose_sources"]["auto"]["add_s_auc"] == summary["add_s_auc"]  # the same detections, scored twice

    predictions = tmp_path / "pred"
    scene = synth_data / "train_synt" / "000000"
    assert main(["predict", "--checkpoint", str(run / "last.pt"), "--rgb", str(scene / "rgb" / "000000.png"),
                 "--depth", str(scene / "depth" / "000000.png"), "--K", str(synth_data / "camera.json"),
                 "--depth-scale", "0.0001", "--score-threshold", "0", "--out", str(predictions), "--format", "csv",
                 "--device", "cpu", "--no-progress", "--pose-source", "abc+icp"]) == 0  # fmt: skip
    assert "predictions:" in capsys.readouterr().out
    rows = list(csv.DictReader((predictions / "predictions.csv").open()))
    assert 1 <= len(rows) <= 4 and {r["image"] for r in rows} == {"000000"}  # box_detections_per_img
    R = torch.tensor([[float(rows[0][f"r{i}{j}"]) for j in (1, 2, 3)] for i in (1, 2, 3)], dtype=torch.float64)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-4)
    assert (predictions / "overlays" / "000000.png").is_file()

    from_data = tmp_path / "pred_data"
    assert main(["predict", "--checkpoint", str(run / "last.pt"), "--data", str(synth_data), "--split", "train_synt",
                 "--max-images", "1", "--overlay", "points", "--out", str(from_data), "--device", "cpu",
                 "--no-progress"]) == 0  # fmt: skip
    assert json.loads((from_data / "predictions.json").read_text()) is not None
    assert [p.name for p in (from_data / "overlays").iterdir()] == ["000000_000000.png"]


def test_train_refuses_missing_or_empty_data_and_bad_output(synth_data, tmp_path, capsys):
    (tmp_path / "a_file").write_text("x")
    before = _snapshot(tmp_path)
    _fails(_train_args(tmp_path / "nowhere", tmp_path / "run"), capsys, "nowhere does not exist")
    (synth_data / "empty_split").mkdir(exist_ok=True)
    try:
        _fails(_train_args(synth_data, tmp_path / "run", "--split", "empty_split"), capsys, "no images")
    finally:
        (synth_data / "empty_split").rmdir()
    _fails(_train_args(synth_data, tmp_path / "a_file" / "run"), capsys, "is a file")
    _fails(_train_args(synth_data, tmp_path / "run", "--resume"), capsys, "no checkpoint")
    assert _snapshot(tmp_path) == before  # nothing created, nothing changed


@pytest.mark.skipif(os.geteuid() == 0, reason="root can write to read-only-permission folders")
def test_train_refuses_a_read_only_output_folder(synth_data, tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        _fails(_train_args(synth_data, locked / "run"), capsys, "not writable")
    finally:
        locked.chmod(0o700)
    assert list(locked.iterdir()) == []


def _fake_run(run: Path, arch: str, **kwargs):
    run.mkdir()
    spec = ModelSpec(arch, kwargs)
    save_checkpoint(
        {"format": CHECKPOINT_FORMAT, "model_spec": spec.to_dict(), "model": {}, "optimizer": {},
         "config": TrainConfig().to_dict(), "metadata": {}},
        run / "last.pt",
    )  # fmt: skip
    return run / "last.pt"


def test_checkpoints_of_another_architecture_are_refused(synth_data, tmp_path, capsys):
    detector = _fake_run(tmp_path / "maskrcnn", "maskrcnn_resnet50_fpn", num_classes=3)
    r50 = _fake_run(tmp_path / "r50", "uni6d_resnet50_fpn", num_classes=6)
    torch.save({"conv.weight": torch.zeros(1)}, tmp_path / "plain.pt")
    before = _snapshot(tmp_path)
    _fails(["eval", "--data", str(synth_data), "--checkpoint", str(detector), "--out", str(tmp_path / "e")],
           capsys, "holds a 'maskrcnn_resnet50_fpn' model; this command needs a uni6d* architecture")  # fmt: skip
    _fails(["predict", "--checkpoint", str(detector), "--data", str(synth_data), "--split", "train_synt",
            "--out", str(tmp_path / "p")],
           capsys, "needs a uni6d* architecture")  # fmt: skip
    other_arch = "another model than the options ask for: architecture 'uni6d_resnet50_fpn' != 'uni6d_resnet18_fpn'"
    _fails(_train_args(synth_data, r50.parent, "--resume"), capsys, other_arch)
    plain = ["eval", "--data", str(synth_data), "--checkpoint", str(tmp_path / "plain.pt"), "--out", str(tmp_path)]
    _fails(plain, capsys, "is not a uni6d_tv checkpoint")
    _fails(_train_args(synth_data, r50.parent), capsys, "already holds a training run")
    assert _snapshot(tmp_path) == before


def test_predict_refuses_bad_inputs_before_writing(synth_data, tmp_path, capsys):
    checkpoint = _fake_run(tmp_path / "run", "uni6d_resnet18_fpn", num_classes=3)
    before = _snapshot(tmp_path)
    common = ["predict", "--checkpoint", str(checkpoint), "--out", str(tmp_path / "p")]
    _fails(common, capsys, "either --rgb/--depth/--K images or --data")
    scene = synth_data / "train_synt" / "000000"
    rgb = str(scene / "rgb" / "000000.png")
    missing_depth = str(tmp_path / "none.png")
    _fails([*common, "--rgb", rgb, "--depth", missing_depth, "--K", "80,80,40,32"], capsys, "does not exist")
    _fails([*common, "--rgb", rgb], capsys, "one image per --rgb")
    depth = str(scene / "depth" / "000000.png")
    _fails([*common, "--rgb", rgb, "--depth", depth, "--K", "80,80"], capsys, "four numbers")
    assert _snapshot(tmp_path) == before
