"""Smoke tests: every benchmark script runs at its tiniest settings and prints its figures.

No timing is asserted (the figures depend on the machine); the tests check that each script
completes, prints the command and the figures it promises, and that the ablation caches its
results and rebuilds its table from them.
"""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BENCHMARKS = REPO / "benchmarks"
YCBV_MODELS = REPO.parent / "shared" / "data" / "ycbv" / "models"
needs_ycbv = pytest.mark.skipif(not YCBV_MODELS.is_dir(), reason=f"reference data {YCBV_MODELS} is not present")

sys.path.insert(0, str(BENCHMARKS))


def test_bench_inference_prints_ratio_and_encoding_share(capsys):
    import bench_inference

    bench_inference.main(["--size", "64x48", "--arch", "resnet18", "--repeats", "1", "--warmup", "0", "--detections", "5", "--threads", "1",
                          "--plain-conv1"])
    out = capsys.readouterr().out
    assert re.search(r"cached / plain conv1: \d+\.\d{3}", out)
    assert out.startswith("command: ")
    assert "load average at start:" in out and "machine:" in out
    assert "detections per image: stock 5, uni6d 5" in out
    assert re.search(r"ratio Uni6D / stock \(medians\): \d+\.\d{3}", out)
    assert re.search(r"encoding share of Uni6D time: \d+\.\d+ %", out)


def test_bench_inference_prints_the_spread_the_load_and_abc_icp_beside_rt(capsys):
    import bench_inference

    bench_inference.main(["--size", "64x48", "--arch", "resnet18", "--repeats", "2", "--warmup", "0", "--detections", "3",
                          "--threads", "1", "--num-classes", "3", "--pose-source", "abc+icp", "--model-points", "16"])  # fmt: skip
    out = capsys.readouterr().out
    assert "detections per image: stock 3, uni6d 3" in out  # abc+icp kept as many (checked by the script too)
    assert re.search(r"^RPN proposals per image: stock \[\d+\], uni6d \[\d+\] \(rpn_nms_thresh=1\.0\)", out, re.M)
    spread = r"min (\d+\.\d{3}) / median (\d+\.\d{3}) / max (\d+\.\d{3})"
    match = re.search(rf"per-round ratio Uni6D / stock: {spread} over 2 rounds", out)
    assert match and float(match[1]) <= float(match[2]) <= float(match[3])
    assert re.search(rf"process CPU time ratio Uni6D / stock: \d+\.\d{{3}} \(per round {spread}\)", out)
    assert re.search(r"^Uni6D \(all, abc\+icp\) +\d+\.\d", out, re.M)
    assert re.search(rf"ratio Uni6D abc\+icp / stock \(medians\): \d+\.\d{{3}} +beside rt's \d+\.\d{{3}}; "
                     rf"abc\+icp / rt: \d+\.\d{{3}}; per round {spread}", out)  # fmt: skip
    assert re.search(r"load average \(1 minute\): before \d+\.\d\d, after \d+\.\d\d", out)


def test_profile_inference_prints_each_stage_of_both_models(tmp_path, capsys):
    import profile_inference

    result = profile_inference.main(["--size", "64x48", "--arch", "resnet18", "--detections", "3", "--threads", "1",
                                     "--rounds", "1", "--top-ops", "4", "--json", str(tmp_path / "profile.json")])  # fmt: skip
    out = capsys.readouterr().out
    number = r"-?\d+\.\d"
    for stage in ("whole forward incl. input", "backbone body (incl. conv1)", "  conv1", "FPN", "RPN", "  box head", "  mask head"):
        assert re.search(rf"^{re.escape(stage)} +{number} +{number} +{number} \| +{number} +{number} +{number} +1/1$", out, re.M), stage
    # Uni6D's own stages: no stock column
    for stage in ("  network_input", "  RT head"):
        assert re.search(rf"^{re.escape(stage)} +- +{number} +{number} \| +- +{number} +{number} +0/1$", out, re.M), stage
    assert re.search(r"ratio Uni6D / stock with the profiler on: wall \d+\.\d{3}, CPU \d+\.\d{3}", out)
    # the kernel's CPU time and the minor page faults of each stage, in a second table
    kernel_table = out.split("minor page faults:")[1]
    assert re.search(rf"^whole forward incl\. input +{number} +{number} +{number} \| +\d+ +\d+ +-?\d+$", kernel_table, re.M)
    assert re.search(rf"^  network_input +- +{number} +{number} \| +- +\d+ +\d+$", kernel_table, re.M)
    saved = json.loads((tmp_path / "profile.json").read_text())
    assert saved == json.loads(json.dumps(result)) and len(saved["top_ops"]) == 4
    stages = {row["stage"]: row for row in saved["stages"]}
    assert stages["RT head"]["stock_cpu_ms"] is None and stages["RT head"]["uni6d_cpu_ms"] > 0
    assert stages["RT head"]["stock_minor_faults"] is None and stages["RT head"]["uni6d_minor_faults"] >= 0
    for row in (stages["whole forward incl. input"], stages["FPN"]):
        assert 0 <= row["stock_sys_ms"] <= row["stock_cpu_ms"] + 1.0 and 0 <= row["uni6d_sys_ms"] <= row["uni6d_cpu_ms"] + 1.0
    whole = stages["whole forward incl. input"]
    assert whole["uni6d_cpu_ms"] >= stages["RoI heads (all)"]["uni6d_cpu_ms"] > 0


