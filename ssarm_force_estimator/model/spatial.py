"""Rotation and homogeneous-transform helpers (numpy, batched over leading dimensions)."""

from __future__ import annotations

import numpy as np

_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Return the cross products of 3-vectors (broadcast), several times faster than np.cross."""
    return np.einsum('ijk,...j,...k->...i', _LEVI_CIVITA, a, b)


def skew(v: np.ndarray) -> np.ndarray:
    """Return the skew-symmetric matrix [v]x of 3-vectors `v` (shape (..., 3) -> (..., 3, 3))."""
    v = np.asarray(v, dtype=float)
    out = np.zeros((*v.shape[:-1], 3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """Return the rotation R = Rz(yaw) Ry(pitch) Rx(roll) of URDF roll-pitch-yaw angles."""
    roll, pitch, yaw = (float(a) for a in rpy)
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Return rotations about unit `axis` (3,) by `angle` (...) as (..., 3, 3) (Rodrigues)."""
    angle = np.asarray(angle, dtype=float)
    k = skew(np.asarray(axis, dtype=float))
    s = np.sin(angle)[..., None, None]
    c = np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Return the homogeneous transforms of rotations (..., 3, 3) and translations (..., 3)."""
    rotation = np.asarray(rotation, dtype=float)
    translation = np.asarray(translation, dtype=float)
    shape = np.broadcast_shapes(rotation.shape[:-2], translation.shape[:-1])
    out = np.zeros((*shape, 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def twist_exp(twist: np.ndarray, angle: float) -> np.ndarray:
    """Return exp([twist] angle) for a unit-rotation or pure-translation twist [v; w] (6,)."""
    v = np.asarray(twist[:3], dtype=float)
    w = np.asarray(twist[3:], dtype=float)
    if np.linalg.norm(w) < 1e-12:
        return transform(np.eye(3), v * angle)
    rotation = axis_angle(w, angle)
    translation = (np.eye(3) - rotation) @ cross(w, v) + np.outer(w, w) @ v * angle
    return transform(rotation, translation)
