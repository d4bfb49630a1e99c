"""Where the fit starts: the template placed in the part's box, bent along its centre curve,
following its cross-sections, or mapped onto a flat part's outline; the outline and
sharp-edge helpers those placements and the fit read.

A placement is a function from template-level vertices ``(n, 3)`` (a cube
``[-0.25, 0.25]^3``) to placed ones ``(n, 3)`` in the part's normalised, box-centred frame.
"""

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from acapkit.geometry import rotations
from acapkit.geometry.cube import HALF_EXTENT
from acapkit.geometry.template import get_template
from acapkit.registration.folds import _folded_faces, _untangle
from acapkit.registration.levels import _level
from acapkit.registration.mesh import _face_normals


class _SampleDistance:
    """Symmetric mean nearest-neighbour distance between placed vertices and up to
    ``probes`` of the target samples (vertices to samples and back): how well a
    placement covers the part, cheaply."""

    def __init__(self, samples, probes=3000):
        self.probe = samples[:: max(1, len(samples) // probes)]
        self.tree = cKDTree(self.probe)

    def __call__(self, x):
        return 0.5 * (self.tree.query(x)[0].mean() + cKDTree(x).query(self.probe)[0].mean())

    def uncovered(self, x, percentile=99.0):
        """How far the samples farthest from the placed vertices ``x`` are: a percentile of
        the samples' distances to their nearest vertex."""
        return float(np.percentile(cKDTree(x).query(self.probe)[0], percentile))


#: A bent start must leave no sample much farther from it than the box does: its 99th
#: percentile sample-to-vertex distance at most this times the box's (measured: 0.7-1.0 on
#: the bent parts, 4.4 on a T, whose centre curve runs through two of its three arms).
COVERAGE = 1.5


def _start(samples, rotation, size, B, distance, ratio, reflex=lambda: False, coverage=COVERAGE):
    """The first level's placement: the template in the box, bent along the part, or
    following the part's profile.

    The bent placement (:func:`_bent_placement`) is taken when its ``distance`` to the
    part (a :class:`_SampleDistance`) is below ``ratio`` times the straight box's and it
    covers the part about as well as the box (:data:`COVERAGE`), so straight parts keep
    the box start. Where it is closer but leaves part of the part uncovered (a branching
    part: a T), the box following the part's cross-sections along one of its axes
    (:func:`_profile_placement`) is tried under the same tests, and must not fold. Where
    the bent placement covers the part but the part has a sharp concave edge (``reflex()``,
    asked only then: an L's inner corner, which the bent placement rounds off, as it
    rounds the outer one), the profile is tried too, and taken where it is also closer
    than the bent placement: its 160 slabs' extents eroded by one slab, along the axis
    whose profile runs least sideways (the L's leg: 1.7 times its height against 2.0
    along the arm; the rows that run along the profile's step crowd on the side that does
    not step, and fewer crowd there). With 240 slabs (a 1.25 mm step instead of 1.9 mm)
    the crowded rows' gradients kept a determinant of about 2e-3, which the bounded
    encoding's correction would turn inside out, so the L-corner's round trip came to
    5-7e-3 at five sampling seeds of eight (2.5e-3, the tolerance, at every one now); the
    closer axis is a matter of 1-3% and changes with the seed. ``coverage`` replaces
    :data:`COVERAGE` (a part with open sheets: infinite, see ``fit.register``).

    Returns
    -------
    place : callable   template-level vertices ``(n, 3)`` -> placed ``(n, 3)``
    name : str         "box", "bent" or "profile"
    """

    def placed(p):
        return p @ B.T

    if not ratio > 0:
        return placed, "box"
    bent = _bent_placement(samples, rotation, size)
    if bent is None:
        return placed, "box"
    t = get_template().vertices
    box, curved = placed(t), bent(t)
    box_distance, box_uncovered = distance(box), distance.uncovered(box)
    bent_distance = distance(curved)
    if not bent_distance < ratio * box_distance:
        return placed, "box"
    if distance.uncovered(curved) <= coverage * box_uncovered:
        if reflex():
            profile = _closest_profile(
                samples, rotation, size, distance, bent_distance, box_uncovered, True, sections=160, erode=1
            )
            if profile is not None:
                return profile, "profile"
        return bent, "bent"
    profile = _closest_profile(samples, rotation, size, distance, ratio * box_distance, box_uncovered)
    return (placed, "box") if profile is None else (profile, "profile")


def _closest_profile(samples, rotation, size, distance, limit, box_uncovered, shortest=False, **profile):
    """The closest of the three axes' (relaxed) profile placements
    (:func:`_profile_placement` with ``profile``'s settings) whose ``distance`` is below
    ``limit``, which covers the part about as well as the box (:data:`COVERAGE`) and folds
    nothing; None where none does. ``shortest``: of those, the one whose profile runs
    least sideways (its arc length over its height) instead of the closest."""
    t = get_template().vertices
    best, best_key = None, np.inf
    for axis in range(3):
        raw = _profile_placement(samples, rotation, size, axis, **profile)
        placement = _relaxed(raw)
        x = placement(t)
        d = distance(x)
        key = raw.arc if shortest else d
        if d < limit and key < best_key and distance.uncovered(x) <= COVERAGE * box_uncovered:
            if not _folded_faces(_level(30), x).any():
                best, best_key = placement, key
    return best


def _relaxed(place):
    """A placement whose folded faces' vertices are smoothed until none is folded
    (:func:`_untangle` with no rings and no projection: the profile's reflex corners fold
    the one-rings of the box's edge vertices there, 24 faces on the T, which three steps
    undo; with the untangle's three rings and re-projection onto the samples' planes they
    became 162)."""

    def placed(p):
        level = _level(int(round(np.sqrt((len(p) - 2) / 6.0))))  # 6 s^2 + 2 vertices
        return _untangle(place(p), level, lambda q: q, rings=0)[0]

    return placed


def _profile_placement(samples, rotation, size, axis, sections=240, passes=0, grid=2001, erode=0):
    """The box following the part's cross-sections along one of its axes, as a placement
    function: the samples are cut into ``sections`` equal slabs across ``axis``, each
    slab's extent along the box's other two axes taken (and smoothed over neighbouring
    slabs by ``passes`` of a 1/4, 1/2, 1/4 filter), and the template's cross-sections
    stretched onto the extents (interpolated linearly between slab centres). The
    template's rows go along ``axis`` by the **arc length of the profile** (the height and
    the fastest-moving extent bound together, on ``grid`` heights), not by height: where
    the part widens abruptly (under a T's bar) the profile runs across, and the box's sides
    get rows there to cover the underside, instead of one row gap spanning it. Across
    ``axis`` each cross-section is an axis-aligned scaling, so the map keeps every face's
    orientation where it is smooth; at reflex corners the box's edge vertices fold
    (:func:`_relaxed` smooths them).

    A slab's extent is its samples' widest, so a step in the profile (a face across
    ``axis``) lands up to one slab into the narrower side: the L's arm top lies exactly
    on a slab boundary (4/30 of the height at 240 slabs), all its samples fall into the
    first slab of the leg, and the arm came out a slab (1.25 mm) too high, its rows
    interpolated up to 1.9 mm above it. ``erode`` passes take each slab's extent no wider
    than the narrower of its neighbours' (the min filter on the upper extents, the max
    on the lower), which puts such a step back between the two slabs it lies between (the
    reflex-edge start, :func:`_start`; the T's start keeps 0).

    Parameters
    ----------
    samples : (s, 3) float   the part's surface samples, in the box-centred frame
    rotation, size           the box's axes (columns) and edge lengths in that frame
    axis : int               which box axis to follow the part along
    """
    local = samples @ rotation
    half = 0.5 * size[axis]
    others = [i for i in range(3) if i != axis]
    slab = np.clip(((local[:, axis] + half) / (2.0 * half) * sections).astype(np.int64), 0, sections - 1)
    used = np.unique(slab)
    lo = np.array([local[slab == k][:, others].min(axis=0) for k in used])
    hi = np.array([local[slab == k][:, others].max(axis=0) for k in used])
    for _ in range(erode):  # each slab's extent no wider than its neighbours' (below)
        lo[1:-1] = np.maximum(lo[1:-1], np.maximum(lo[:-2], lo[2:]))
        hi[1:-1] = np.minimum(hi[1:-1], np.minimum(hi[:-2], hi[2:]))
    lo, hi = _smooth_rows(lo, passes), _smooth_rows(hi, passes)
    centres = np.concatenate([[-half], -half + (used + 0.5) * (2.0 * half / sections), [half]])
    lo, hi = np.vstack([lo[:1], lo, lo[-1:]]), np.vstack([hi[:1], hi, hi[-1:]])

    height = np.linspace(-half, half, grid)
    moves = [np.abs(np.diff(np.interp(height, centres, e[:, n]))) for e in (lo, hi) for n in range(2)]
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(height), np.max(moves, axis=0)))])

    def place(p):
        q = np.empty_like(p)
        u = (p[:, axis] + HALF_EXTENT) / (2.0 * HALF_EXTENT)
        q[:, axis] = np.interp(u * arc[-1], arc, height)
        for n, o in enumerate(others):
            a, b = np.interp(q[:, axis], centres, lo[:, n]), np.interp(q[:, axis], centres, hi[:, n])
            q[:, o] = a + (p[:, o] + HALF_EXTENT) / (2.0 * HALF_EXTENT) * (b - a)
        return q @ rotation.T

    place.arc = float(arc[-1] / (2.0 * half))  # 1: the profile never runs sideways
    return place