def test_bench_pose_prints_each_source_against_rt(capsys):
    import bench_pose

    bench_pose.main(["--size", "64x48", "--arch", "resnet18", "--repeats", "1", "--warmup", "0", "--detections", "3",
                     "--num-classes", "3", "--model-points", "32", "--threads", "1"])  # fmt: skip
    out = capsys.readouterr().out
    assert out.startswith("command: ") and "3 detections" in out
    for source in ("rt", "abc", "rt+icp", "abc+icp", "auto"):
        assert re.search(rf"^  {re.escape(source)} +\d+\.\d +\d+\.\d +-?\d+\.\d +\d\.\d{{3}}", out, re.MULTILINE), source
    assert "process CPU clock" in out


def test_bench_inference_rejects_cuda_without_a_gpu():
    import bench_inference
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(SystemExit):
        bench_inference.main(["--device", "cuda"])


def test_bench_train_prints_step_ratio(capsys):
    import bench_train

    bench_train.main(["--size", "64x48", "--batch", "1", "--arch", "resnet18", "--repeats", "1", "--warmup", "0", "--threads", "1"])
    out = capsys.readouterr().out
    assert "loss_rt" in out and "loss_abc" in out  # Uni6D trained with its pose targets
    assert re.search(r"ratio Uni6D / stock \(medians\): \d+\.\d{3}", out)


def test_bench_demo_step_prints_each_width_against_256(capsys):
    import bench_demo_step

    bench_demo_step.main(["--batches", "1", "--repeats", "1", "--warmup", "0", "--widths", "32", "--threads", "1"])
    out = capsys.readouterr().out
    assert re.search(r"fpn 256 +median +\d+\.\d ms/step .* ratio to fpn 256: 1\.000", out)
    assert re.search(r"fpn 32 +median +\d+\.\d ms/step .* ratio to fpn 256: \d+\.\d{3}", out)


@needs_ycbv
def test_ablation_caches_a_run_and_prints_the_tables(tmp_path, capsys):
    import ablation

    argv = ["--only", "rgbd+uv", "--steps", "1", "--train-images", "2", "--test-images", "1", "--size", "64x48", "--threads", "1",
            "--work-dir", str(tmp_path / "work"), "--results-dir", str(tmp_path / "results")]
    ablation.main(argv)
    out = capsys.readouterr().out
    result = json.loads((tmp_path / "results" / "rgbd+uv.json").read_text())
    assert result["run"]["channels"] == "rgbd+uv" and result["settings"]["steps"] == 1
    assert {"add_s_auc", "add_or_add_s_auc", "translation_error_m"} <= set(result["metrics"])
    assert "Table 1: input channels" in out and "Table 2: spatial augmentation" in out
    assert re.search(r"\| rgbd\+uv \| \d+\.\d \|", out)
    assert "| rgbd | pending |" in out

    # a second call finds the cached result and trains nothing
    ablation.main(argv)
    out = capsys.readouterr().out
    assert "runs this call: []" in out


def test_ablation_table_only_needs_no_data(tmp_path, capsys):
    import ablation

    ablation.main(["--table-only", "--results-dir", str(tmp_path)])
    out = capsys.readouterr().out
    assert out.count("pending") >= len(ablation.RUNS)


def test_gpu_check_dry_run(tmp_path):
    completed = subprocess.run(
        ["bash", str(BENCHMARKS / "gpu_check.sh"), "--dry-run", "--minutes", "5", str(tmp_path / "check")],
        cwd=REPO, capture_output=True, text=True, timeout=600,  # five Python processes on a shared CPU
    )
    assert completed.returncode == 0, completed.stderr[-3000:]
    out = completed.stdout
    assert "ADD-S AUC" in out and "5 minutes" in out and re.search(r"budget \d+ s: 0\.00 minutes of training", out)
    for variant in ("fp32", "amp", "channels_last", "amp+channels_last"):
        timing = (tmp_path / "check" / f"inference_{variant}.txt").read_text()
        assert "ratio Uni6D / stock" in timing and "paper (Uni6D, CVPR 2022, its GPU): 39 ms" in timing
        assert f"amp={'amp' in variant}, channels_last={'channels_last' in variant}" in timing
        assert re.search(rf"^{re.escape(variant)}: ratio Uni6D .* paper", out, re.M)
    record = json.loads((tmp_path / "check" / "results.json").read_text())
    assert record["steps"] >= 1 and "add_s_auc" in record["summary"]


