"""Oriented bounding boxes: fitting, one canonical frame, and conversions.

A box maps the unit cube ``u in [-0.5, 0.5]^3`` to ``center + R @ diag(size) @ u`` where
the columns of ``R`` are ``xdir, ydir, zdir`` (right-handed) and ``size`` holds full edge
lengths. Forms (see docs/design.md):

- StructureNet's 12 numbers: ``center(3), size(3), xdir(3), ydir(3)``;
- 10 numbers: ``center(3), size(3), quaternion (w, x, y, z)`` with ``w >= 0``;
- a 4x4 matrix ``[R diag(size) | center]``;
- 8 corners, in the order of :data:`UNIT_CORNERS`.

Canonical frame (applied to every fitted box): each box axis is given to the world axis
it is most aligned with (the permutation that maximises ``sum |R[k, p(k)]|``), ``xdir``
and ``ydir`` point to the positive side of world x and y, and ``zdir = xdir x ydir``.
Nearly axis-aligned parts, which most furniture parts are, thus get
``xdir ~ +x, ydir ~ +y`` and sizes that read as width, height, depth.
"""

import itertools
from dataclasses import dataclass

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry import rotations

#: Corners of the unit cube, x slowest: ``(-,-,-), (-,-,+), (-,+,-), ... (+,+,+)`` / 2.
UNIT_CORNERS = np.array(list(itertools.product((-0.5, 0.5), repeat=3)))

#: Default minimum edge length, as a fraction of the box's largest edge.
MIN_RELATIVE_SIZE = 1e-3


