"""The BOP score gives the numbers it gave before ``metrics/bop.py`` was split by role.

The expected values below were computed by the code before the split (``uni6d_tv.metrics.bop``
as one module, main at commit e306218) on exactly this case, by running the case with that
code on ``PYTHONPATH`` and printing ``BopScores.as_json()`` and the three errors. The case
covers what the split moved between modules: VSD, MSSD and MSPD with a continuous and a
discrete symmetry, two cameras, two instances of one object matched greedily, ``inst_count``
capping the estimates, a faint instance, a test-target list, MSSD's shortcut for an estimate
a diameter away, and an estimate of an image that is not scored.
"""

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import trimesh

from uni6d_tv.datasets import ObjectModel
from uni6d_tv.metrics import BopImage, BopResult, BopScorer, mspd_error, mssd_error, symmetry_transforms, vsd_error
from uni6d_tv.renderer import RaycastRenderer

F64 = torch.float64
BOX = trimesh.creation.box(extents=(0.08, 0.06, 0.04))
CYLINDER = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32)
HALF_TURN_X = np.diag([1.0, -1.0, -1.0, 1.0])[None]
K1 = np.array([[300.0, 0.0, 80.0], [0.0, 300.0, 60.0], [0.0, 0.0, 1.0]])
K2 = np.array([[250.0, 0.0, 79.5], [0.0, 260.0, 59.5], [0.0, 0.0, 1.0]])

# targets matched at each threshold, of 5 (pooled recall = count / 5); VSD tau-major
MATCHED = {
    "vsd": [0, 1, 2, 2, 2, 2, 3, 3, 4, 4] * 2 + [0, 1, 2, 2, 2, 3, 3, 3, 4, 4] * 2 + [0, 1, 2, 2, 3, 3, 3, 3, 4, 4]
    + [0, 1, 3, 3, 4, 4, 4, 4, 5, 5] + [1, 1, 3, 3, 4, 4, 4, 4, 5, 5] * 4,
    "mssd": [1, 3, 4, 4, 4, 5, 5, 5, 5, 5],
    "mspd": [2, 3, 4, 4, 4, 4, 5, 5, 5, 5],
}
# (obj_id, targets, AR_VSD, AR_MSSD, AR_MSPD) per object, then pooled
PER_OBJECT = [(1, 2, 0.57, 0.85, 0.7), (2, 2, 0.47, 0.7, 0.9), (3, 1, 0.8, 1.0, 0.9), (None, 5, 0.576, 0.82, 0.82)]
MSSD, MSPD = 0.004208566136428254, 1.6639549031233483
VSD = [0.0658513640639699, 0.06491063029162747, 0.06114769520225776, 0.059266227657572904, 0.05832549388523048,
       0.05738476011288805, 0.05644402634054563, 0.053621825023518345, 0.053621825023518345, 0.053621825023518345]  # fmt: skip


