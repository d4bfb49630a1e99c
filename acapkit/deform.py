"""Smooth procedural deformations of point sets (twist, bend, taper).

Used to build demo parts and test cases with known answers; SynChair's part shapes
are built from the same functions. All take ``points : (n, 3) float`` and return a new
``(n, 3) float`` array; ``axis`` is the index (0, 1, 2) of the length direction.
"""

import numpy as np


def _along(points, axis):
    s = points[:, axis]
    lo, hi = s.min(), s.max()
    return s, lo, max(hi - lo, 1e-300)


def twist(points, angle, axis=1):
    """Rotate each cross-section about the axis line through the centroid by an angle
    growing linearly from 0 to ``angle`` radians along ``axis``."""
    p = np.array(points, dtype=np.float64)
    s, lo, length = _along(p, axis)
    phi = (s - lo) / length * angle
    u, v = [k for k in range(3) if k != axis]
    cu, cv = p[:, u].mean(), p[:, v].mean()
    du, dv = p[:, u] - cu, p[:, v] - cv
    c, sn = np.cos(phi), np.sin(phi)
    p[:, u], p[:, v] = cu + c * du - sn * dv, cv + sn * du + c * dv
    return p


def bend(points, angle, axis=1, toward=0):
    """Bend the ``axis`` direction into a circular arc of ``angle`` radians that curves
    toward world axis ``toward``; the start section stays in place and lengths along
    the centre line are kept."""
    p = np.array(points, dtype=np.float64)
    if abs(angle) < 1e-12:
        return p
    s, lo, length = _along(p, axis)
    radius = length / angle
    phi = (s - lo) / length * angle
    centre = p[:, toward].mean()
    offset = p[:, toward] - centre  # distance from the centre line, toward the bend
    arm = radius - offset
    p[:, axis] = lo + arm * np.sin(phi)
    p[:, toward] = centre + radius - arm * np.cos(phi)
    return p


def taper(points, end_scale, axis=1):
    """Scale cross-sections about the centroid line linearly from 1 to ``end_scale``."""
    p = np.array(points, dtype=np.float64)
    s, lo, length = _along(p, axis)
    scale = 1.0 + (s - lo) / length * (end_scale - 1.0)
    for k in range(3):
        if k != axis:
            mid = p[:, k].mean()
            p[:, k] = mid + (p[:, k] - mid) * scale
    return p