@dataclass(frozen=True)
class Box:
    """An oriented box.

    Attributes
    ----------
    center : (3,) float
    size : (3,) float      full edge lengths along xdir, ydir, zdir
    rotation : (3, 3) float  columns xdir, ydir, zdir; ``det = +1``
    """

    center: np.ndarray
    size: np.ndarray
    rotation: np.ndarray

    @property
    def xdir(self):
        return self.rotation[:, 0]

    @property
    def ydir(self):
        return self.rotation[:, 1]

    @property
    def zdir(self):
        return self.rotation[:, 2]

    @property
    def volume(self):
        return float(np.prod(self.size))

    # -- StructureNet's 12 numbers -----------------------------------------------------
    @classmethod
    def from_structurenet(cls, params, source="box"):
        """From ``center(3), size(3), xdir(3), ydir(3)``; ``zdir = xdir x ydir``.

        The directions are re-orthonormalised (Gram-Schmidt, xdir first), as stored boxes
        are often rounded to float32.
        """
        p = _finite_vector(params, 12, source)
        x = _unit(p[6:9], source)
        y = p[9:12] - (p[9:12] @ x) * x
        y = _unit(y, source)
        return cls(p[0:3].copy(), p[3:6].copy(), np.stack([x, y, np.cross(x, y)], axis=1))

    def to_structurenet(self):
        """``(12,) float``: center, size, xdir, ydir."""
        return np.concatenate([self.center, self.size, self.xdir, self.ydir])

    # -- 10 numbers with a quaternion ---------------------------------------------------
    @classmethod
    def from_quaternion_form(cls, params, source="box"):
        """From ``center(3), size(3), quaternion(w, x, y, z)``."""
        p = _finite_vector(params, 10, source)
        if np.linalg.norm(p[6:]) == 0:
            raise InputError(source, "zero quaternion")
        return cls(p[0:3].copy(), p[3:6].copy(), rotations.quaternion_to_matrix(p[6:]))

    def to_quaternion_form(self):
        """``(10,) float``: center, size, unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
        return np.concatenate([self.center, self.size, rotations.matrix_to_quaternion(self.rotation)])

    # -- 4x4 matrix ---------------------------------------------------------------------
    @classmethod
    def from_matrix(cls, matrix, source="box"):
        """From a 4x4 matrix mapping the unit cube onto the box (no shear allowed)."""
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.isfinite(m).all():
            raise InputError(source, f"expected a finite 4x4 matrix, got shape {m.shape}")
        size = np.linalg.norm(m[:3, :3], axis=0)
        if (size <= 0).any():
            raise InputError(source, "matrix has a zero column")
        rot = m[:3, :3] / size
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-9) or np.linalg.det(rot) < 0:
            raise InputError(source, "matrix is not a rotation times a positive scale")
        return cls(m[:3, 3].copy(), size, rot)

    def to_matrix(self):
        """``(4, 4) float`` mapping unit-cube points (homogeneous) into the box."""
        m = np.eye(4)
        m[:3, :3] = self.rotation * self.size
        m[:3, 3] = self.center
        return m

    # -- corners ------------------------------------------------------------------------
    @classmethod
    def from_corners(cls, corners, source="box"):
        """From 8 corners in the order of :data:`UNIT_CORNERS`."""
        c = np.asarray(corners, dtype=np.float64)
        if c.shape != (8, 3) or not np.isfinite(c).all():
            raise InputError(source, f"expected finite (8, 3) corners, got shape {c.shape}")
        # corner index bit 2 = x, bit 1 = y, bit 0 = z (x slowest)
        axes = np.stack([c[4] - c[0], c[2] - c[0], c[1] - c[0]], axis=1)
        size = np.linalg.norm(axes, axis=0)
        if (size <= 0).any():
            raise InputError(source, "corners collapse an edge")
        return cls(c.mean(axis=0), size, axes / size)

    def corners(self):
        """``(8, 3) float`` in the order of :data:`UNIT_CORNERS`."""
        return self.from_unit_cube(UNIT_CORNERS)

    # -- mapping points -----------------------------------------------------------------
    def from_unit_cube(self, points):
        """Map ``(n, 3)`` points of the unit cube ``[-0.5, 0.5]^3`` into the box."""
        return np.asarray(points, dtype=np.float64) @ (self.rotation * self.size).T + self.center

    def to_unit_cube(self, points):
        """Inverse of :meth:`from_unit_cube`, ``(n, 3) -> (n, 3)``."""
        local = (np.asarray(points, dtype=np.float64) - self.center) @ self.rotation
        return local / self.size

    def place_template(self, template_vertices, half_extent=0.25):
        """Place template vertices (a cube ``[-h, h]^3``) into the box, ``(n, 3) -> (n, 3)``."""
        return self.from_unit_cube(np.asarray(template_vertices) / (2.0 * half_extent))

    def contains(self, points, tol=1e-9):
        """``(n,) bool``: which points lie inside the box (up to ``tol`` in unit-cube units)."""
        return (np.abs(self.to_unit_cube(points)) <= 0.5 + tol).all(axis=1)


def canonical_frame(rotation, size):
    """Reorder and re-sign a box frame by the module's canonical rule.

    Parameters
    ----------
    rotation : (3, 3) float   columns are the box axes (any order, any signs)
    size : (3,) float         edge lengths along those columns

    Returns
    -------
    rotation : (3, 3) float   right-handed, canonical
    size : (3,) float         permuted alike
    """
    rotation = np.asarray(rotation, dtype=np.float64)
    size = np.asarray(size, dtype=np.float64)
    best, best_score = None, -np.inf
    # perm[w] = which box axis becomes world axis w; first maximum wins (deterministic)
    for perm in itertools.permutations(range(3)):
        score = sum(abs(rotation[w, perm[w]]) for w in range(3))
        if score > best_score + 1e-12:
            best, best_score = perm, score
    r = rotation[:, best].copy()
    s = size[list(best)].copy()
    for k in (0, 1):
        if _sign_key(r[:, k], k) < 0:
            r[:, k] = -r[:, k]
    r[:, 2] = np.cross(r[:, 0], r[:, 1])
    r[np.abs(r) < 1e-15] = 0.0  # print axis-aligned frames as exact 0s and 1s
    return r, s


def fit_obb(points, min_relative_size=MIN_RELATIVE_SIZE, min_size=1e-9, source="points"):
    """Fit a near-minimal-volume oriented box to points (or mesh vertices).

    The box minimises volume over the convex hull's face orientations (trimesh's
    ``oriented_bounds``); coplanar, collinear and single-point sets are handled, and
    the frame is made canonical (:func:`canonical_frame`). Points are sorted first, so
    the result does not depend on their order.

    Parameters
    ----------
    points : (n, 3) float
    min_relative_size : float
      Edges shorter than this fraction of the longest edge are grown to it (flat parts
      keep a thickness, so a template placed in the box stays a volume).
    min_size : float
      Absolute lower bound on every edge (a single point gets a tiny cube).

    Returns
    -------
    box : Box
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(source, f"points must be (n, 3), got {p.shape}")
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        raise InputError(source, "no finite points to fit a box to")
    p = sorted_unique(p)  # independent of input order
    box = _tight_box(p)
    floor = max(min_size, min_relative_size * box.size.max())
    return Box(box.center, np.maximum(box.size, floor), box.rotation)


