"""Batched rotation conversions in torch.

All functions take and return tensors whose leading dimensions are free (``[..., 3]``
axis-angle, ``[..., 3, 3]`` matrices, ``[..., 4]`` quaternions as w, x, y, z) and are
differentiable, including near the identity where naive formulas divide by zero.
"""

from __future__ import annotations

import numpy as np
import torch

_EPS = 1e-8


def axis_angle_to_matrix(axis_angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, ``[..., 3] -> [..., 3, 3]``; a Taylor series near zero angle."""
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True)
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*axis_angle.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def matrix_to_quaternion(matrix: torch.Tensor) -> torch.Tensor:
    """Rotation matrix to a unit quaternion (w >= 0), choosing the stablest of four forms."""
    m = matrix
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    candidates = torch.stack([
        1.0 + m00 + m11 + m22,
        1.0 + m00 - m11 - m22,
        1.0 - m00 + m11 - m22,
        1.0 - m00 - m11 + m22,
    ], -1)
    r = torch.sqrt(torch.clamp(candidates, min=_EPS))
    m21_12 = m[..., 2, 1] - m[..., 1, 2]
    m02_20 = m[..., 0, 2] - m[..., 2, 0]
    m10_01 = m[..., 1, 0] - m[..., 0, 1]
    m10p01 = m[..., 1, 0] + m[..., 0, 1]
    m02p20 = m[..., 0, 2] + m[..., 2, 0]
    m21p12 = m[..., 2, 1] + m[..., 1, 2]
    forms = torch.stack([
        torch.stack([r[..., 0] ** 2, m21_12, m02_20, m10_01], -1) / (2 * r[..., 0, None]),
        torch.stack([m21_12, r[..., 1] ** 2, m10p01, m02p20], -1) / (2 * r[..., 1, None]),
        torch.stack([m02_20, m10p01, r[..., 2] ** 2, m21p12], -1) / (2 * r[..., 2, None]),
        torch.stack([m10_01, m02p20, m21p12, r[..., 3] ** 2], -1) / (2 * r[..., 3, None]),
    ], -2)
    best = candidates.argmax(-1)
    q = torch.gather(forms, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_axis_angle(quaternion: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w, x, y, z) to axis-angle with angle in [0, pi]."""
    w, xyz = quaternion[..., :1], quaternion[..., 1:]
    sin_half = xyz.norm(dim=-1, keepdim=True)
    half = torch.atan2(sin_half, w)
    small = sin_half < 1e-6
    scale = torch.where(small, 2.0 / torch.clamp(w, min=_EPS), 2.0 * half / torch.where(small, torch.ones_like(sin_half), sin_half))
    return xyz * scale


def matrix_to_axis_angle(matrix: torch.Tensor) -> torch.Tensor:
    return quaternion_to_axis_angle(matrix_to_quaternion(matrix))


def _axis_rotation(angle: torch.Tensor, axis: int) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, -1).reshape(*angle.shape, 3, 3)


def anatomical_to_matrix(angles: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` (flexion, abduction, twist) -> ``R = Rx(flexion) Rz(abduction) Ry(twist)``.

    In a joint frame whose X is the flexion axis, Y runs along the bone and Z points out of
    the palm. Abduction is the middle angle, so the decomposition is singular only at
    ±90° of abduction, which no finger reaches; flexion can go past 90° freely.
    """
    f, a, t = angles.unbind(-1)
    return _axis_rotation(f, 0) @ _axis_rotation(a, 2) @ _axis_rotation(t, 1)


def matrix_to_anatomical(matrix: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`anatomical_to_matrix`."""
    a = torch.asin(torch.clamp(-matrix[..., 0, 1], -1.0 + 1e-7, 1.0 - 1e-7))
    f = torch.atan2(matrix[..., 2, 1], matrix[..., 1, 1])
    t = torch.atan2(matrix[..., 0, 2], matrix[..., 0, 0])
    return torch.stack([f, a, t], -1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: float | np.ndarray) -> np.ndarray:
    """Row-wise spherical interpolation of unit quaternions ``[..., 4]`` along the short arc;
    ``t`` a number or an array that broadcasts against ``[..., 1]``."""
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin = np.sin(theta)
    near = sin < 1e-6
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / np.where(near, 1.0, sin))
    w1 = np.where(near, t, np.sin(t * theta) / np.where(near, 1.0, sin))
    q = w0 * q0 + w1 * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)
