"""Functional geometry core: pixel grids, (inverse) projection, Uni6D encodings, rotations.

Every function here is pure torch, batched over leading dimensions, differentiable where it
makes sense, and runs on the device of its input.

Convention (the one place it is written; docs/conventions.md repeats it for users):
    * Lengths are metres.
    * Camera frame is OpenCV's: x right, y down, z forward (into the scene).
    * A pose maps object to camera: ``x_cam = R @ x_obj + t``.
    * A pixel ``(u, v)`` is ``(column, row)``; pixel centres sit at integer coordinates, so
      the top-left pixel's centre is ``(0, 0)``.
    * Intrinsics ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` project a camera point to
      ``[u, v, 1]^T = K / z [x, y, z]^T``.
    * Quaternions are ``(w, x, y, z)``, scalar first, unit norm, canonicalised to ``w >= 0``.
"""

from __future__ import annotations

import math
from typing import Tuple

import torch
from torch import Tensor

__all__ = [
    "ROTATION_TOLERANCE",
    "check_intrinsics",
    "rotation_error",
    "pixel_grid",
    "backproject",
    "project",
    "transform_points",
    "sinusoidal_position_encoding",
    "depth_normals",
    "quaternion_to_rotation_matrix",
    "rotation_matrix_to_quaternion",
    "rotation_6d_to_matrix",
]


def check_intrinsics(K: Tensor) -> Tensor:
    """Validate camera intrinsics and return them as a floating tensor.

    Args:
        K (Tensor): ``[..., 3, 3]`` intrinsics (see the module *Convention*).

    Returns:
        Tensor: ``K`` as a floating-point tensor.

    Raises:
        ValueError: if ``K`` is not ``[..., 3, 3]``, is not finite, has a non-positive focal
            length, or its last row is not ``[0, 0, 1]``.
    """
    if K.ndim < 2 or K.shape[-2:] != (3, 3):
        raise ValueError(f"K must be a 3x3 intrinsics matrix ([..., 3, 3]), got shape {tuple(K.shape)}")
    if not K.is_floating_point():
        K = K.to(torch.float64)
    if not torch.isfinite(K).all():
        raise ValueError(f"K must be finite, got {K.tolist()}")
    fx, fy = K[..., 0, 0], K[..., 1, 1]
    if (fx <= 0).any() or (fy <= 0).any():
        raise ValueError(
            f"K must have positive focal lengths fx=K[0,0] and fy=K[1,1], got fx={fx.tolist()}, fy={fy.tolist()}"
        )
    last_row = K.new_tensor([0.0, 0.0, 1.0])
    if not torch.allclose(K[..., 2, :], last_row.expand_as(K[..., 2, :])):
        raise ValueError(f"K's last row must be [0, 0, 1], got {K[..., 2, :].tolist()}")
    return K


#: Largest :func:`rotation_error` of a matrix taken for a rotation: a rotation read from a
#: file holds about 6-8 significant digits, a matrix that is not a rotation is off by far more.
ROTATION_TOLERANCE = 1e-3


def rotation_error(R: Tensor) -> Tensor:
    """How far matrices are from rotations: the larger of ``max |R R^T - I|`` and ``|det R - 1|``.

    A reflection (``det R = -1``) is off by 2, a scaled rotation by its scale's square minus 1;
    a matrix with a NaN or an infinity gives NaN, which no tolerance accepts.

    Args:
        R (Tensor): ``[..., 3, 3]`` matrices.

    Returns:
        Tensor: ``[...]`` float64 errors, 0 for an exact rotation.
    """
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be [..., 3, 3], got shape {tuple(R.shape)}")
    R = R.to(torch.float64)
    identity = torch.eye(3, dtype=R.dtype, device=R.device)
    orthonormal = (R @ R.transpose(-1, -2) - identity).abs().amax(dim=(-1, -2))
    error = torch.maximum(orthonormal, (torch.linalg.det(R) - 1.0).abs())
    return torch.where(torch.isfinite(R).all(dim=-1).all(dim=-1), error, torch.full_like(error, math.nan))


