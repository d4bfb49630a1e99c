"""Relations among sibling parts, as StructureNet defines them.

For the children of one parent (each a surface: its leaves' meshes, or its leaves' boxes):

- **ADJ**: the minimum distance between the two surfaces, divided by the mean of the two
  part radii, is below :data:`ADJ_THRESHOLD` (0.05).
- **Symmetries**, only between siblings with the same label: the transform that takes
  part a onto part b is hypothesised from the parts' surface centroids, applied to a's
  surface samples, and accepted when the symmetric Chamfer distance to b's samples,
  divided by the mean part radius, is below :data:`SYM_THRESHOLD` (0.05):

  - ``TRANS_SYM`` params (3): the offset ``c_b - c_a``;
  - ``REF_SYM`` params (6): a point of the mirror plane (the centroids' midpoint) and the
    plane's unit normal (along ``c_b - c_a``);
  - ``ROT_SYM`` params (7): a pivot on the axis, the unit axis, the angle in radians,
    in ``(0, pi]``, counter-clockwise about the axis (right hand). Candidate axis
    directions: the normal of the same-label siblings' centroid plane, the given axes
    (the parent box's), the world axes. For a direction along which a and b lie at one
    height, the axis is, of those taking c_a onto c_b (they lie on the chord's
    perpendicular bisector), the one nearest the centroid ``g`` of all same-label
    siblings: the centre of a ring of legs, the midpoint for a pair. The pivot is the
    point of the axis level with the midpoint of the two centroids. Among the rotations
    that hold, the smallest angle wins (90 degrees between neighbouring legs of four,
    not the 180 degree flip that also maps a box leg onto the next), ties going to the
    direction first in that order.

A part's radius is half the diagonal of its box. Surfaces are sampled with a fixed seed
(deterministic; copies of one triangulation get corresponding samples). The minimum
surface distance is exact to float precision where it matters: the sample and vertex
pairs closest between the parts are refined with exact point-to-triangle distances, so
parts in contact give 0. Each relation is listed once per unordered pair, with
``part_a < part_b`` and the symmetry params taking ``part_a`` onto ``part_b``.
"""

import functools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from acapkit.geometry.boxes import fit_obb
from acapkit.geometry.proximity import closest_points_on_triangles, points_to_mesh_distance
from acapkit.geometry.sampling import sample_surface, surface_centroid
from acapkit.parts.tree import Edge, node_geometry, walk

#: Adjacency: minimum surface distance / mean part radius below this.
ADJ_THRESHOLD = 0.05

#: Symmetry: symmetric Chamfer distance / mean part radius below this.
SYM_THRESHOLD = 0.05

#: Surface samples per part, and their seed.
SAMPLES = 2048
SEED = 0

# Surface points of each part (the closest to the other part) refined exactly for ADJ.
_REFINE = 256

_WORLD_AXES = np.eye(3)


# -- transforms ---------------------------------------------------------------------------


def apply_symmetry(kind, params, points):
    """Apply a symmetry transform to points.

    Parameters
    ----------
    kind : str               ``TRANS_SYM``, ``REF_SYM`` or ``ROT_SYM``
    params : (3,), (6,) or (7,) float   as in the module docstring
    points : (n, 3) float

    Returns
    -------
    (n, 3) float
    """
    p = np.asarray(points, dtype=np.float64)
    q = np.asarray(params, dtype=np.float64)
    if kind == "TRANS_SYM":
        return p + q
    if kind == "REF_SYM":
        normal = q[3:6] / np.linalg.norm(q[3:6])
        return p - 2.0 * ((p - q[0:3]) @ normal)[:, None] * normal
    if kind == "ROT_SYM":
        axis = q[3:6] / np.linalg.norm(q[3:6])
        return (p - q[0:3]) @ _rotation_matrix(axis, q[6]).T + q[0:3]
    raise ValueError(f"not a symmetry type: {kind!r}")


def invert_symmetry(kind, params):
    """The params of the inverse transform (``b`` onto ``a``)."""
    q = np.asarray(params, dtype=np.float64)
    if kind == "TRANS_SYM":
        return -q
    if kind == "REF_SYM":
        return q.copy()  # a reflection is its own inverse
    if kind == "ROT_SYM":
        return np.concatenate([q[:6], [-q[6]]])
    raise ValueError(f"not a symmetry type: {kind!r}")