def hull_points(points, source="points"):
    """The points a box fit depends on: the convex hull's vertices, sorted, unique.

    :func:`fit_obb` of them is :func:`fit_obb` of ``points`` (a box is bounded by the hull,
    and its orientation is searched over the hull), and the hull of a union of sets is
    the hull of their hulls' vertices: a parent's box can be fitted from its children's
    hull points, a few hundred, instead of every vertex below it.

    Parameters
    ----------
    points : (n, 3) float   non-finite rows are dropped

    Returns
    -------
    hull : (k, 3) float
      Lexicographically sorted; flat sets give the hull of their plane, collinear or
      single points all unique points.
    """
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(source, f"points must be (n, 3), got {p.shape}")
    p = sorted_unique(p[np.isfinite(p).all(axis=1)])
    if len(p) <= 4:
        return p
    try:
        return p[np.sort(ConvexHull(p).vertices)]
    except (QhullError, ValueError):  # flat: take the hull within the plane
        pass
    centered = p - p.mean(axis=0)
    _, spread, vt = np.linalg.svd(centered, full_matrices=False)
    if spread[1] <= 1e-9 * spread[0]:
        return p
    try:
        return p[np.sort(ConvexHull(centered @ vt[:2].T).vertices)]
    except (QhullError, ValueError):
        return p


def sorted_unique(points):
    """``(k, 3)``: the distinct rows of ``(n, 3)`` points in lexicographic order.

    The rows of ``np.unique(points, axis=0)``, several times faster (a lexsort on three
    float keys instead of a sort on a structured view).
    """
    p = np.asarray(points, dtype=np.float64)
    if len(p) == 0:
        return p.reshape(0, 3)
    p = p[np.lexsort(p.T[::-1])]
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = (p[1:] != p[:-1]).any(axis=1)
    return p[keep]


def pca_obb(points, source="points"):
    """The PCA box (axes of the covariance, centred at the box middle) for comparison.

    StructureNet fitted this; its axes do not minimise volume. Same canonical frame.
    """
    p = np.asarray(points, dtype=np.float64)
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        raise InputError(source, "no finite points to fit a box to")
    _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=True)
    rotation = _right_handed(vt.T)
    return _box_in_frame(p, rotation)


#: Points whose spread across their best plane is below this fraction of the largest
#: spread are flat: their box is the minimum-area rectangle in that plane.
FLAT_RELATIVE_SPREAD = 1e-6


def _tight_box(p):
    """Minimal-volume box of sorted unique points, canonical frame, no size floor."""
    spread = np.linalg.svd(p - p.mean(axis=0), compute_uv=False) if len(p) > 1 else np.zeros(3)
    scale = max(spread[0], 1e-300)
    rank = int((spread > 1e-9 * scale).sum()) if spread[0] > 0 else 0
    if rank >= 2 and spread[2] <= FLAT_RELATIVE_SPREAD * scale:
        # flat: the volume search degenerates (every box has zero volume), so minimise the
        # area in the plane instead; the thickness is the spread across it
        return _box_in_frame(p, _flat_frame(p))
    if rank >= 2:
        import trimesh

        try:
            with np.errstate(invalid="ignore", divide="ignore"):  # flat hulls have zero volume
                to_origin, _ = trimesh.bounds.oriented_bounds(_orientation_points(p), ordered=False)
            # the frame comes from a reduced hull; the box itself bounds every point
            return _box_in_frame(p, _right_handed(np.linalg.inv(to_origin)[:3, :3]))
        except Exception:  # qhull can still fail on nearly degenerate sets; PCA is safe
            pass
    if len(p) > 1:
        _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=True)
        rotation = _right_handed(vt.T)
    else:
        rotation = np.eye(3)
    return _box_in_frame(p, rotation)