def test_bench_bop_metrics_prints_the_scoring_time(capsys):
    import bench_bop_metrics

    bench_bop_metrics.main(["--num-images", "2", "--size", "96x72", "--detections", "4", "--objects", "procedural",
                            "--workers", "1", "--gen-workers", "1"])  # fmt: skip
    out = capsys.readouterr().out
    assert out.startswith("command: ") and "load average at start:" in out
    assert "split: 2 images 96x72" in out and "8 detections" in out and "AR_VSD" in out
    assert re.search(r"1 scoring process\(es\): \d+\.\d s in all .* CPU time \d+\.\d s; load average after: ", out)


def test_gpu_check_refuses_a_bad_minutes_value(tmp_path):
    completed = subprocess.run(["bash", str(BENCHMARKS / "gpu_check.sh"), "--dry-run", "--minutes", "five"],
                               cwd=REPO, capture_output=True, text=True, timeout=60)
    assert completed.returncode == 2 and "--minutes needs a number" in completed.stderr


def test_bench_memory_reports_both_modes(capsys):
    import bench_memory

    bench_memory.main(["--size", "64x48", "--arch", "resnet18", "--batch", "1", "--calls", "1"])
    out = capsys.readouterr().out
    assert "peak RSS (VmHWM) during the calls minus RSS (VmRSS) before them" in out
    for mode in ("inference", "training"):
        assert re.search(rf"^{mode} +\d+\.\d +\d+\.\d +\d\.\d{{3}}", out, re.M), out


REAL_VIDEO = REPO.parent / "shared" / "data" / "ycbv" / "real_video"
needs_real_video = pytest.mark.skipif(not REAL_VIDEO.is_dir(), reason=f"reference data {REAL_VIDEO} is not present")


@needs_real_video
def test_fit_sensor_model_prints_the_fit_and_the_distances(tmp_path, capsys):
    import fit_sensor_model

    png = tmp_path / "sensor.png"
    fit_sensor_model.main(["--frames-per-video", "2", "--png", str(png)])
    out = capsys.readouterr().out
    assert out.startswith("command: ") and "fitted on 2 frames:" in out
    for name in ("DepthNoise()", "fitted"):
        assert re.search(rf"^{re.escape(name)} +\d+\.\d\d mm +\d+\.\d\d mm +\d+\.\d pt +\d+\.\d pt", out, re.MULTILINE), name
    assert "missing rate (%) by px from the edge" in out
    image = __import__("cv2").imread(str(png))
    assert image is not None and image.shape[1] > 600


@needs_real_video
def test_synth_realism_prints_time_and_occlusion(capsys):
    import synth_realism

    synth_realism.main(["--images", "1", "--texture-size", "64"])
    out = capsys.readouterr().out
    assert out.startswith("command: ")
    for name in ("real", "realistic", "plain"):
        assert re.search(rf"^{name} .*\d\.\d\d \d\.\d\d \d\.\d\d \(\d\.\d\d\), \d+ instances", out, re.MULTILINE), name


@needs_real_video
def test_bench_refine_real_prints_every_start_and_method(capsys, tmp_path):
    import bench_refine_real

    bench_refine_real.main(["--every", "20", "--trials", "1", "--threads", "1", "--json", str(tmp_path / "rows.json")])
    out = capsys.readouterr().out
    assert out.startswith("command: ") and "share under 1 cm per object:" in out
    for start in ("0° / 0 cm", "10° / 2 cm", "20° / 5 cm"):
        for method in ("refine_on_depth", "without retry", "grid path", "naive ICP"):
            assert re.search(rf"^\| {start} \| {method} \| \d+\.\d\d cm \| \d+ % \| \d+ % \| \d+\.\d \|$", out, re.M), (start, method)
    # the same rows as data
    rows = json.loads((tmp_path / "rows.json").read_text())["rows"]
    assert len(rows) == 12 and {r["method"] for r in rows} == {"refine_on_depth", "without retry", "grid path", "naive ICP"}
    first = rows[0]
    assert f"| 0° / 0 cm | {first['method']} | {first['median_cm']:.2f} cm | {100 * first['under_1cm']:.0f} % |" in out