def _rotation_matrix(axis, angle):
    """Rodrigues: ``(3, 3)`` rotation by ``angle`` about the unit ``axis``."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def symmetry_candidates(center_a, center_b, group_center, axes, tol):
    """The symmetry transforms that could take part a onto part b.

    Parameters
    ----------
    center_a, center_b : (3,) float   surface centroids of the two parts
    group_center : (3,) float         centroid of all same-label siblings' centroids
    axes : (k, 3) float               candidate rotation axis directions (need not be unit)
    tol : float                       length below which two heights or radii are equal

    Returns
    -------
    list of (str, (p,) float)
      One TRANS_SYM and one REF_SYM (unless the centroids coincide), then a ROT_SYM per
      axis direction along which a and b lie at one height: about the axis of that
      direction, among those taking c_a to c_b, nearest to the group centre.
    """
    ca, cb, g = (np.asarray(x, dtype=np.float64) for x in (center_a, center_b, group_center))
    offset = cb - ca
    gap = np.linalg.norm(offset)
    if gap <= tol:
        return []
    middle = 0.5 * (ca + cb)
    out = [("TRANS_SYM", offset), ("REF_SYM", np.concatenate([middle, offset / gap]))]
    for axis in _unique_directions(axes):
        if abs(offset @ axis) > tol:
            continue
        chord = offset - (offset @ axis) * axis
        if np.linalg.norm(chord) <= tol:
            continue
        # Rotations about axes parallel to `axis` that take c_a to c_b have their axis on
        # the perpendicular bisector of the chord; take the one nearest the group centre.
        bisector = np.cross(axis, chord / np.linalg.norm(chord))
        pivot = middle + ((g - middle) @ bisector) * bisector
        va, vb = ca - pivot, cb - pivot
        va, vb = va - (va @ axis) * axis, vb - (vb @ axis) * axis
        angle = np.arctan2(axis @ np.cross(va, vb), va @ vb)
        if angle < 0:  # the same rotation about the opposite axis, angle in (0, pi]
            axis, angle = -axis, -angle
        out.append(("ROT_SYM", np.concatenate([pivot, axis, [angle]])))
    return out


def _unique_directions(axes):
    """Unit directions with opposite or repeated ones dropped, in order."""
    out = []
    for axis in np.asarray(axes, dtype=np.float64).reshape(-1, 3):
        norm = np.linalg.norm(axis)
        if norm < 1e-12:
            continue
        axis = axis / norm
        if all(abs(axis @ other) < 1.0 - 1e-6 for other in out):
            out.append(axis)
    return out


# -- per-part surface data ----------------------------------------------------------------


@dataclass(eq=False)
class _Part:
    """A part's surface and what relation tests reuse about it."""

    vertices: np.ndarray
    faces: np.ndarray
    radius: float
    samples: int
    seed: int

    @functools.cached_property
    def points(self):
        return sample_surface(self.vertices, self.faces, self.samples, self.seed)

    @functools.cached_property
    def tree(self):
        return cKDTree(self.points)

    @functools.cached_property
    def surface_points(self):
        # vertices too: corners and contact rims are where parts meet
        return np.concatenate([self.points, self.vertices])

    @functools.cached_property
    def surface_tree(self):
        return cKDTree(self.surface_points)

    @functools.cached_property
    def corner_faces(self):
        """The faces at each vertex, CSR: ``(starts (v + 1,) int, faces (3m,) int)``."""
        order = np.argsort(self.faces.ravel(), kind="stable")
        counts = np.bincount(self.faces.ravel(), minlength=len(self.vertices))
        return np.concatenate([[0], np.cumsum(counts)]), order // 3

    @functools.cached_property
    def edge_lengths(self):
        """``(m, 3) float``: the length of each face's edges."""
        tri = self.vertices[self.faces]
        return np.linalg.norm(tri[:, [1, 2, 0]] - tri, axis=2)

    @functools.cached_property
    def corner_reach(self):
        """``(v,) float``: the longest edge of the faces at each vertex (0 if none)."""
        reach = np.zeros(len(self.vertices))
        np.maximum.at(reach, self.faces.ravel(), np.repeat(self.edge_lengths.max(axis=1), 3))
        return reach

    @functools.cached_property
    def face_spheres(self):
        """Bounding sphere of each face: ``(centers (m, 3) float, radii (m,) float)``."""
        tri = self.vertices[self.faces]
        center = tri.mean(axis=1)
        return center, np.linalg.norm(tri - center[:, None], axis=2).max(axis=1)

    @functools.cached_property
    def bounds(self):
        """The axis-aligned box of the surface: ``(lo (3,) float, hi (3,) float)``."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    @functools.cached_property
    def centroid(self):
        return surface_centroid(self.vertices, self.faces)

    @functools.cached_property
    def longest_edge(self):
        return float(self.edge_lengths.max())

    @functools.cached_property
    def reach(self):
        """Distance from the centroid to the farthest vertex (a bounding sphere)."""
        return float(np.linalg.norm(self.vertices - self.centroid, axis=1).max())


def _make_part(mesh, radius, samples, seed):
    vertices = np.asarray(mesh[0], dtype=np.float64)
    faces = np.asarray(mesh[1], dtype=np.int64)
    if radius is None:
        radius = 0.5 * float(np.linalg.norm(fit_obb(vertices).size))
    return _Part(vertices, faces, float(radius), samples, seed)


def _surface_distance(a, b):
    """Minimum distance between two parts' surfaces (exact where it is small)."""
    nearest = []
    for one, other in ((a, b), (b, a)):
        d = other.surface_tree.query(one.surface_points)[0]
        close = np.argsort(d, kind="stable")[:_REFINE]
        nearest.append(points_to_mesh_distance(one.surface_points[close], other.vertices, other.faces).min())
    return float(min(nearest))