#: Hull vertices above this are thinned before the orientation search (its cost grows
#: with the hull's faces: 1 s for a smooth 20k-triangle part, 0.2 s thinned, volume within 0.3%).
MAX_HULL_POINTS = 600
#: Points above this are sampled (deterministically) before the hull is taken.
MAX_ORIENTATION_INPUT = 20000


def _orientation_points(p):
    """Points whose hull's face orientations are searched: the hull's vertices, thinned
    on a grid (coarsened until at most MAX_HULL_POINTS remain) for smooth, dense parts."""
    from scipy.spatial import ConvexHull, QhullError

    if len(p) > MAX_ORIENTATION_INPUT:  # a smooth million-vertex part is all hull: sample it
        p = p[np.random.default_rng(0).choice(len(p), MAX_ORIENTATION_INPUT, replace=False)]
    try:
        hull = p[ConvexHull(p).vertices]
    except (QhullError, ValueError):
        return p
    if len(hull) <= MAX_HULL_POINTS:
        return hull
    # a surface of extent e holds about (e / cell)^2 cells: start near the target count
    cell = np.ptp(hull, axis=0).max() / (2.0 * np.sqrt(MAX_HULL_POINTS))
    thinned = hull
    while len(thinned) > MAX_HULL_POINTS:
        _, keep = np.unique(np.floor(hull / cell), axis=0, return_index=True)
        thinned = hull[np.sort(keep)]
        cell *= 1.5
    return thinned


def _flat_frame(p):
    """Frame ``(3, 3)`` of the minimum-area rectangle of nearly coplanar points in their
    plane (rotating calipers: one side of the optimum lies along a hull edge), the plane
    normal as the third axis."""
    from scipy.spatial import ConvexHull, QhullError

    centered = p - p.mean(axis=0)
    _, _, vt = np.linalg.svd(centered, full_matrices=True)
    q = centered @ vt[:2].T
    try:
        hull = q[ConvexHull(q).vertices]
    except (QhullError, ValueError):
        hull = q
    edges = np.roll(hull, -1, axis=0) - hull
    edges = edges[np.linalg.norm(edges, axis=1) > 0]
    best, best_area = np.array([1.0, 0.0]), np.inf
    for e in edges / np.linalg.norm(edges, axis=1, keepdims=True):
        local = hull @ np.stack([e, [-e[1], e[0]]], axis=1)
        area = float(np.prod(np.ptp(local, axis=0)))
        if area < best_area * (1.0 - 1e-12):
            best, best_area = e, area
    u = best @ vt[:2]
    v = np.array([-best[1], best[0]]) @ vt[:2]
    return _right_handed(np.stack([u, v, np.cross(u, v)], axis=1))


def _box_in_frame(p, rotation):
    """The tight box of points in a fixed frame, with the canonical frame applied."""
    local = p @ rotation
    lo, hi = local.min(axis=0), local.max(axis=0)
    center = rotation @ ((lo + hi) / 2.0)
    r, s = canonical_frame(rotation, hi - lo)
    return Box(center, s, r)


def _right_handed(r):
    r = np.array(r, dtype=np.float64)
    u, _, vt = np.linalg.svd(r)  # re-orthonormalise
    r = u @ vt
    if np.linalg.det(r) < 0:
        r[:, 2] = -r[:, 2]
    return r


def _sign_key(v, preferred):
    """Sign that makes ``v`` point to the positive side of world axis ``preferred``.

    Ties (``v`` perpendicular to that axis) fall to the first non-zero component.
    """
    if abs(v[preferred]) > 1e-12:
        return np.sign(v[preferred])
    nz = np.flatnonzero(np.abs(v) > 1e-12)
    return np.sign(v[nz[0]]) if len(nz) else 1.0


def _finite_vector(params, n, source):
    p = np.asarray(params, dtype=np.float64).ravel()
    if p.shape != (n,) or not np.isfinite(p).all():
        raise InputError(source, f"expected {n} finite numbers, got {np.asarray(params).size}")
    return p


def _unit(v, source):
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise InputError(source, "zero-length box direction")
    return v / n
