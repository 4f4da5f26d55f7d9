"""Random table-top scenes: objects resting on a ground plane, seen from a hemisphere of cameras.

With a :class:`~uni6d_tv.synth.realism.Realism` in the :class:`SceneConfig`, unannotated
distractors join the objects and all rest in their stable poses (unless ``stable_poses=False``); a target camera's
intrinsics (``SceneConfig.intrinsics``) replace the default pinhole.

Convention: the world frame has the ground plane ``z = 0`` with ``+z`` up; cameras are OpenCV
(x right, y down, z forward) and a world-to-camera pose maps ``x_cam = R_wc (x_world - eye)``;
object poses are object-to-camera, ``x_cam = R x_obj + t``, in metres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Optional, Sequence, Tuple

import numpy as np

from .objects import SynthObject
from .realism import Realism
from .shading import BACKGROUNDS

__all__ = ["SceneConfig", "Scene", "look_at", "default_intrinsics", "sample_scene"]


@dataclass(frozen=True)
class SceneConfig:
    """Ranges the random scenes are drawn from.

    Args:
        objects_per_image (tuple[int, int]): inclusive range of distinct objects per image.
        camera_distance (tuple[float, float]): camera distance to the look-at point, metres.
        camera_elevation (tuple[float, float]): camera elevation above the plane, degrees
            (90 looks straight down).
        camera_roll (float): largest roll about the optical axis, degrees.
        spread (float): objects' centres lie within this radius of the world origin, metres.
        focal (float): focal length as a multiple of the image width (0.9: a 58 degree field of view).
        random_intrinsics (bool): scale the focal length by up to +-20 % and move the
            principal point by up to 3 % of the image size.
        background (str): the texture of the ground plane and of what lies beyond it, a key
            of :data:`~uni6d_tv.synth.shading.BACKGROUNDS`: ``"desaturated"`` (nearly grey,
            finer than the objects' patterns, so that objects stand out), ``"noise"``
            (smooth noise between two random colours, as saturated as the objects) or
            ``"surfaces"`` (wood, tiles, fabric or plaster in muted colours, like a room's).
        intrinsics (tuple, optional): the target camera's ``[3, 3]`` intrinsics, row-major
            9 floats, for the image size generated (e.g. from
            :func:`~uni6d_tv.synth.camera.read_camera`); replaces ``focal``.
        realism (Realism, optional): lights, highlights, distractors, stable resting poses
            and camera effects (:class:`~uni6d_tv.synth.realism.Realism`); None: one light,
            Lambert shading, objects on a face of their bounding box.
    """

    objects_per_image: Tuple[int, int] = (3, 6)
    camera_distance: Tuple[float, float] = (0.4, 0.9)
    camera_elevation: Tuple[float, float] = (20.0, 80.0)
    camera_roll: float = 15.0
    spread: float = 0.18
    focal: float = 0.9
    random_intrinsics: bool = False
    background: str = "desaturated"
    intrinsics: Optional[Tuple[float, ...]] = None
    realism: Optional[Realism] = None

    def __post_init__(self):
        if self.background not in BACKGROUNDS:
            raise ValueError(f"background must be one of {sorted(BACKGROUNDS)}, got {self.background!r}")
        low, high = self.objects_per_image
        if not 1 <= low <= high:
            raise ValueError(f"objects_per_image must be (min, max) with 1 <= min <= max, got {self.objects_per_image}")
        if not 0 < self.camera_distance[0] <= self.camera_distance[1]:
            raise ValueError(f"camera_distance must be (min, max) metres with 0 < min <= max, got {self.camera_distance}")
        if not 0 < self.camera_elevation[0] <= self.camera_elevation[1] < 90:
            raise ValueError(
                f"camera_elevation must be (min, max) degrees with 0 < min <= max < 90, got {self.camera_elevation}"
            )
        if self.focal <= 0 or self.spread < 0:
            raise ValueError(f"focal must be positive and spread non-negative, got {self.focal}, {self.spread}")
        if self.intrinsics is not None:
            K = np.asarray(self.intrinsics, dtype=np.float64)
            if K.shape != (9,) or not np.isfinite(K).all() or K[0] <= 0 or K[4] <= 0:
                raise ValueError(f"intrinsics must be 9 finite numbers (a row-major 3x3 K, positive focal lengths), "
                                 f"got {self.intrinsics}")  # fmt: skip

    def settings(self) -> dict:
        """The fields as a JSON-ready dict, without ``intrinsics`` and ``realism`` when unset (so
        the record of a run without them reads as before they existed)."""
        values = asdict(self)
        for name in ("intrinsics", "realism"):
            if values[name] is None:
                values.pop(name)
        return values


@dataclass
class Scene:
    """One sampled scene in camera coordinates.

    Attributes:
        obj_ids (list[int]): the ``N`` objects' ids.
        rotations (ndarray): ``[N, 3, 3]`` object-to-camera rotations.
        translations (ndarray): ``[N, 3]`` object-to-camera translations, metres.
        K (ndarray): ``[3, 3]`` intrinsics.
        plane_normal (ndarray): ``[3]`` the ground plane's unit up-normal in the camera frame.
        plane_point (ndarray): ``[3]`` the camera-frame position of the world origin (on the plane).
        world_to_camera (ndarray): ``[4, 4]`` the camera pose ``x_cam = T x_world``.
        distractor_ids (list[int]): ids of the unannotated distractor objects.
        distractor_rotations (ndarray): ``[D, 3, 3]`` their object-to-camera rotations.
        distractor_translations (ndarray): ``[D, 3]`` their object-to-camera translations, metres.
    """

    obj_ids: list
    rotations: np.ndarray
    translations: np.ndarray
    K: np.ndarray
    plane_normal: np.ndarray
    plane_point: np.ndarray
    world_to_camera: np.ndarray
    distractor_ids: list = field(default_factory=list)
    distractor_rotations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    distractor_translations: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera rotation of an OpenCV camera at ``eye`` looking at ``target``.

    The camera's y axis (down in the image) points as far from ``up`` as the view allows.

    Returns:
        ndarray: ``[3, 3]`` ``R_wc`` whose rows are the camera's x, y, z axes in world coordinates.
    """
    forward = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    norm = np.linalg.norm(right)
    if norm < 1e-9:
        raise ValueError("look_at: the viewing direction is parallel to 'up'")
    right /= norm
    down = np.cross(forward, right)
    return np.stack((right, down, forward))


def default_intrinsics(width: int, height: int, focal: float = 0.9) -> np.ndarray:
    """Pinhole intrinsics with square pixels, ``fx = fy = focal * width``, centred principal point."""
    f = focal * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    x, y, z = axis
    skew = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    return np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew


# each of these rotations puts a different face of the object's bounding box down
_RESTING = [
    np.eye(3),
    _axis_rotation(np.array([1.0, 0, 0]), np.pi),
    _axis_rotation(np.array([1.0, 0, 0]), np.pi / 2),
    _axis_rotation(np.array([1.0, 0, 0]), -np.pi / 2),
    _axis_rotation(np.array([0, 1.0, 0]), np.pi / 2),
    _axis_rotation(np.array([0, 1.0, 0]), -np.pi / 2),
]


def _resting_rotation(rng: np.random.Generator, obj: SynthObject, stable: bool) -> np.ndarray:
    yaw = _axis_rotation(np.array([0, 0, 1.0]), rng.uniform(0, 2 * np.pi))
    if not stable:
        return yaw @ _RESTING[rng.integers(len(_RESTING))]
    rotations, probabilities = obj.stable_poses()
    return yaw @ rotations[rng.choice(len(rotations), p=probabilities)]


def _place_objects(rng: np.random.Generator, objects: Sequence[SynthObject], spread: float, stable: bool = False):
    """World poses of objects resting on ``z = 0`` without overlapping footprints (when possible):
    in their stable poses, or with ``stable=False`` on a face of their bounding box."""
    placed = []  # (R_world, t_world, xy, radius)
    for obj in objects:
        R = _resting_rotation(rng, obj, stable)
        vertices = obj.hull_vertices @ R.T
        footprint_centre = (vertices[:, :2].max(0) + vertices[:, :2].min(0)) / 2
        radius = float(np.linalg.norm(vertices[:, :2] - footprint_centre, axis=1).max())
        for _ in range(30):
            xy = rng.uniform(-1, 1, 2)
            xy *= spread * np.sqrt(rng.random()) / max(np.linalg.norm(xy), 1e-9)
            if all(np.linalg.norm(xy - other) >= radius + other_radius for *_, other, other_radius in placed):
                break  # otherwise the last try stands: objects may then interpenetrate a little
        t = np.array([xy[0] - footprint_centre[0], xy[1] - footprint_centre[1], -vertices[:, 2].min()])
        placed.append((R, t, xy, radius))
    return placed


def sample_scene(
    rng: np.random.Generator,
    objects: Sequence[SynthObject],
    width: int,
    height: int,
    config: SceneConfig,
    *,
    distractors: Sequence[SynthObject] = (),
) -> Scene:
    """Draw a random scene: a subset of ``objects`` on the plane and a camera over the hemisphere.

    Args:
        rng (np.random.Generator): the only source of randomness.
        objects (Sequence[SynthObject]): objects to choose from (distinct ones per image).
        width (int): image width in pixels.
        height (int): image height in pixels.
        config (SceneConfig): the sampling ranges.
        distractors (Sequence[SynthObject]): unannotated objects to draw
            ``config.realism.distractors`` from (with repeats), placed among the objects.

    Returns:
        Scene: poses in the camera frame, intrinsics and the plane.
    """
    low, high = config.objects_per_image
    count = min(int(rng.integers(low, high + 1)), len(objects))
    chosen = [objects[i] for i in rng.choice(len(objects), size=count, replace=False)]
    extras = []
    if config.realism is not None and distractors:
        low, high = config.realism.distractors
        extras = [distractors[i] for i in rng.integers(0, len(distractors), int(rng.integers(low, high + 1)))]
    stable = config.realism is not None and config.realism.stable_poses
    placed = _place_objects(rng, chosen + extras, config.spread, stable)
    placed, placed_extras = placed[: len(chosen)], placed[len(chosen) :]

    centroid = np.mean([p[2] for p in placed], axis=0)
    target = np.array([centroid[0], centroid[1], 0.0]) + np.append(rng.normal(0, 0.02, 2), rng.uniform(0.0, 0.05))
    elevation = np.deg2rad(rng.uniform(*config.camera_elevation))
    azimuth = rng.uniform(0, 2 * np.pi)
    distance = rng.uniform(*config.camera_distance)
    eye = target + distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    roll = _axis_rotation(np.array([0, 0, 1.0]), np.deg2rad(rng.uniform(-1, 1) * config.camera_roll))
    R_wc = roll @ look_at(eye, target)
    t_wc = -R_wc @ eye

    if config.intrinsics is not None:
        K = np.asarray(config.intrinsics, dtype=np.float64).reshape(3, 3).copy()
    else:
        K = default_intrinsics(width, height, config.focal)
    if config.random_intrinsics:
        K[0, 0] *= rng.uniform(0.8, 1.2)
        K[1, 1] = K[0, 0] * rng.uniform(0.98, 1.02)
        K[0, 2] += rng.uniform(-0.03, 0.03) * width
        K[1, 2] += rng.uniform(-0.03, 0.03) * height

    rotations = np.stack([R_wc @ R for R, *_ in placed])
    translations = np.stack([R_wc @ t + t_wc for _, t, *_ in placed])
    extra_poses = {}
    if placed_extras:
        extra_poses = dict(
            distractor_ids=[obj.obj_id for obj in extras],
            distractor_rotations=np.stack([R_wc @ R for R, *_ in placed_extras]),
            distractor_translations=np.stack([R_wc @ t + t_wc for _, t, *_ in placed_extras]),
        )
    world_to_camera = np.eye(4)
    world_to_camera[:3, :3], world_to_camera[:3, 3] = R_wc, t_wc
    return Scene(
        obj_ids=[obj.obj_id for obj in chosen],
        rotations=rotations,
        translations=translations,
        K=K,
        plane_normal=R_wc[:, 2].copy(),
        plane_point=t_wc,
        world_to_camera=world_to_camera,
        **extra_poses,
    )