def _chamfer(a, b, kind, params, limit=np.inf):
    """Symmetric Chamfer distance of ``kind(params)`` from a to b; exact below ``limit``.

    At or above ``limit`` a lower bound may come back instead (enough to reject).
    """
    # Symmetries are isometries, so b -> a distances are measured by moving b's samples
    # back with the inverse: both directions reuse the parts' cached trees.
    moved = (apply_symmetry(kind, params, a.points), apply_symmetry(kind, invert_symmetry(kind, params), b.points))
    trees = (b.tree, a.tree)
    # A wrong transform leaves most samples far from the other part: a search capped at
    # 4 x limit gives up on them early, and the capped mean bounds the true one from below.
    cap = 4.0 * limit
    capped = [tree.query(points, distance_upper_bound=cap)[0] for tree, points in zip(trees, moved)]
    lower = 0.5 * sum(np.minimum(d, cap).mean() for d in capped)
    if lower >= limit:
        return lower
    for d, tree, points in zip(capped, trees, moved):
        far = np.isinf(d)
        if far.any():
            d[far] = tree.query(points[far])[0]
    return 0.5 * (capped[0].mean() + capped[1].mean())


def min_surface_distance(mesh_a, mesh_b, samples=SAMPLES, seed=SEED):
    """Minimum distance between two triangle surfaces.

    Parameters
    ----------
    mesh_a, mesh_b : ((n, 3) float, (m, 3) int)   vertices and faces
    samples, seed : int                           surface sampling

    Returns
    -------
    float    0 for surfaces in contact
    """
    return _surface_distance(_make_part(mesh_a, 1.0, samples, seed), _make_part(mesh_b, 1.0, samples, seed))


def symmetry_chamfer(mesh_a, mesh_b, kind, params, samples=SAMPLES, seed=SEED):
    """Symmetric Chamfer distance between ``kind(params)`` applied to a, and b.

    The mean of the two mean nearest-neighbour distances between surface samples, in
    length units (divide by the mean part radius for the normalised value).
    """
    return float(_chamfer(_make_part(mesh_a, 1.0, samples, seed), _make_part(mesh_b, 1.0, samples, seed), kind, params))


# -- relations among siblings -------------------------------------------------------------