def rotation_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_x(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


@pytest.fixture(scope="module")
def case():
    models = {
        1: ObjectModel.from_mesh(1, BOX, num_points=16),
        2: replace(ObjectModel.from_mesh(2, CYLINDER, num_points=16), symmetries_continuous=(((0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),)),
        3: replace(ObjectModel.from_mesh(3, BOX, num_points=16), symmetries_discrete=HALF_TURN_X),
    }

    def image(im_id, K, poses, visib, targets=None):
        obj_ids = [obj_id for obj_id, _, _ in poses]
        R = np.stack([r for _, r, _ in poses])
        t = np.stack([np.asarray(tt, dtype=np.float64) for _, _, tt in poses])
        depth = RaycastRenderer({i: models[i].mesh for i in set(obj_ids)}).render(obj_ids, R, t, K, 160, 120).depth
        return BopImage(0, im_id, K, 160, 120, np.array(obj_ids), R, t, np.array(visib, dtype=np.float64), depth, 0.001, targets)

    images = [
        image(1, K1, [(1, np.eye(3), (-0.06, 0.0, 0.6)), (1, rotation_z(0.3), (0.05, 0.03, 0.7)),
                      (2, rotation_x(0.2), (0.07, -0.03, 0.65)), (3, np.eye(3), (0.0, 0.0, 0.9))],
              visib=[1.0, 0.6, 0.8, 0.05]),
        image(2, K2, [(2, np.eye(3), (0.0, 0.0, 0.5)), (3, rotation_z(1.0), (0.06, 0.02, 0.55))],
              visib=[0.9, 0.7], targets={2: 1, 3: 1}),
    ]  # fmt: skip

    def estimate(im_id, obj_id, score, R, t):
        return BopResult(0, im_id, obj_id, score, torch.as_tensor(R, dtype=F64), torch.as_tensor(t, dtype=F64))

    estimates = [
        # image 1: the two boxes in the other order, one 1.5 cm off; a third box estimate is over inst_count
        estimate(1, 1, 0.9, rotation_z(0.32), (0.052, 0.03, 0.705)),
        estimate(1, 1, 0.8, np.eye(3), (-0.06, 0.015, 0.6)),
        estimate(1, 1, 0.8, np.eye(3), (-0.3, 0.2, 1.5)),
        # the cylinder turned about its axis (no error by its symmetry) and 6 mm off
        estimate(1, 2, 0.7, rotation_x(0.2) @ rotation_z(1.1), (0.076, -0.03, 0.65)),
        # object 3 is 5 % visible in image 1: no target, its estimate ignored
        estimate(1, 3, 0.99, np.eye(3), (0.0, 0.0, 0.9)),
        # image 2: the cylinder 3 cm too far; object 3 turned by its half-turn symmetry and 4 mm off
        estimate(2, 2, 0.5, np.eye(3), (0.0, 0.0, 0.53)),
        estimate(2, 3, 0.6, rotation_z(1.0) @ HALF_TURN_X[0, :3, :3], (0.064, 0.02, 0.55)),
        # a diameter away (MSSD's shortcut), and an image that is not scored
        estimate(2, 3, 0.1, np.eye(3), (0.5, 0.5, 0.55)),
        estimate(9, 1, 1.0, np.eye(3), (0.0, 0.0, 0.5)),
    ]
    return models, images, estimates


def test_the_scorer_gives_the_scores_of_the_code_before_the_split(case):
    models, images, estimates = case
    scores = BopScorer(models).score(images, estimates)
    for error, matched in MATCHED.items():
        assert scores.recalls[error] == pytest.approx([count / 5 for count in matched], abs=1e-12), error
    assert [(row.obj_id, row.targets) for row in scores.rows()] == [row[:2] for row in PER_OBJECT]
    for row, expected in zip(scores.rows(), PER_OBJECT):
        assert (row.ar_vsd, row.ar_mssd, row.ar_mspd) == pytest.approx(expected[2:], abs=1e-12), row.name
    assert scores.overall.ar == pytest.approx((0.576 + 0.82 + 0.82) / 3, abs=1e-12)


def test_the_three_errors_give_the_values_of_the_code_before_the_split(case):
    models, images, _ = case
    model, truth = models[3], images[1]
    symmetries = symmetry_transforms(model.symmetries_discrete, model.symmetries_continuous)
    R_pred, t_pred = torch.from_numpy(rotation_z(1.05))[None], torch.tensor([[0.061, 0.021, 0.552]], dtype=F64)
    R_gt, t_gt = torch.from_numpy(truth.rotations[1:2]), torch.from_numpy(truth.translations[1:2])
    points = model.eval_points.to(F64)
    assert mssd_error(R_pred, t_pred, R_gt, t_gt, points, *symmetries).item() == pytest.approx(MSSD, rel=1e-12)
    K = torch.from_numpy(K2)
    assert mspd_error(R_pred, t_pred, R_gt, t_gt, K, points, *symmetries).item() == pytest.approx(MSPD, rel=1e-12)
    depth = truth.depth.astype(np.float64)
    vsd = vsd_error(R_pred[0].numpy(), t_pred[0].numpy(), R_gt[0].numpy(), t_gt[0].numpy(), depth, K2, model.mesh, model.diameter)
    assert vsd.tolist() == pytest.approx(VSD, rel=1e-12)


# the public names of uni6d_tv.metrics.bop before the split (its __all__ at e306218)
NAMES_BEFORE_THE_SPLIT = (
    "BOP_ERROR_TYPES BOP_VSD_DELTA BOP_VSD_TAUS BOP_VSD_THRESHOLDS BOP_MSSD_THRESHOLDS BOP_MSPD_THRESHOLDS "
    "BOP_MSPD_REFERENCE_WIDTH BOP_MAX_SYM_DISC_STEP BOP_VISIB_GT_MIN BOP_TARGETS_NAME symmetry_transforms mssd_error "
    "mspd_error vsd_error BopImage read_bop_target_counts write_bop_target_counts load_bop_images open_bop_split "
    "BopScorer BopObjectScores BopScores"
).split()


def test_every_name_stays_importable_from_metrics_bop_and_metrics():
    import uni6d_tv.metrics as metrics
    import uni6d_tv.metrics.bop as bop

    assert sorted(bop.__all__) == sorted(NAMES_BEFORE_THE_SPLIT)
    assert set(bop.__all__) <= set(metrics.__all__)
    for name in NAMES_BEFORE_THE_SPLIT:
        assert getattr(bop, name) is getattr(metrics, name), name
