"""The realism elements the real-frames demo can take away, and the ablation script over them."""

import json
import sys
from dataclasses import replace
from pathlib import Path

import pytest

from test_demo_real_frames import TINY, _make_root
from uni6d_tv.demo import DemoData, DemoSettings
from uni6d_tv.synth.objects import load_models_dir
from uni6d_tv.synth.realism import Realism
from uni6d_tv.synth.sensor import DEPTH_SENSORS, DepthNoise

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.fixture(scope="module")
def ycbv_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("YCB_Video_Dataset")
    _make_root(root)
    return root


def test_the_real_frames_demo_has_every_realism_element_and_the_plain_demo_none():
    real, full = DemoSettings.real().data, DemoSettings.full().data
    assert real.realism == Realism() and real.depth_sensor == "structured_light" and real.own_appearance
    assert real.background == "surfaces"
    assert full.realism is None and full.depth_sensor == "simple"
    assert DepthNoise.preset("simple") == DepthNoise()  # what the plain demo always rendered


def test_settings_with_realism_survive_json():
    settings = DemoSettings.real()
    settings = replace(settings, data=replace(settings.data, realism=replace(settings.data.realism, distractors=(0, 0))))
    again = DemoSettings.from_dict(json.loads(json.dumps(settings.to_dict())), base=DemoSettings.full())
    assert again == settings and again.data.realism.distractors == (0, 0)


@pytest.mark.parametrize(
    "field, value, error, message",
    [
        ("depth_sensor", "kinect", ValueError, "depth_sensor must be one of"),
        ("realism", "on", TypeError, "realism must be a Realism"),
        ("own_appearance", 1, TypeError, "own_appearance must be True or False"),
    ],
)
def test_bad_realism_settings_are_named(field, value, error, message):
    with pytest.raises(error, match=message):
        DemoData(**{field: value})


def test_depth_sensor_presets():
    assert set(DEPTH_SENSORS) == {"structured_light", "simple", "none"}
    assert DepthNoise.preset("structured_light") == DepthNoise.structured_light()
    assert DepthNoise.preset("none").sigma_base == 0.0
    with pytest.raises(ValueError, match="depth sensor must be one of"):
        DepthNoise.preset("tof")


def test_own_appearance_false_paints_meshes_that_bring_their_own(ycbv_root):
    own = load_models_dir(ycbv_root / "models", texture="gradient")
    painted = load_models_dir(ycbv_root / "models", texture="gradient", own_appearance=False)
    assert {obj.appearance.kind for obj in own} == {"vertex"}
    assert "vertex" not in {obj.appearance.kind for obj in painted}
    assert [obj.obj_id for obj in own] == [obj.obj_id for obj in painted]


def test_each_variant_takes_away_its_element_only():
    import sim_to_real_ablation as ablation

    base = DemoSettings.real()
    changed = {}
    for variant in ablation.VARIANTS:
        data = ablation.variant_settings(base, variant).data
        diff = {name for name in ("own_appearance", "depth_sensor", "background") if getattr(data, name) != getattr(base.data, name)}
        if data.realism != base.data.realism:
            diff |= {f"realism.{f}" for f in ("distractors", "stable_poses") if getattr(data.realism, f) != getattr(base.data.realism, f)}
        changed[variant] = diff
    assert changed == {
        "all": set(),
        "painted": {"own_appearance"},
        "simple_depth": {"depth_sensor"},
        "plain_background": {"background"},
        "no_distractors": {"realism.distractors"},
        "box_faces": {"realism.stable_poses"},
    }
    with pytest.raises(ValueError, match="base settings have none"):
        ablation.variant_settings(replace(base, data=replace(base.data, realism=None)), "box_faces")


def test_the_ablation_runs_caches_adopts_and_prints_its_table(ycbv_root, tmp_path, capsys):
    import sim_to_real_ablation as ablation

    results, work = tmp_path / "results", tmp_path / "work"
    common = ["--real-frames", str(ycbv_root), "--settings", json.dumps(TINY), "--results-dir", str(results),
              "--work-dir", str(work), "--threads", "1"]  # fmt: skip
    ablation.main(common + ["--only", "all", "--only", "box_faces"])
    out = capsys.readouterr().out
    assert "running all" in out and "running box_faces" in out
    assert sorted(p.name for p in results.iterdir()) == ["all_seed0.json", "box_faces_seed0.json"]
    record = json.loads((results / "box_faces_seed0.json").read_text())
    assert record["settings"]["data"]["realism"]["stable_poses"] is False and record["frames"] == 2
    assert 0.0 <= record["real"]["sources"]["abc+icp"]["add_s_auc"] <= 100.0
    assert "| the stable resting poses (bounding-box faces instead) | 0 |" in out and "| nothing | 0 |" in out

    ablation.main(common + ["--only", "all", "--only", "box_faces"])  # cached: nothing runs again
    assert "running" not in capsys.readouterr().out

    # a finished demo of the variant's settings stands for its run; of other settings it is refused
    (results / "all_seed0.json").unlink()
    ablation.main(common + ["--table-only", "--adopt", f"all={work / 'all_seed0'}"])
    assert "adopted" in capsys.readouterr().out and (results / "all_seed0.json").is_file()
    with pytest.raises(ValueError, match="other settings than variant 'painted'"):
        ablation.main(common + ["--table-only", "--adopt", f"painted={work / 'all_seed0'}"])