def sibling_relations(
    meshes,
    labels,
    radii=None,
    axes=(),
    adj_threshold=ADJ_THRESHOLD,
    sym_threshold=SYM_THRESHOLD,
    samples=SAMPLES,
    seed=SEED,
):
    """Detect ADJ and symmetry relations among the children of one parent.

    Parameters
    ----------
    meshes : list of ((n, 3) float, (m, 3) int) or None
      Each child's surface; None for a child without geometry (it gets no relations).
    labels : list of str       symmetries are tested only between equal labels
    radii : list of float or None, optional
      Part radii (half box diagonals); fitted from a mesh where omitted or None.
    axes : (q, 3) float        extra candidate rotation axes (the parent box's)
    adj_threshold, sym_threshold : float
    samples, seed : int

    Returns
    -------
    list of Edge
      Per pair ``a < b`` in order: ADJ, ROT_SYM, TRANS_SYM, REF_SYM where they hold.
    """
    if len(labels) != len(meshes) or (radii is not None and len(radii) != len(meshes)):
        raise ValueError("meshes, labels and radii must have one entry per child")
    parts = [
        None if mesh is None else _make_part(mesh, None if radii is None else radii[i], samples, seed)
        for i, mesh in enumerate(meshes)
    ]
    present = [i for i, part in enumerate(parts) if part is not None]
    members = {}
    for i in present:
        members.setdefault(labels[i], []).append(i)
    frames = {label: _rotation_frame([parts[k].centroid for k in group], axes) for label, group in members.items()}
    edges = []
    for pos, i in enumerate(present):
        for j in present[pos + 1 :]:
            a, b = parts[i], parts[j]
            scale = 0.5 * (a.radius + b.radius)
            if _adjacent(a, b, adj_threshold * scale):
                edges.append(Edge(i, j, "ADJ"))
            if labels[i] == labels[j]:
                best = _best_symmetries(a, b, *frames[labels[i]], sym_threshold * scale)
                edges.extend(Edge(i, j, kind, tuple(params.tolist())) for kind, params in best)
    return edges


def _adjacent(a, b, limit):
    # Bounding spheres that stay apart by the limit cannot hold surfaces within it.
    if np.linalg.norm(a.centroid - b.centroid) - a.reach - b.reach >= limit:
        return False
    # The closest pair of surface points d bounds the surface distance D on both sides:
    # D <= d, and D >= d - (longest edge of a) - (longest edge of b), since every surface
    # point lies within its triangle's longest edge of a vertex. Only pairs between the
    # bounds pay for the exact refinement.
    reach = limit + a.longest_edge + b.longest_edge
    # inf beyond reach; only points within reach of b's bounding box can be nearer
    d = np.full(len(a.surface_points), np.inf)
    lo, hi = b.bounds
    near = ((a.surface_points > lo - reach) & (a.surface_points < hi + reach)).all(axis=1)
    d[near] = b.surface_tree.query(a.surface_points[near], distance_upper_bound=reach)[0]
    if d.min() < limit:
        return True
    if d.min() - a.longest_edge - b.longest_edge >= limit:
        return False
    return _nearer_than(a, b, limit, d) or _nearer_than(b, a, limit)


def _nearer_than(one, other, limit, d=None):
    """Whether some surface point of ``one`` lies within ``limit`` of ``other``'s surface.

    The same answer as comparing :func:`_surface_distance`'s refinement with ``limit``
    (its closest surface points, measured exactly), at a fraction of the cost: exact
    distances are taken only for the (point, triangle) pairs that bounds cannot settle.
    A surface point within ``limit`` of a point ``p`` lies in a triangle within that
    triangle's longest edge of each of its corners ``c``, so ``|p - c| - reach(c) <
    limit`` (``reach``: the longest edge at the corner) and ``|p - g| - r < limit`` for
    the triangle's bounding sphere ``(g, r)``.

    Parameters
    ----------
    d : (n,) float, optional
      Distances from ``one.surface_points`` to ``other.surface_points``, inf past
      ``limit + other.longest_edge`` or more (queried when omitted).
    """
    reach = limit + other.longest_edge
    if d is None:
        d = other.surface_tree.query(one.surface_points, distance_upper_bound=reach)[0]
    close = np.argsort(d, kind="stable")[:_REFINE]
    points = one.surface_points[close[d[close] < reach]]
    if len(points) == 0:
        return False
    pairs = cKDTree(points).sparse_distance_matrix(other.surface_tree, reach, output_type="ndarray")
    corner = pairs["j"] - len(other.points)  # surface_points are samples, then the vertices
    keep = corner >= 0
    keep[keep] = pairs["v"][keep] - other.corner_reach[corner[keep]] < limit
    point, face = _expand(pairs["i"][keep], corner[keep], *other.corner_faces)
    center, radius = other.face_spheres
    keep = np.linalg.norm(points[point] - center[face], axis=1) - radius[face] < limit
    point, face = point[keep], face[keep]
    if len(point) == 0:
        return False
    triangles = other.vertices[other.faces[face]]
    gap = np.linalg.norm(points[point] - closest_points_on_triangles(points[point], triangles), axis=1)
    return bool(gap.min() < limit)