def _smooth_rows(rows, passes):
    """``rows`` ``(k, d)`` after ``passes`` of the 1/4, 1/2, 1/4 filter, the two end rows kept."""
    rows = rows.copy()
    for _ in range(passes):
        rows[1:-1] = 0.25 * rows[:-2] + 0.5 * rows[1:-1] + 0.25 * rows[2:]
    return rows


def _bent_placement(samples, rotation, size, points=1500, sections=16, k=8):
    """The box bent along the part's centre curve, as a placement function, or None.

    The centre curve is found spectrally: the Fiedler vector of a k-nearest-neighbour
    graph over ``points`` samples orders an elongated part from one end to the other
    (its level sets are cross-sections, even round a bend or an L's corner), and the
    centroids of ``sections`` equal-count slices of that order, lightly smoothed and
    extended to the extreme samples at both ends, give a polyline. The box's longest
    axis is mapped along it by arc length, its other two axes along a frame
    parallel-transported from the box's (so a straight part gets its box back, and a
    planar bend keeps the axis normal to its plane), scaled to the median cross-section
    half extents. Positions and frames are interpolated linearly between polyline
    vertices, so the placement is continuous and, where the curve bends less than the
    cross-section is wide, free of fold-overs.

    Parameters
    ----------
    samples : (s, 3) float       the part's surface samples (normalised frame)
    rotation : (3, 3) float      the box's axes (columns)
    size : (3,) float            its edge lengths in the same units

    Returns
    -------
    callable or None
      template-level vertices (a cube ``[-0.25, 0.25]^3``) ``(n, 3)`` -> ``(n, 3)``; None
      where the samples' graph is disconnected or the spectral order is not usable.
    """
    P = samples[:: max(1, len(samples) // points)]
    m = len(P)
    if m < 4 * sections or m <= k:
        return None
    _, nearest = cKDTree(P).query(P, k=k + 1)
    W = sp.csr_matrix((np.ones(m * k), (np.repeat(np.arange(m), k), nearest[:, 1:].ravel())), shape=(m, m))
    W = W.maximum(W.T)
    if connected_components(W, directed=False)[0] != 1:
        return None
    degree = sp.diags(np.asarray(W.sum(axis=1)).ravel()).tocsc()
    a = int(np.argmax(size))
    axis = rotation[:, a]
    ramp = P @ axis  # each sample's position along the box's long axis
    try:  # generalised Fiedler vector: L f = lambda D f, second smallest; ARPACK's own start
        # vector is random and advances from call to call, so the same part registered twice
        # in one process differed by 1e-6 (the ramp along the box's long axis is fixed)
        values, vectors = spla.eigsh((degree - W).tocsc(), k=2, M=degree, sigma=-1e-6, which="LM", v0=ramp)
    except (spla.ArpackError, RuntimeError):
        return None
    fiedler = vectors[:, np.argsort(values)[1]]
    if ramp @ (fiedler - fiedler.mean()) < 0:
        fiedler = -fiedler  # the curve runs from the box's -axis end to its +axis end
    section = np.empty(m, dtype=np.int64)
    section[np.argsort(fiedler, kind="stable")] = np.arange(m) * sections // m
    count = np.bincount(section, minlength=sections)
    c = np.stack([np.bincount(section, P[:, i], sections) for i in range(3)], axis=1) / count[:, None]
    c = _smooth_rows(c, 2)
    t0, t1 = _unit(c[1] - c[0]), _unit(c[-1] - c[-2])
    e0 = max(0.0, -float(((P[section == 0] - c[0]) @ t0).min()))
    e1 = max(0.0, float(((P[section == sections - 1] - c[-1]) @ t1).max()))
    c = np.vstack([c[0] - e0 * t0, c, c[-1] + e1 * t1])
    seg = np.diff(c, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    if not (seg_len > 0).all():
        return None
    arclen = np.concatenate([[0.0], np.cumsum(seg_len)])
    tangent = seg / seg_len[:, None]
    vertex_tangent = np.vstack([tangent[:1], [_unit(t) for t in tangent[:-1] + tangent[1:]], tangent[-1:]])
    frames = [_min_rotation(axis, vertex_tangent[0])]
    for i in range(1, len(vertex_tangent)):
        frames.append(_min_rotation(vertex_tangent[i - 1], vertex_tangent[i]))
    if any(f is None for f in frames):
        return None  # the curve turns back on itself
    frames = np.array(frames)
    frames[0] = frames[0] @ rotation
    for i in range(1, len(frames)):
        frames[i] = frames[i] @ frames[i - 1]
    # cross-section half extents: each curve vertex's largest sample offsets, the median
    others = [i for i in range(3) if i != a]
    near = cKDTree(c).query(P)[1]
    local = np.einsum("nji,nj->ni", frames[near], P - c[near])[:, others]
    extent = np.zeros((len(c), 2))
    np.maximum.at(extent, near, np.abs(local))
    half = np.median(extent[np.bincount(near, minlength=len(c)) > 0], axis=0)

    def place(p):
        s = np.clip((p[:, a] + HALF_EXTENT) / (2.0 * HALF_EXTENT), 0.0, 1.0) * arclen[-1]
        i = np.clip(np.searchsorted(arclen, s, side="right") - 1, 0, len(seg) - 1)
        u = ((s - arclen[i]) / seg_len[i])[:, None]
        frame = (1.0 - u)[:, :, None] * frames[i] + u[:, :, None] * frames[i + 1]
        q = np.zeros_like(p)
        q[:, others] = p[:, others] / HALF_EXTENT * half
        return c[i] + u * seg[i] + np.einsum("nij,nj->ni", frame, q)

    return place


def _min_rotation(a, b):
    """The rotation ``(3, 3)`` taking unit ``a`` to unit ``b`` about ``a x b``; None if opposite."""
    v = np.cross(a, b)
    cos = float(a @ b)
    if cos < -1.0 + 1e-9:
        return None
    K = rotations.skew(v)
    return np.eye(3) + K + K @ K / (1.0 + cos)


def _unit(v):
    return v / max(float(np.linalg.norm(v)), 1e-300)


def _radial_placement(vertices, faces, rotation, size, B, corner_push=0.005, on_box=0.01):
    """The box mapped onto a flat part's outline, as a placement function, or None where
    the outline is not star-shaped from the box's centre (holes are spanned: :func:`_outer_loop`)
    or is the box's own rectangle: every outline edge within ``on_box`` of the box's
    in-plane half sizes from its sides (a rectangular panel, a glass top: the map only
    bends the thin template's rows towards the corners, which folded 21-25 faces of
    PartNet-Mobility quads 6.6 and 4.2 times longer than wide; from the box they register
    fold-free).

    In the plane, the box's rectangle is mapped onto the ellipse inscribed in it by the
    square-to-disc "elliptical grid" map ``(u sqrt(1 - v^2 / 2), v sqrt(1 - u^2 / 2))``
    (smooth inside: a plain radial map has a kink along the box's diagonals, where it
    folded 9-12 faces of the thin template), then along the rays from the box's centre
    onto the outline; across the plane nothing moves. Where the outline is star-shaped
    (every ray meets it once) the scale per ray is positive and continuous, no face
    turns over, and the box's sides land on the outline. The four corner columns go
    ``corner_push`` beyond it: a corner triangle of a cap has its three vertices on the
    rim, and on one straight edge of the outline it would have no area.

    Parameters
    ----------
    vertices : (n, 3) float   the part, in the box-centred normalised frame
    faces : (m, 3) int
    rotation, size : the box's axes (columns) and edge lengths in that frame
    B : (3, 3) float          the template-to-box placement
    """
    k = int(np.argmin(size))
    plane = [i for i in range(3) if i != k]
    a, b, _ = _outline_edges(vertices, faces, rotation[:, k])
    if len(a) < 3:
        return None
    a, b = _outer_loop((a @ rotation)[:, plane], (b @ rotation)[:, plane])
    half = 0.5 * size[plane]
    if _on_rectangle(a, half, on_box) and _on_rectangle(b, half, on_box) and _on_rectangle(0.5 * (a + b), half, on_box):
        return None
    origin = np.zeros(2)

    def onto_outline(p):
        """In-plane positions on the inscribed ellipse, whether each one's ray meets the
        outline once, and the scale factor onto it."""
        u = np.clip(p[:, plane] / HALF_EXTENT, -1.0, 1.0)
        e = u * np.sqrt(1.0 - 0.5 * u[:, ::-1] ** 2) * half
        r = np.linalg.norm(e, axis=1)
        d = e / np.maximum(r, 1e-300)[:, None]
        t_outline, t_far = _ray_hits_2d(origin, d, a, b)
        inside = r > 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            once = np.isfinite(t_outline) & (t_far - t_outline <= 1e-9 * t_outline)
            factor = np.where(inside, t_outline * np.sqrt(((d / half) ** 2).sum(axis=1)), 1.0)
        corner = (np.abs(u) >= 1.0 - 1e-9).all(axis=1)
        return e, inside & ~once, np.where(corner, 1.0 + corner_push, 1.0) * factor

    if onto_outline(get_template().vertices)[1].any():
        return None

    def place(p):
        e, _, factor = onto_outline(p)
        x = p @ B.T @ rotation
        x[:, plane] = e * factor[:, None]
        return x @ rotation.T

    return place


def _on_rectangle(points, half, tolerance):
    """Whether every point ``(k, 2)`` lies within ``tolerance`` of the half sizes ``half``
    ``(2,)`` from a side of the rectangle ``[-half, half]``."""
    gap = np.min(np.abs(np.abs(points) - half) / np.maximum(half, 1e-300), axis=1)
    return bool((gap <= tolerance).all())


def _outer_loop(a, b):
    """The outline's segments ``a -> b`` ``(e, 2)`` that bound the part from outside.

    The outline of a flat part with holes (a ring) is several closed loops; the box is
    mapped onto the outer one and spans the holes (the template is a closed surface:
    every fold-free fit of it does). Loops are the connected pieces of the segments;
    the outer one is the widest, and the others are holes if their bounding boxes lie in
    its own. Otherwise (separate pieces side by side) all segments are returned, and no
    ray from the centre meets them once.
    """
    ends, ids = np.unique(np.round(np.vstack([a, b]), 12), axis=0, return_inverse=True)
    ids = ids.ravel()
    n = len(a)
    graph = sp.coo_matrix((np.ones(n), (ids[:n], ids[n:])), shape=(len(ends), len(ends)))
    count, piece = connected_components(graph, directed=False)
    if count == 1:
        return a, b
    loop = piece[ids[:n]]
    lo = np.array([a[loop == i].min(axis=0) for i in range(count)])
    hi = np.array([a[loop == i].max(axis=0) for i in range(count)])
    outer = int(np.argmax((hi - lo).prod(axis=1)))
    if not ((lo >= lo[outer]).all() and (hi <= hi[outer]).all()):
        return a, b
    return a[loop == outer], b[loop == outer]


def _ray_hits_2d(origin, directions, a, b, chunk_entries=2**21):
    """Where the rays ``origin + t d`` (``d`` unit ``(k, 2)``, ``t > 0``) cross the
    segments ``a -> b`` ``(m, 2)``, ends included.

    Returns
    -------
    near, far : (k,) float   the nearest and farthest crossing (inf, -inf: none); equal
                             where a ray crosses once (at a shared end: twice, at one t)
    """
    e, w = b - a, a - origin
    near, far = np.full(len(directions), np.inf), np.full(len(directions), -np.inf)
    chunk = max(1, chunk_entries // max(len(a), 1))  # rays per pass: (rays, segments) arrays of 16 MiB
    for lo in range(0, len(directions), chunk):
        d = directions[lo : lo + chunk, None, :]
        den = d[..., 0] * e[:, 1] - d[..., 1] * e[:, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (w[:, 0] * e[:, 1] - w[:, 1] * e[:, 0]) / den
            s = (w[:, 0] * d[..., 1] - w[:, 1] * d[..., 0]) / den
        hit = (t > 0) & (s >= -1e-12) & (s <= 1.0 + 1e-12)
        near[lo : lo + chunk] = np.where(hit, t, np.inf).min(axis=1)
        far[lo : lo + chunk] = np.where(hit, t, -np.inf).max(axis=1)
    return near, far


def _outline_edges(vertices, faces, axis):
    """The outline of a flat mesh seen along ``axis``: edges whose faces all lie on one
    side of them, once each, as end points ``a, b`` ``(e, 3)`` and ``side`` ``(e,)``, the
    sign of ``((b - a) x (faces' side)) . axis``."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    opposite = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]])
    key = np.sort(e, axis=1)  # sides relative to each edge's one direction
    a, b = vertices[key[:, 0]], vertices[key[:, 1]]
    side = np.sign(np.cross(b - a, vertices[opposite] - a) @ axis)
    _, group = np.unique(key, axis=0, return_inverse=True)
    group = group.ravel()
    lo = np.full(group.max() + 1, np.inf)
    hi = np.full(group.max() + 1, -np.inf)
    np.minimum.at(lo, group, side)
    np.maximum.at(hi, group, side)
    outline = np.flatnonzero(lo[group] == hi[group])
    outline = outline[np.unique(group[outline], return_index=True)[1]]  # one half-edge per edge
    return a[outline], b[outline], side[outline]


def _outline_samples(vertices, faces, axis, count, seed):
    """Points ``(c, 3)`` on the outline of a flat mesh seen along ``axis``
    (:func:`_outline_edges`), by length, and their outward in-plane normals."""
    a, b, s = _outline_edges(vertices, faces, axis)
    if len(a) == 0 or count <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    length = np.linalg.norm(b - a, axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(a), size=count, p=length / length.sum())
    t = rng.uniform(0.0, 1.0, count)[:, None]
    out = np.cross(b - a, axis) * s[:, None]  # in the plane, away from the faces
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-300)
    return a[pick] + t * (b[pick] - a[pick]), out[pick]


def _manifold_edges(faces):
    """The edges of exactly two faces: the ``(3m, 2)`` half-edges (face ``k``'s are rows
    ``k``, ``m + k``, ``2m + k``), each half-edge's face, and for each such edge its two
    half-edges (``first``, ``second``: indices into them)."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    owner = np.tile(np.arange(len(faces)), 3)
    _, group, count = np.unique(np.sort(half, axis=1), axis=0, return_inverse=True, return_counts=True)
    group = group.ravel()
    order = np.argsort(group, kind="stable")
    order = order[count[group[order]] == 2]  # each manifold edge's two half-edges, adjacent
    return half, owner, order[0::2], order[1::2]


def _sharp_edge_points(vertices, faces, face_normals, angle, spacing):
    """Points ``(k, 3)`` every ``spacing`` along the part's sharp edges: edges of exactly
    two faces whose outward normals turn by more than ``angle`` degrees (convex or
    concave); none where the mesh has no such edge."""
    half, owner, first, second = _manifold_edges(faces)
    e = np.sort(half, axis=1)
    cos = np.einsum("ij,ij->i", face_normals[owner[first]], face_normals[owner[second]])
    sharp = first[cos < np.cos(np.radians(angle))]
    a, b = vertices[e[sharp, 0]], vertices[e[sharp, 1]]
    k = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / spacing)).astype(np.int64)
    edge = np.repeat(np.arange(len(k)), k)
    t = (np.arange(len(edge)) - np.repeat(np.cumsum(k) - k, k) + 0.5) / k[edge]
    return a[edge] + t[:, None] * (b[edge] - a[edge])


#: A part has a reflex edge where two faces turn inwards by more than this (degrees).
REFLEX_EDGE = 45.0


def _has_reflex_edge(vertices, faces, face_normals, angle=REFLEX_EDGE):
    """Whether the part has a sharp concave edge (the L's inner corner): an edge of two
    faces whose outward normals turn by more than ``angle`` degrees, with the second
    face's far corner on the outer side of the first face's plane. Only edges whose two
    faces, turned outward, run along it in opposite directions count: in a face soup
    wound one way and another, a face the outward vote got wrong would make its
    neighbours' edges read as folded back (the leg soup: twelve edges, turning 135-180
    degrees)."""
    faces = np.asarray(faces)
    half, owner, first, second = _manifold_edges(faces)
    if len(first) == 0:
        return False
    flip = np.einsum("ij,ij->i", _face_normals(vertices, faces), face_normals) < 0
    a = np.where(flip[owner[first], None], half[first, ::-1], half[first])
    b = np.where(flip[owner[second], None], half[second, ::-1], half[second])
    consistent = (a[:, 0] == b[:, 1]) & (a[:, 1] == b[:, 0])
    n1, n2 = face_normals[owner[first]], face_normals[owner[second]]
    turned = np.einsum("ij,ij->i", n1, n2) < np.cos(np.radians(angle))
    other = faces[owner[second]]
    far = other[np.arange(len(other)), np.argmax((other != half[second, :1]) & (other != half[second, 1:]), axis=1)]
    inwards = np.einsum("ij,ij->i", vertices[far] - vertices[half[first, 0]], n1) > 0
    return bool((consistent & turned & inwards).any())
