"""``uni6d synth`` in-process: a tiny run, and clear errors for bad input."""

import json

import pytest

from uni6d_tv.cli import main


def test_synth_command_writes_a_dataset(tmp_path, capsys):
    out = tmp_path / "data"
    argv = ["synth", "--out", str(out), "--num-images", "2", "--size", "48x36", "--seed", "4", "--workers", "1",
            "--obj-ids", "2", "5", "--objects-per-image", "1", "2", "--split", "train_mine", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    assert "wrote 2 images" in capsys.readouterr().out
    gt = json.loads((out / "train_mine" / "000000" / "scene_gt.json").read_text())
    assert sorted(gt) == ["0", "1"]
    assert {a["obj_id"] for annotations in gt.values() for a in annotations} <= {2, 5}
    assert sorted(json.loads((out / "models" / "models_info.json").read_text()), key=int) == ["2", "5"]
    info = json.loads((out / "synth_info.json").read_text())
    assert (info["width"], info["height"], info["seed"]) == (48, 36, 4)


def test_synth_texture_changes_the_colours_only(tmp_path, capsys):
    """``--texture gradient`` paints the same scenes (same depth, same poses) another way."""
    files = {}
    for texture in ("pattern", "gradient"):
        out = tmp_path / texture
        argv = ["synth", "--out", str(out), "--num-images", "1", "--size", "48x36", "--workers", "1",
                "--obj-ids", "2", "--objects-per-image", "1", "1", "--texture", texture, "--no-progress"]  # fmt: skip
        assert main(argv) == 0
        scene = out / "train_synt" / "000000"
        files[texture] = {name: (scene / name / "000000.png").read_bytes() for name in ("rgb", "depth")}
        files[texture]["gt"] = (scene / "scene_gt.json").read_text()
    assert files["pattern"]["depth"] == files["gradient"]["depth"]
    assert files["pattern"]["gt"] == files["gradient"]["gt"]
    assert files["pattern"]["rgb"] != files["gradient"]["rgb"]


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--size", "64by48"], "WIDTHxHEIGHT"),
        (["--size", "4x4"], "at least 8x8"),
        (["--size", "64x48", "--num-images", "0"], "positive integer"),
        (["--size", "64x48", "--models", "{missing}"], "does not exist"),
        (["--size", "64x48", "--models", "{empty}"], "no meshes found"),
        (["--size", "64x48", "--obj-ids", "99"], "not built in"),
        (["--size", "64x48", "--texture", "stripes"], "texture must be one of ['pattern', 'gradient']"),
    ],
)
def test_synth_bad_input(tmp_path, capsys, extra, message):
    (tmp_path / "empty").mkdir()
    extra = [x.format(missing=tmp_path / "missing", empty=tmp_path / "empty") for x in extra]
    argv = ["synth", "--out", str(tmp_path / "out"), "--num-images", "1", "--workers", "1", *extra]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "out" / "train_synt").exists()


def _synth(out, split, *extra):
    argv = ["synth", "--out", str(out), "--num-images", "1", "--size", "48x36", "--workers", "1", "--split", split,
            "--objects-per-image", "1", "1", "--no-progress", *extra]  # fmt: skip
    return main(argv)


def test_a_second_split_with_other_objects_keeps_the_first_loadable(tmp_path, capsys):
    from uni6d_tv.datasets import BOPDataset

    out = tmp_path / "data"
    assert _synth(out, "train_a", "--obj-ids", "2") == 0
    ply = (out / "models" / "obj_000002.ply").read_bytes()
    assert _synth(out, "train_b", "--obj-ids", "5") == 0
    assert sorted(json.loads((out / "models" / "models_info.json").read_text()), key=int) == ["2", "5"]
    assert (out / "models" / "obj_000002.ply").read_bytes() == ply
    for split, obj_id in (("train_a", 2), ("train_b", 5)):
        dataset = BOPDataset(out, split)
        assert int(dataset[0][1]["labels"][0]) == obj_id
    # the same object again is the same model: accepted, the file untouched
    assert _synth(out, "train_c", "--obj-ids", "2", "--texture", "gradient") == 0
    assert (out / "models" / "obj_000002.ply").read_bytes() == ply
    # --overwrite of one split keeps the other splits' models
    assert _synth(out, "train_b", "--obj-ids", "5", "--overwrite") == 0
    assert sorted(json.loads((out / "models" / "models_info.json").read_text()), key=int) == ["2", "5"]
    assert int(BOPDataset(out, "train_a")[0][1]["labels"][0]) == 2


def test_a_split_whose_object_differs_from_the_datasets_model_is_refused(tmp_path, capsys):
    import dataclasses

    import trimesh

    from uni6d_tv.synth import generate_dataset
    from uni6d_tv.synth.objects import default_objects

    out = tmp_path / "data"
    assert _synth(out, "train_a", "--obj-ids", "2") == 0
    models = {p.name: p.read_bytes() for p in (out / "models").iterdir()}
    (obj,) = [o for o in default_objects() if o.obj_id == 2]
    other = dataclasses.replace(obj, mesh=trimesh.Trimesh(obj.mesh.vertices * 1.5, obj.mesh.faces, process=False))
    with pytest.raises(ValueError, match=r"object 2 .* differs from the model .*obj_000002\.ply"):
        generate_dataset(out, num_images=1, size=(48, 36), objects=[other], workers=1, split="train_b", progress=False)
    assert {p.name: p.read_bytes() for p in (out / "models").iterdir()} == models  # nothing changed
    assert not (out / "train_b").exists()