def _expand(rows, keys, starts, values):
    """Pair each ``rows[i]`` with every value of ``keys[i]`` in a CSR table.

    Parameters
    ----------
    rows, keys : (n,) int
    starts : (k + 1,) int     values of key ``j`` are ``values[starts[j]:starts[j + 1]]``
    values : (m,) int

    Returns
    -------
    rows, values : (p,) int   one pair per (i, value of keys[i])
    """
    counts = starts[keys + 1] - starts[keys]
    first = np.repeat(starts[keys] - np.cumsum(counts) + counts, counts)
    return np.repeat(rows, counts), values[first + np.arange(counts.sum())]


def _rotation_frame(centers, axes):
    """Centre and candidate axes of rotations within a group of same-label siblings.

    Returns
    -------
    group_center : (3,) float
    axes : (q, 3) float   in order of preference: for three or more parts not in a
                          line, the normal of their centroids' best-fit plane (the axis
                          of a tilted ring of parts); the given axes; the world axes
    """
    centers = np.asarray(centers)
    group_center = centers.mean(axis=0)
    candidates = [np.asarray(axes, dtype=np.float64).reshape(-1, 3), _WORLD_AXES]
    if len(centers) >= 3:
        _, spread, vt = np.linalg.svd(centers - group_center)
        if spread[1] > 1e-9 * max(spread[0], 1e-300):
            candidates.insert(0, vt[2:3])
    return group_center, np.concatenate(candidates)


def _best_symmetries(a, b, group_center, axes, limit):
    """``[(kind, params)]``: the symmetry types that hold, each with one transform."""
    candidates = symmetry_candidates(a.centroid, b.centroid, group_center, axes, limit)
    others = [
        (kind, params)
        for kind, params in candidates
        if kind != "ROT_SYM" and _chamfer(a, b, kind, params, limit) < limit
    ]
    # the smallest angle (rounded, so near-ties go to the earlier axis) is the generator
    # of a ring of parts, 90 degrees between neighbouring legs, not 180: the rotations
    # are tried in that order and the first that holds wins
    rotations = sorted(
        (params for kind, params in candidates if kind == "ROT_SYM"), key=lambda p: round(float(p[6]), 6)
    )
    best = next((params for params in rotations if _chamfer(a, b, "ROT_SYM", params, limit) < limit), None)
    return ([] if best is None else [("ROT_SYM", best)]) + others


def detect_relations(tree, **options):
    """Detect the relations among the children of every internal node, in place.

    Each child's surface is :func:`acapkit.parts.tree.node_geometry` (its leaves' meshes, or
    boxes in a tree without meshes); its radius is half its box diagonal (a child without
    a box gets one fitted for it); the parent box's axes are candidate rotation axes.
    Replaces every internal node's ``edges``.

    Parameters
    ----------
    tree : PartTree
    **options : passed to :func:`sibling_relations` (thresholds, samples, seed)

    Returns
    -------
    tree : PartTree   the same object
    """
    for node, _ in walk(tree.root):
        if node.is_leaf:
            continue
        meshes = [node_geometry(child) for child in node.children]
        radii = [None if child.box is None else 0.5 * float(np.linalg.norm(child.box[3:6])) for child in node.children]
        axes = () if node.obb is None else node.obb.rotation.T
        labels = [child.label for child in node.children]
        node.edges = sibling_relations(meshes, labels, radii, axes, **options)
    return tree
