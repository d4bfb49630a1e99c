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


# -- pointwise shaping with an explicit frame ----------------------------------------------
# The functions below take their frame from their arguments, not from the points, so any
# tessellation of one box gives the same surface (SynChair's ``--remesh`` relies on it).


def round_section(points, radius, axis=1, half_extents=None):
    """Round a bar's long edges: map every rectangular cross-section onto the same
    rectangle with its corners rounded to ``radius``.

    The bar is centred on the ``axis`` line through the origin; its sections are
    ``|p[u]| <= a, |p[v]| <= b`` with ``u < v`` the other two axes. A point on the
    rectangle moves along the ray from the axis line through it onto the rounded outline:
    points on the flat parts of the faces stay, a point in a corner zone moves onto the
    arc. Points inside (the end caps) follow the transfinite (Coons) blend of that
    outline map over the rectangle, a smooth map onto the rounded section. (Until
    2026-12-25 they followed concentric copies of the outline, which kinks along the
    rectangle's diagonals: the authors' one-ring ACAP fits of a SynChair seat decoded
    back only to 1e-2 of its diagonal, there.)

    Parameters
    ----------
    points : (n, 3) float
    radius : float
      Corner radius, clipped to ``[0, min(a, b)]``: 0 keeps the box, ``min(a, b)`` gives a
      stadium (a circle for a square section).
    axis : int
    half_extents : (2,) float, optional
      ``(a, b)``; default: the largest ``|p[u]|`` and ``|p[v]|`` of the points.

    Returns
    -------
    (n, 3) float
    """
    p = np.array(points, dtype=np.float64)
    u, v = [k for k in range(3) if k != axis]
    if half_extents is None:
        half_extents = (np.abs(p[:, u]).max(), np.abs(p[:, v]).max())
    a, b = (float(h) for h in half_extents)
    r = min(max(float(radius), 0.0), a, b)
    if r <= 0.0:
        return p
    s, t = p[:, u] / a, p[:, v] / b  # the rectangle is [-1, 1]^2

    def outline(s, t):  # the rectangle's boundary point (s a, t b) on the rounded outline, (n, 2)
        return np.stack(_onto_rounded_outline(s * a, t * b, a, b, r), axis=-1)

    one = np.ones_like(s)
    ws = {c: ((1 + c * s) / 2)[:, None] for c in (-1, 1)}  # linear weights towards each side
    wt = {c: ((1 + c * t) / 2)[:, None] for c in (-1, 1)}
    blend = sum(ws[c] * outline(c * one, t) + wt[c] * outline(s, c * one) for c in (-1, 1))
    blend -= sum(ws[i] * wt[j] * outline(np.array([i]), np.array([j])) for i in (-1, 1) for j in (-1, 1))
    p[:, u], p[:, v] = blend.T
    return p


def _onto_rounded_outline(x, z, a, b, r):
    """Points ``(x, z)`` on the rectangle ``|x| = a`` or ``|z| = b``, moved along their ray
    from the centre onto the outline with corners rounded to ``r``: two ``(n,)`` arrays."""
    ax, az = np.abs(x), np.abs(z)
    corner = (ax > a - r) & (az > b - r)
    norm = np.hypot(ax, az)
    norm = np.where(norm > 0.0, norm, 1.0)
    cx, cz = a - r, b - r
    along = (ax * cx + az * cz) / norm
    # distance along the ray to the arc centred at (cx, cz)
    hit = along + np.sqrt(np.maximum(along * along - (cx * cx + cz * cz) + r * r, 0.0))
    ratio = np.where(corner, hit / norm, 1.0)
    return x * ratio, z * ratio


def rounded_reach(half_extent, half_other, radius, offset):
    """How far a rounded-rectangle section reaches along one of its axes.

    The section of :func:`round_section`: half extent ``half_extent`` along the axis asked
    about, ``half_other`` along the other, corners rounded to ``radius``. Returns the
    distance from the centre to the outline along the first axis, at ``offset`` along
    the other: ``half_extent`` on the flat part, less on the arc. Used to make a flat end
    meet a rounded bar.

    Parameters
    ----------
    half_extent, half_other, radius : float
    offset : (n,) float   ``|offset| <= half_other``

    Returns
    -------
    (n,) float
    """
    r = min(max(float(radius), 0.0), half_extent, half_other)
    e = np.minimum(np.abs(np.asarray(offset, dtype=np.float64)), half_other)
    into_arc = np.maximum(e - (half_other - r), 0.0)
    return half_extent - r + np.sqrt(np.maximum(r * r - into_arc * into_arc, 0.0))
