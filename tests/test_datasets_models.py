"""Object models: diameters, deterministic surface points, symmetry flags, stacking by label."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from uni6d_tv.datasets import (
    BOP_YCBV_SYMMETRIC_IDS,
    YCBV_CLASSES,
    ObjectModel,
    ObjectModelSet,
    load_bop_models,
    load_ycbv_models,
    point_set_diameter,
    sample_surface_points,
)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"reference data {DATA} is absent")


def _brute_force_diameter(points):
    points = np.asarray(points, dtype=np.float64)
    return max(np.linalg.norm(points[i] - points, axis=1).max() for i in range(len(points)))


@settings(max_examples=30, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(2, 60), st.just(3)), elements=st.floats(-1, 1, width=32)),
    st.booleans(),
)
def test_point_set_diameter_matches_brute_force(points, flat):
    if flat:  # coplanar sets make qhull refuse: the fallback must still be exact
        points = points.copy()
        points[:, 2] = 0.0
    assert point_set_diameter(points) == pytest.approx(_brute_force_diameter(points), rel=1e-12, abs=1e-12)


def test_mesh_diameter_matches_brute_force_on_its_vertices():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    rng = np.random.default_rng(0)
    mesh.vertices = mesh.vertices * rng.uniform(0.5, 1.5, size=3) + rng.normal(scale=0.003, size=mesh.vertices.shape)
    model = ObjectModel.from_mesh(4, mesh, num_points=256)
    sampled = mesh.vertices[rng.choice(len(mesh.vertices), 400, replace=False)]
    assert model.diameter == pytest.approx(_brute_force_diameter(mesh.vertices), rel=1e-12)
    assert model.diameter >= _brute_force_diameter(sampled)  # a subset never reaches farther
    assert model.name == "obj_000004" and model.points.shape == (256, 3) and model.eval_points.shape == mesh.vertices.shape


def test_surface_points_are_deterministic_and_on_the_surface():
    mesh = trimesh.creation.box(extents=(0.1, 0.06, 0.02))
    a, b, c = (sample_surface_points(mesh, 500, seed=s) for s in (3, 3, 4))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    on_a_face = np.isclose(np.abs(a), [0.05, 0.03, 0.01], atol=1e-7).any(axis=1)
    inside = (np.abs(a) <= np.array([0.05, 0.03, 0.01]) + 1e-7).all(axis=1)
    assert on_a_face.all() and inside.all()
    # area-weighted: the two large faces hold most samples
    assert (np.abs(np.abs(a[:, 2]) - 0.01) < 1e-9).mean() > 0.5


def test_object_points_stacked_by_label():
    models = ObjectModelSet.from_meshes(
        {7: trimesh.creation.box(extents=(0.1, 0.1, 0.1)), 9: trimesh.creation.icosphere(radius=0.02)},
        names={7: "cube"},
        symmetric_ids=[9],
        num_points=64,
    )
    assert models.names == {7: "cube", 9: "obj_000009"} and models.symmetric_ids == (9,)
    stacked = models.object_points({7: 2, 9: 1})
    assert stacked.shape == (3, 64, 3) and not stacked[0].any()
    assert torch.equal(stacked[2], models[7].points) and torch.equal(stacked[1], models[9].points)
    assert models.object_points(num_points=16).shape == (10, 16, 3)
    with pytest.raises(ValueError, match="labels start at 1"):
        models.object_points({7: 0})
    with pytest.raises(KeyError, match=r"object id 3 has no model"):
        models[3]
    with pytest.raises(ValueError, match="duplicate object id 7"):
        ObjectModelSet([models[7], models[7]])


def test_bop_symmetry_flags_and_millimetres(tmp_path):
    # the box's centre sits 2.5 mm along x, so its half-turn about z moves points by 5 mm in x
    box = trimesh.creation.box(extents=(40.0, 30.0, 20.0), transform=trimesh.transformations.translation_matrix((2.5, 0, 0)))
    meshes = {1: box, 2: trimesh.creation.cylinder(radius=15.0, height=50.0)}
    info = {}
    for obj_id, mesh in meshes.items():
        mesh.export(tmp_path / f"obj_{obj_id:06d}.ply")
        info[str(obj_id)] = {"diameter": _brute_force_diameter(mesh.vertices)}
    info["1"]["symmetries_discrete"] = [[-1, 0, 0, 5.0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]
    info["2"]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 10.0]}]
    info["3"] = {"diameter": 10.0}
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    models = load_bop_models(tmp_path, obj_ids=[1, 2], num_points=32)
    assert models.symmetric_ids == (1, 2)
    assert models[1].diameter == pytest.approx(_brute_force_diameter(meshes[1].vertices) / 1000)
    assert models[1].symmetries_discrete.shape == (1, 4, 4) and models[1].symmetries_discrete[0, 0, 3] == pytest.approx(0.005)
    assert models[2].symmetries_continuous == (((0.0, 0.0, 1.0), (0.0, 0.0, 0.01)),)
    assert np.abs(models[1].mesh.extents - [0.04, 0.03, 0.02]).max() < 1e-9
    assert models[1].points.abs().max() <= 0.0225 + 1e-6
    with pytest.raises(FileNotFoundError, match=r"obj_000003\.ply"):
        load_bop_models(tmp_path)
    info.pop("3")
    info["2"]["diameter"] = "wide"
    (tmp_path / "models_info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"object 2 in .*models_info\.json: needs a numeric 'diameter'"):
        load_bop_models(tmp_path)


@needs_data
def test_lmo_models_info_agrees_with_the_meshes():
    models = load_bop_models(DATA / "lmo" / "models_eval", num_points=128)
    assert sorted(models) == [1, 5, 6, 8, 9, 10, 11, 12]
    assert models.symmetric_ids == (10, 11)  # eggbox and glue
    for model in models.values():
        assert point_set_diameter(model.mesh.vertices) == pytest.approx(model.diameter, rel=2e-3)
        assert 0.05 < model.diameter < 0.3  # millimetres became metres


def test_ycbv_symmetric_set_is_configurable(tmp_path):
    rng = np.random.default_rng(1)
    for name in YCBV_CLASSES:
        (tmp_path / name).mkdir()
        np.savetxt(tmp_path / name / "points.xyz", rng.normal(scale=0.03, size=(50, 3)))
    default = load_ycbv_models(tmp_path, num_points=20)
    assert default.symmetric_ids == (13, 16, 19, 20, 21)
    assert [default[i].name for i in default.symmetric_ids] == [
        "024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
    ]  # fmt: skip
    assert load_ycbv_models(tmp_path, symmetric_ids=BOP_YCBV_SYMMETRIC_IDS, num_points=20).symmetric_ids == (1, 13, 14, 16, 18, 19, 20, 21)
    points = np.loadtxt(tmp_path / "024_bowl" / "points.xyz")
    assert default[13].diameter == pytest.approx(_brute_force_diameter(points))
    assert torch.equal(default[13].eval_points, torch.as_tensor(points, dtype=torch.float32))
    (tmp_path / "061_foam_brick" / "points.xyz").write_text("0.1 0.2\n")
    with pytest.raises(ValueError, match=r"061_foam_brick/points\.xyz"):
        load_ycbv_models(tmp_path)


@needs_data
def test_ycbv_models_from_the_reference_data():
    models = load_ycbv_models(DATA / "ycbv" / "models", meshes=False, num_points=100)
    assert len(models) == 21 and models.symmetric_ids == (13, 16, 19, 20, 21)
    assert all(m.eval_points.shape == (2621, 3) and m.mesh is None for m in models.values())
    assert 0.08 < min(models.diameters.values()) and max(models.diameters.values()) < 0.3
