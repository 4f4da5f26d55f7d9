"""The depth sensor model's statistics, seeded: noise, quantisation, edge and grazing dropouts, holes, misalignment."""

import numpy as np
import pytest

from uni6d_tv.synth.sensor import DepthNoise

QUIET = dict(sigma_base=0.0, sigma_quadratic=0.0, edge_dropout=0.0, random_dropout=0.0)


def _K(focal: float, width: int, height: int) -> np.ndarray:
    return np.array([[focal, 0.0, (width - 1) / 2], [0.0, focal, (height - 1) / 2], [0.0, 0.0, 1.0]])


def test_noise_grows_with_depth_as_modelled():
    model = DepthNoise(sigma_base=0.001, sigma_quadratic=0.004, edge_dropout=0.0, random_dropout=0.0)
    for z in (0.5, 1.2):
        clean = np.full((300, 300), z, dtype=np.float32)
        error = model.apply(clean, np.random.default_rng(0)) - clean
        expected = 0.001 + 0.004 * (z - 0.4) ** 2
        assert error.std() == pytest.approx(expected, rel=0.02)
        assert abs(error.mean()) < 4 * expected / 300


def test_quantisation_to_the_depth_step():
    clean = np.linspace(0.5, 0.7, 200 * 200, dtype=np.float32).reshape(200, 200)
    out = DepthNoise(**QUIET, depth_step=0.001).apply(clean, np.random.default_rng(1))
    steps = out / 0.001
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)
    # rounding a smooth ramp: a uniform error of +-half a step
    assert (out - clean).std() == pytest.approx(0.001 / np.sqrt(12), rel=0.05)


def test_edge_dropouts_fall_off_across_the_jump():
    height, width, jump_column = 400, 80, 40
    clean = np.full((height, width), 0.6, dtype=np.float32)
    clean[:, jump_column:] = 0.9
    model = DepthNoise(**{**QUIET, "edge_dropout": 0.5}, edge_width=3.0)
    rates = np.mean([model.apply(clean, np.random.default_rng(s)) == 0 for s in range(5)], axis=(0, 1))
    # the columns either side of the jump are its edge pixels, at distance 0
    distance = np.concatenate((np.arange(jump_column - 1, -1, -1), np.arange(width - jump_column)))
    expected = 0.5 * np.exp(-0.5 * (distance / 3.0) ** 2)
    np.testing.assert_allclose(rates, expected, atol=0.04)
    # without a width, only the edge pixels drop (the model before the band existed)
    narrow = np.mean(DepthNoise(**{**QUIET, "edge_dropout": 0.5}).apply(clean, np.random.default_rng(0)) == 0, axis=0)
    assert narrow[[jump_column - 1, jump_column]] == pytest.approx([0.5, 0.5], abs=0.06)
    assert narrow[: jump_column - 1].max() == 0 and narrow[jump_column + 1 :].max() == 0


@pytest.mark.parametrize("cosine", [0.15, 0.3, 0.9])
def test_grazing_dropouts_grow_as_the_view_flattens(cosine):
    width = height = 120
    K = _K(3000.0, width, height)  # a narrow view: every ray meets the plane at nearly one angle
    normal = np.array([np.sqrt(1 - cosine**2), 0.0, -cosine])
    vs, us = np.mgrid[0:height, 0:width]
    rays = np.stack(((us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us, dtype=float)), axis=-1)
    clean = (normal @ np.array([0, 0, 1.0]) / (rays @ normal)).astype(np.float32)  # the plane through (0, 0, 1)
    model = DepthNoise(**QUIET, grazing_cos=0.45, grazing_dropout=0.6)
    dropped = model.apply(clean, np.random.default_rng(2), K)[2:-2, 2:-2] == 0
    assert dropped.mean() == pytest.approx(0.6 * max(0.0, 1 - cosine / 0.45), abs=0.025)
    with pytest.raises(ValueError, match="intrinsics K"):
        model.apply(clean, np.random.default_rng(2))


def test_holes_cover_their_fraction_in_blobs():
    import cv2

    clean = np.full((240, 320), 0.8, dtype=np.float32)
    out = DepthNoise(**QUIET, hole_fraction=0.05, hole_size=6.0).apply(clean, np.random.default_rng(3))
    holes = out == 0
    assert holes.mean() == pytest.approx(0.05, abs=0.002)
    count, _, stats, _ = cv2.connectedComponentsWithStats(holes.astype(np.uint8), connectivity=8)
    assert np.median(stats[1:, cv2.CC_STAT_AREA]) > 6  # blobs, not scattered pixels


def test_misalignment_shifts_the_depth_image_by_whole_pixels_within_its_radius():
    height, width, radius = 60, 80, 3.0
    clean = (0.5 + 0.0005 * np.add.outer(np.arange(height) * 1.7, np.arange(width))).astype(np.float32)
    model = DepthNoise(**QUIET, misalignment=radius)
    shifts = set()
    for seed in range(12):
        out = model.apply(clean, np.random.default_rng(seed))
        found = [(du, dv) for du in range(-3, 4) for dv in range(-3, 4)
                 if np.array_equal(out[5:-5, 5:-5], clean[5 - dv : height - 5 - dv, 5 - du : width - 5 - du])]  # fmt: skip
        assert len(found) == 1 and np.hypot(*found[0]) <= radius + 0.5
        shifts.add(found[0])
    assert len(shifts) > 3


def test_same_seed_same_depth_and_the_settings_record():
    clean = np.full((50, 60), 0.7, dtype=np.float32)
    clean[:, 30:] = 1.0
    model = DepthNoise.structured_light()
    K = _K(500.0, 60, 50)
    np.testing.assert_array_equal(model.apply(clean, np.random.default_rng(4), K), model.apply(clean, np.random.default_rng(4), K))
    assert set(DepthNoise().settings()) == {"sigma_base", "sigma_quadratic", "edge_threshold", "edge_dropout",
                                             "random_dropout", "max_depth"}  # fmt: skip
    assert {"edge_width", "grazing_cos", "hole_size", "depth_step", "misalignment"} <= set(model.settings())


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"edge_dropout": 1.5}, "edge_dropout must be a probability"),
        ({"sigma_base": -0.001}, "sigma_base must be non-negative"),
        ({"grazing_dropout": 0.5}, "needs a positive grazing_cos"),
        ({"hole_size": 0.5}, "hole_size at least 1 pixel"),
    ],
)
def test_bad_parameters_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DepthNoise(**kwargs)
    with pytest.raises(ValueError, match=r"\[H, W\]"):
        DepthNoise().apply(np.zeros((2, 3, 4)), np.random.default_rng(0))
