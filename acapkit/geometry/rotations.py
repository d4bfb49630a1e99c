"""Rotation conversions over batches: quaternions, axis-angle, skew matrices.

Conventions: quaternions are ``(w, x, y, z)`` with ``w >= 0``; a rotation vector
``omega = theta * axis``; ``skew(omega) @ v == cross(omega, v)``.
"""

import numpy as np


def skew(omega):
    """Skew matrices of rotation vectors.

    Parameters
    ----------
    omega : (..., 3) float

    Returns
    -------
    K : (..., 3, 3) float
      ``K = [[0, -wz, wy], [wz, 0, -wx], [-wy, wx, 0]]``.
    """
    w = np.asarray(omega, dtype=np.float64)
    z = np.zeros(w.shape[:-1])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return np.stack(
        [np.stack([z, -zz, y], -1), np.stack([zz, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def exp_so3(omega):
    """Rodrigues' formula: rotation matrices ``exp(skew(omega))``, ``(..., 3, 3)``.

    ``R = cos t I + (sin t / t) K + ((1 - cos t) / t^2) omega omega^T``, with Taylor
    series of the coefficients near ``t = 0``.
    """
    w = np.asarray(omega, dtype=np.float64)
    t2 = np.einsum("...i,...i->...", w, w)
    t = np.sqrt(t2)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, (1.0 - np.cos(ts)) / (ts * ts))
    R = b[..., None, None] * (w[..., :, None] * w[..., None, :])
    R += a[..., None, None] * skew(w)
    diag = np.cos(t)
    for k in range(3):
        R[..., k, k] += diag
    return R


def matrix_to_quaternion(R):
    """Unit quaternions ``(w, x, y, z)``, ``w >= 0``, of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: the largest of the four diagonal combinations is the pivot, so
    the result is accurate for every angle, ``pi`` included.
    """
    R = np.asarray(R, dtype=np.float64)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    diag = np.stack([m00 + m11 + m22, m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22], 1)
    pivot = np.argmax(diag, axis=1)
    q = np.empty((len(R), 4))
    r = np.sqrt(np.maximum(1.0 + diag[np.arange(len(R)), pivot], 1e-300))
    s = 0.5 / r
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    cases = [
        (0.5 * r, d21 * s, d02 * s, d10 * s),
        (d21 * s, 0.5 * r, s01 * s, s02 * s),
        (d02 * s, s01 * s, 0.5 * r, s12 * s),
        (d10 * s, s02 * s, s12 * s, 0.5 * r),
    ]
    for k, case in enumerate(cases):
        sel = pivot == k
        q[sel] = np.stack([c[sel] for c in case], 1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q.reshape(shape + (4,))


def quaternion_to_matrix(q):
    """Rotation matrices ``(..., 3, 3)`` of quaternions ``(..., 4)`` (normalised first)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_axis_angle(R):
    """Principal axis-angle of rotation matrices.

    Parameters
    ----------
    R : (..., 3, 3) float

    Returns
    -------
    axis : (..., 3) float
      Unit axes; for ``theta == 0`` the axis is undefined and returned as ``(0, 0, 1)``.
    theta : (...,) float
      Angles in ``[0, pi]``.
    """
    q = matrix_to_quaternion(R)
    v = q[..., 1:]
    sin_half = np.linalg.norm(v, axis=-1)
    theta = 2.0 * np.arctan2(sin_half, q[..., 0])
    safe = sin_half > 1e-300
    axis = np.where(
        safe[..., None], v / np.where(safe, sin_half, 1.0)[..., None], np.array([0.0, 0.0, 1.0])
    )
    return axis, theta