def pixel_grid(
    height: int, width: int, *, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> Tuple[Tensor, Tensor]:
    """Pixel-centre coordinates of an image.

    Convention: ``u`` is the column and ``v`` the row; pixel centres are integers.

    Returns:
        tuple[Tensor, Tensor]: ``u`` and ``v``, each ``[H, W]``.
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return u, v


def _intrinsics_parts(K: Tensor, like: Tensor):
    """Broadcastable ``fx, fy, cx, cy, skew``, each ``[..., 1, 1]`` to match ``like [..., H, W]``."""
    K = K.to(dtype=like.dtype, device=like.device)
    parts = (K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 0, 1])
    return tuple(p[..., None, None] for p in parts)


def backproject(depth: Tensor, u: Tensor, v: Tensor, K: Tensor) -> Tensor:
    """Inverse projection of per-pixel ``(u, v, d)`` to camera points.

    ``y = (v - cy) d / fy`` and ``x = (u - cx - s (v - cy) / fy) d / fx``; with zero skew this is
    the paper's ``x = (u - cx) d / fx``. Missing depth (0) gives the point ``(0, 0, 0)``.

    Convention: see the module docstring (OpenCV frame, metres, integer pixel centres).

    Args:
        depth (Tensor): ``[..., H, W]`` depth in metres.
        u (Tensor): ``[..., H, W]`` pixel column of each value (broadcastable to ``depth``).
        v (Tensor): ``[..., H, W]`` pixel row of each value (broadcastable to ``depth``).
        K (Tensor): ``[..., 3, 3]`` intrinsics, the leading dims broadcastable to ``depth``'s.

    Returns:
        Tensor: ``[..., 3, H, W]`` points ``(x, y, z)`` in the camera frame.
    """
    if depth.ndim < 2:
        raise ValueError(f"depth must be [..., H, W], got shape {tuple(depth.shape)}")
    fx, fy, cx, cy, skew = _intrinsics_parts(K, depth)
    y = (v - cy) * depth / fy
    x = (u - cx - skew * (v - cy) / fy) * depth / fx
    x, y, z = torch.broadcast_tensors(x, y, depth)
    return torch.stack((x, y, z), dim=-3)


def project(points: Tensor, K: Tensor, eps: float = 1e-9) -> Tensor:
    """Project camera points to pixels.

    Args:
        points (Tensor): ``[..., N, 3]`` points in the camera frame (metres).
        K (Tensor): ``[..., 3, 3]`` intrinsics.
        eps (float): lower bound on ``z`` to avoid division by zero.

    Returns:
        Tensor: ``[..., N, 2]`` pixel coordinates ``(u, v)``.
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must be [..., N, 3], got shape {tuple(points.shape)}")
    K = K.to(dtype=points.dtype, device=points.device)
    homogeneous = points @ K.transpose(-1, -2)
    return homogeneous[..., :2] / homogeneous[..., 2:].clamp_min(eps)


def transform_points(R: Tensor, t: Tensor, points: Tensor) -> Tensor:
    """Apply a pose ``x_cam = R x_obj + t``.

    Args:
        R (Tensor): ``[..., 3, 3]`` rotations.
        t (Tensor): ``[..., 3]`` translations in metres.
        points (Tensor): ``[..., N, 3]`` object-frame points.

    Returns:
        Tensor: ``[..., N, 3]`` camera-frame points.
    """
    return points @ R.transpose(-1, -2) + t[..., None, :]


def sinusoidal_position_encoding(u: Tensor, v: Tensor, dim: int) -> Tensor:
    """The paper's sinusoidal encoding of pixel coordinates.

    For ``i in [0, dim/4)``: channel ``2i`` is ``sin(u / 10000^(4i/dim))`` and ``2i+1`` is
    ``cos(u / 10000^(4i/dim))``; the upper ``dim/2`` channels repeat this for ``v``.

    Args:
        u (Tensor): ``[..., H, W]`` original pixel columns.
        v (Tensor): ``[..., H, W]`` original pixel rows.
        dim (int): number of output channels, a positive multiple of 4.

    Returns:
        Tensor: ``[..., dim, H, W]``.
    """
    if dim <= 0 or dim % 4:
        raise ValueError(f"position-encoding dim must be a positive multiple of 4, got {dim}")
    i = torch.arange(dim // 4, dtype=u.dtype, device=u.device)
    inv_freq = torch.exp(-math.log(10000.0) * 4.0 * i / dim)[:, None, None]

    def encode(coord: Tensor) -> Tensor:
        phase = coord[..., None, :, :] * inv_freq
        # interleave sin/cos so channel 2i is sin and 2i+1 is cos
        return torch.stack((phase.sin(), phase.cos()), dim=-3).flatten(-4, -3)

    return torch.cat((encode(u), encode(v)), dim=-3)


def depth_normals(points: Tensor, valid: Tensor | None = None, eps: float = 1e-12) -> Tensor:
    """Unit surface normals of an organised point map, oriented towards the camera.

    The normal at a pixel is the cross product of the central differences of its neighbours'
    points along the rows and columns. It is flipped to face the camera (``n · p < 0``), which
    makes it a property of the surface alone: a flipped or transposed image gives the same
    physical normals. Pixels whose own or neighbours' depth is missing, or whose neighbourhood
    is degenerate, get the zero vector, never NaN.

    Args:
        points (Tensor): ``[..., 3, H, W]`` camera-frame points (metres), ``z`` the depth.
        valid (Tensor, optional): ``[..., H, W]`` bool mask of measured pixels; defaults to
            ``z > 0``.
        eps (float): squared-norm floor below which a normal counts as degenerate.

    Returns:
        Tensor: ``[..., 3, H, W]`` unit normals, zero where undefined.
    """
    if points.ndim < 3 or points.shape[-3] != 3:
        raise ValueError(f"points must be [..., 3, H, W], got shape {tuple(points.shape)}")
    if valid is None:
        valid = points[..., 2, :, :] > 0
    # border pixels have a missing neighbour, so the padding values never reach the output
    padded = torch.nn.functional.pad(points, (1, 1, 1, 1))
    valid_padded = torch.nn.functional.pad(valid.to(torch.uint8), (1, 1, 1, 1)).to(torch.bool)
    d_u = padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2]
    d_v = padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1]
    # the cross product written out on the channel planes: torch.linalg.cross along a non-last
    # dimension is several times slower on the CPU, and this runs on every full-resolution frame
    (ux, uy, uz), (vx, vy, vz) = d_u.unbind(-3), d_v.unbind(-3)
    normal = torch.stack((uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx), dim=-3)
    # the flip as a product with one [..., 1, H, W] plane of -1 and 1 (exact), not torch.where
    # over the three channels, which is slower on the CPU
    facing_away = (normal * points).sum(dim=-3, keepdim=True) > 0
    normal = normal * (1.0 - 2.0 * facing_away.to(points.dtype))
    norm_sq = (normal * normal).sum(dim=-3, keepdim=True)
    neighbourhood_valid = (
        valid_padded[..., 1:-1, 2:]
        & valid_padded[..., 1:-1, :-2]
        & valid_padded[..., 2:, 1:-1]
        & valid_padded[..., :-2, 1:-1]
        & valid
    )[..., None, :, :]
    ok = (norm_sq > eps) & neighbourhood_valid
    return (normal * torch.rsqrt(norm_sq.clamp_min(eps))).masked_fill_(~ok, 0.0)


