"""Rotations and angles, written once for every package: angle wrapping, the hat/vee maps, quaternion
[w, x, y, z] (world-from-body, Hamilton) ↔ rotation matrix, the quaternion algebra of the mocap
emulation, and yaw. Shapes broadcast over leading axes unless a docstring says otherwise."""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "wrap_angle",
    "hat",
    "vee",
    "quat_to_rot",
    "quat_to_rot_rows",
    "rot_to_quat",
    "rot_to_quat_scalars",
    "quat_multiply",
    "quat_conjugate",
    "quat_exp",
    "quat_log",
    "yaw_of",
    "yaw_rotation",
]

_EPS = 1e-9


def wrap_angle(a):
    """Wrap angle(s) to (−π, π]. Scalar in, float out; array in, array out."""
    w = np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)
    # mod can round up to exactly 2π for tiny negative arguments, which would give −π.
    w = np.where(w <= -np.pi, w + 2.0 * np.pi, w)
    return float(w) if np.ndim(w) == 0 else w


def hat(v: np.ndarray) -> np.ndarray:
    """The hat map R^3 → so(3): hat(a) b = a × b. Shape (..., 3) → (..., 3, 3)."""
    v = np.asarray(v, dtype=float)
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = np.zeros_like(x)
    return np.stack(
        [np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2
    )


def vee(M: np.ndarray) -> np.ndarray:
    """The vee map so(3) → R^3, inverse of :func:`hat`. Shape (..., 3, 3) → (..., 3).

    Takes the skew-symmetric part first, so it is exact for skew input and the least-squares
    answer otherwise.
    """
    M = np.asarray(M, dtype=float)
    return 0.5 * np.stack(
        [M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1
    )


def _quat_floats(q) -> list[float]:
    return q.tolist() if isinstance(q, np.ndarray) else [float(c) for c in q]


def quat_to_rot_rows(q) -> tuple[tuple[float, float, float], ...]:
    """:func:`quat_to_rot` of one quaternion [w, x, y, z] (normalised) as three rows of plain floats: the
    100 Hz loop's form, where a numpy call costs more than its arithmetic."""
    w, x, y, z = _quat_floats(q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (world-from-body) of a quaternion [w, x, y, z], normalising q.

    Shape (..., 4) → (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:  # the 100 Hz path: plain floats are several times faster than stacking
        return np.array(quat_to_rot_rows(q))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] with w ≥ 0 of a rotation matrix (Shepperd's method).

    Shape (..., 3, 3) → (..., 4)."""
    R = np.asarray(R, dtype=float)
    if R.ndim == 2:
        return _rot_to_quat_single(R)
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = r00 + r11 + r22
    # Four candidate formulas; each divides by the component it computes from the diagonal, so
    # picking the largest of them keeps the division well conditioned.
    s = np.stack([1 + tr, 1 + 2 * r00 - tr, 1 + 2 * r11 - tr, 1 + 2 * r22 - tr], -1)
    big = np.sqrt(np.maximum(s, _EPS))  # = 2|component|
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    a01, a02, a12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    b0, b1, b2, b3 = big[..., 0], big[..., 1], big[..., 2], big[..., 3]
    cands = np.stack(
        [
            np.stack([0.5 * b0, 0.5 * d21 / b0, 0.5 * d02 / b0, 0.5 * d10 / b0], -1),
            np.stack([0.5 * d21 / b1, 0.5 * b1, 0.5 * a01 / b1, 0.5 * a02 / b1], -1),
            np.stack([0.5 * d02 / b2, 0.5 * a01 / b2, 0.5 * b2, 0.5 * a12 / b2], -1),
            np.stack([0.5 * d10 / b3, 0.5 * a02 / b3, 0.5 * a12 / b3, 0.5 * b3], -1),
        ],
        -2,
    )
    k = np.argmax(s, axis=-1)
    q = np.take_along_axis(cands, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def _rot_to_quat_single(R: np.ndarray) -> np.ndarray:
    """Shepperd's method on one matrix, with plain floats."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
    return np.array(rot_to_quat_scalars(r00, r01, r02, r10, r11, r12, r20, r21, r22))


def rot_to_quat_scalars(r00, r01, r02, r10, r11, r12, r20, r21, r22) -> list[float]:
    """:func:`rot_to_quat` of one matrix given as nine floats (row-major): the 100 Hz path, no arrays."""
    tr = r00 + r11 + r22
    k = max(range(4), key=(tr, r00, r11, r22).__getitem__)
    if k == 0:
        b = math.sqrt(max(1 + tr, _EPS))
        q = (0.5 * b, 0.5 * (r21 - r12) / b, 0.5 * (r02 - r20) / b, 0.5 * (r10 - r01) / b)
    elif k == 1:
        b = math.sqrt(max(1 + 2 * r00 - tr, _EPS))
        q = (0.5 * (r21 - r12) / b, 0.5 * b, 0.5 * (r01 + r10) / b, 0.5 * (r02 + r20) / b)
    elif k == 2:
        b = math.sqrt(max(1 + 2 * r11 - tr, _EPS))
        q = (0.5 * (r02 - r20) / b, 0.5 * (r01 + r10) / b, 0.5 * b, 0.5 * (r12 + r21) / b)
    else:
        b = math.sqrt(max(1 + 2 * r22 - tr, _EPS))
        q = (0.5 * (r10 - r01) / b, 0.5 * (r02 + r20) / b, 0.5 * (r12 + r21) / b, 0.5 * b)
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:
        n = -n
    return [w / n, x / n, y / n, z / n]


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b of quaternions (..., 4) [w, x, y, z]."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_exp(rotvec: np.ndarray) -> np.ndarray:
    """Unit quaternion of rotation vectors (..., 3) (axis·angle)."""
    angle = np.linalg.norm(rotvec, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(θ/2)/θ → 1/2 as θ → 0
    k = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-300), 0.5)
    return np.concatenate([np.cos(half), k * rotvec], axis=-1)


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of unit quaternions (..., 4), taking the shorter way round."""
    q = np.where(q[..., :1] < 0.0, -q, q)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return k * q[..., 1:]


def yaw_of(q: np.ndarray) -> float | np.ndarray:
    """Yaw ψ (rad, Z-Y-X) of quaternions [w, x, y, z]: float for one (in plain floats), array for (..., 4)."""
    if not isinstance(q, np.ndarray):
        q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_rotation(psi: float | np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of pure yaw ψ about e₃."""
    c, s = np.cos(psi), np.sin(psi)
    r = np.zeros(np.shape(psi) + (3, 3))
    r[..., 0, 0] = c
    r[..., 0, 1] = -s
    r[..., 1, 0] = s
    r[..., 1, 1] = c
    r[..., 2, 2] = 1.0
    return r
