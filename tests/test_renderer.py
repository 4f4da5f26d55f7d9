"""RaycastRenderer against independent ray queries (trimesh's mesh.ray, brute force) and its depth / object-coordinate identity."""

import sys

import numpy as np
import pytest
import trimesh

from uni6d_tv import renderer as renderer_module
from uni6d_tv.renderer import RaycastRenderer, pixel_rays

WIDTH, HEIGHT = 96, 72
K = np.array([[90.0, 0.0, 47.3], [0.0, 92.0, 35.8], [0.0, 0.0, 1.0]])


def _meshes():
    box = trimesh.creation.box(extents=(0.08, 0.05, 0.12))
    cylinder = trimesh.creation.cylinder(radius=0.035, height=0.1, sections=24)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.04)
    return {3: box, 7: cylinder, 11: sphere}


def _rotation(axis, angle):
    return trimesh.transformations.rotation_matrix(angle, axis)[:3, :3]


def _scene():
    """Three objects, the sphere partly behind the box, so occlusion is exercised."""
    obj_ids = [3, 7, 11]
    rotations = np.stack(
        [_rotation([1, 2, 0.5], 0.7), _rotation([0, 1, 0], 1.1), _rotation([1, 0, 0], -0.4)]
    )
    translations = np.array([[-0.02, 0.0, 0.45], [0.09, 0.04, 0.5], [0.01, -0.02, 0.55]])
    return obj_ids, rotations, translations


@pytest.fixture(params=["default", "trimesh"])
def renderer(request, monkeypatch):
    if request.param == "trimesh":
        pytest.importorskip("rtree", reason="trimesh's own ray engine (the no-embreex fallback) needs rtree")
        monkeypatch.setattr(renderer_module, "rtcore_scene", None)
    return RaycastRenderer(_meshes())


def _moller_trumbore(triangles, directions):
    """Brute-force first-hit distances of rays from the origin against every triangle."""
    p0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    pvec = np.cross(directions[:, None], e2[None])
    det = (e1[None] * pvec).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        tvec = -p0[None]
        b1 = (tvec * pvec).sum(-1) * inv
        qvec = np.cross(tvec, e1[None])
        b2 = (directions[:, None] * qvec).sum(-1) * inv
        s = (e2[None] * qvec).sum(-1) * inv
    ok = (np.abs(det) > 1e-15) & (b1 >= 0) & (b2 >= 0) & (b1 + b2 <= 1) & (s > 0)
    return np.where(ok, s, np.inf).min(axis=1)


def _reference_hits(meshes, obj_ids, rotations, translations, us, vs, engine):
    """First hit per pixel with every mesh moved into the camera frame, by trimesh's
    ``mesh.ray`` or by brute force."""
    directions = pixel_rays(K, us, vs)
    best = np.full(len(us), np.inf)
    best_index = np.full(len(us), -1)
    best_point = np.zeros((len(us), 3))
    for index, (obj_id, R, t) in enumerate(zip(obj_ids, rotations, translations)):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, t
        mesh = meshes[obj_id].copy()
        mesh.apply_transform(pose)
        if engine == "mesh.ray":
            location, ray, _ = mesh.ray.intersects_location(np.zeros_like(directions), directions, multiple_hits=False)
        else:
            s = _moller_trumbore(mesh.triangles, directions)
            ray = np.flatnonzero(np.isfinite(s))
            location = directions[ray] * s[ray, None]
        nearer = location[:, 2] < best[ray]
        best[ray[nearer]] = location[nearer, 2]
        best_index[ray[nearer]] = index
        best_point[ray[nearer]] = (location[nearer] - t) @ R  # back to the object frame
    best[~np.isfinite(best)] = 0
    return best, best_index, best_point


@pytest.mark.parametrize("engine", ["mesh.ray", "brute force"])
def test_matches_reference(renderer, engine):
    meshes = _meshes()
    obj_ids, rotations, translations = _scene()
    out = renderer.render(obj_ids, rotations, translations, K, WIDTH, HEIGHT)
    assert out.depth.shape == (HEIGHT, WIDTH) and out.depth.dtype == np.float32
    assert out.instance.dtype == np.int16 and out.obj_coords.shape == (HEIGHT, WIDTH, 3)
    assert set(np.unique(out.instance)) == {-1, 0, 1, 2}
    # occlusion: the sphere's full silhouette is larger than what is visible of it
    assert out.silhouettes[2].sum() > (out.instance == 2).sum() > 0

    rng = np.random.default_rng(0)
    hit_v, hit_u = np.nonzero(out.instance >= 0)
    pick = rng.choice(len(hit_u), 40, replace=False)
    us = np.concatenate([hit_u[pick], rng.integers(0, WIDTH, 20)])
    vs = np.concatenate([hit_v[pick], rng.integers(0, HEIGHT, 20)])
    depth, index, point = _reference_hits(meshes, obj_ids, rotations, translations, us, vs, engine)
    np.testing.assert_array_equal(out.instance[vs, us], index)
    np.testing.assert_allclose(out.depth[vs, us], depth, atol=1e-5)
    np.testing.assert_allclose(out.obj_coords[vs, us], point, atol=1e-5)


def test_obj_coords_reproject_to_depth(renderer):
    obj_ids, rotations, translations = _scene()
    out = renderer.render(obj_ids, rotations, translations, K, WIDTH, HEIGHT)
    v, u = np.nonzero(out.instance >= 0)
    index = out.instance[v, u]
    camera_points = np.einsum("nij,nj->ni", rotations[index], out.obj_coords[v, u]) + translations[index]
    backprojected = pixel_rays(K, u, v) * out.depth[v, u, None]
    np.testing.assert_allclose(camera_points, backprojected, atol=1e-4)
    # the hit points lie on their faces and the normals face the camera
    np.testing.assert_allclose(out.barycentrics[v, u].sum(axis=1), 1.0, atol=1e-5)
    assert (out.barycentrics[v, u] > -1e-4).all()
    assert ((out.normals[v, u] * backprojected).sum(axis=1) <= 1e-9).all()
    background = out.instance < 0
    assert (out.depth[background] == 0).all() and (out.obj_coords[background] == 0).all()


def test_object_behind_camera_and_empty_scene(renderer):
    out = renderer.render([3], np.eye(3)[None], np.array([[0.0, 0.0, -1.0]]), K, WIDTH, HEIGHT)
    assert (out.instance == -1).all() and (out.depth == 0).all()
    out = renderer.render([], np.zeros((0, 3, 3)), np.zeros((0, 3)), K, WIDTH, HEIGHT)
    assert out.silhouettes.shape == (0, HEIGHT, WIDTH) and (out.depth == 0).all()


def test_missing_ray_caster_is_reported(monkeypatch):
    monkeypatch.setattr(renderer_module, "rtcore_scene", None)
    monkeypatch.setitem(sys.modules, "rtree", None)
    with pytest.raises(ImportError, match="embreex"):
        RaycastRenderer(_meshes())


def test_bad_input_is_reported():
    r = RaycastRenderer(_meshes())
    with pytest.raises(ValueError, match="unknown object ids"):
        r.render([5], np.eye(3)[None], np.zeros((1, 3)), K, WIDTH, HEIGHT)
    with pytest.raises(ValueError, match="rotations"):
        r.render([3, 7], np.eye(3)[None], np.zeros((1, 3)), K, WIDTH, HEIGHT)
    with pytest.raises(ValueError, match="positive integers"):
        r.render([3], np.eye(3)[None], np.zeros((1, 3)), K, 0, HEIGHT)
    with pytest.raises(ValueError, match="non-empty"):
        RaycastRenderer({})