def quaternion_to_rotation_matrix(q: Tensor) -> Tensor:
    """Rotation matrices of quaternions ``(w, x, y, z)``; the input is normalised first.

    Args:
        q (Tensor): ``[..., 4]`` quaternions, scalar first.

    Returns:
        Tensor: ``[..., 3, 3]`` rotation matrices.
    """
    if q.shape[-1] != 4:
        raise ValueError(f"quaternions must be [..., 4] in (w, x, y, z) order, got shape {tuple(q.shape)}")
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    rows = (
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotation_matrix_to_quaternion(R: Tensor) -> Tensor:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` of rotation matrices.

    Uses the numerically stable branch (largest of ``w, x, y, z``) per matrix.

    Args:
        R (Tensor): ``[..., 3, 3]`` rotation matrices.

    Returns:
        Tensor: ``[..., 4]`` quaternions, scalar first.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must be [..., 3, 3], got shape {tuple(R.shape)}")
    m = R.reshape(R.shape[:-2] + (9,)).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    # 4 * (w^2, x^2, y^2, z^2)
    squares = torch.stack(
        (1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), dim=-1
    )
    candidates = torch.stack(
        (
            torch.stack((squares[..., 0], m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, squares[..., 1], m10 + m01, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m10 + m01, squares[..., 2], m21 + m12), dim=-1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, squares[..., 3]), dim=-1),
        ),
        dim=-2,
    )  # each row is 4 * q_k * q, for the branch k
    best = squares.argmax(dim=-1)
    chosen = candidates.gather(-2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = chosen / chosen.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return torch.where(q[..., :1] < 0, -q, q)


def rotation_6d_to_matrix(x: Tensor) -> Tensor:
    """Rotation matrices of the continuous 6D representation (Zhou et al., CVPR 2019).

    The six numbers are two 3-vectors ``a1 = x[..., :3]`` and ``a2 = x[..., 3:]``;
    Gram-Schmidt makes them the first two columns of ``R``, ``b1 = a1 / |a1|`` and
    ``b2 = normalise(a2 - (b1 . a2) b1)``, and ``b3 = b1 x b2`` the third, so ``R`` is always
    a proper rotation. The representation of ``R`` is its first two columns.

    Args:
        x (Tensor): ``[..., 6]`` the two vectors, concatenated.

    Returns:
        Tensor: ``[..., 3, 3]`` rotation matrices with columns ``b1, b2, b3``.
    """
    if x.shape[-1] != 6:
        raise ValueError(f"the 6D rotation representation must be [..., 6], got shape {tuple(x.shape)}")
    a1, a2 = x[..., :3], x[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    a2 = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)
