"""Distances between points and triangle surfaces.

- :class:`MeshDistance`: exact point-to-mesh squared distances, closest points and the
  closest faces through libigl's AABB tree (``igl.AABB``), built once per mesh and
  reused for every query; :func:`points_to_mesh_distance` and
  :func:`closest_points_on_mesh` are one-shot wrappers.
- :func:`closest_points_on_triangles`: point ``i`` against triangle ``i`` (Ericson's
  region tests, vectorised).
- :func:`points_to_mesh_distance_reference`: the pure-numpy search that came before
  libigl (a KD-tree over triangle centroids keeps only triangles that can be the
  closest), kept as the tests' oracle. libigl gives the same distances to 1e-16 and is
  5-68x faster (benchmarks/bench_proximity.py), most on long thin CAD triangles.
"""

import numpy as np
from scipy.spatial import cKDTree

# Triangles larger than this many times the median are tested against every point
# instead of through the centroid tree, whose search radius must cover the largest
# triangle: a few big panels among many small faces would otherwise widen every search.
_BIG_TRIANGLE = 4.0

# Point-triangle pairs evaluated at once (bounds temporary memory to ~100 MB).
_CHUNK_PAIRS = 1 << 20


def closest_points_on_triangles(points, triangles):
    """The closest point of each triangle to the matching point.

    Parameters
    ----------
    points : (n, 3) float
    triangles : (n, 3, 3) float    triangle ``i`` is ``triangles[i]`` (its 3 corners)

    Returns
    -------
    closest : (n, 3) float
      Degenerate triangles (zero area) give their closest corner or edge point.
    """
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.float64)
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    bp, cp = p - b, p - c

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        result = a + ab * (vb / denom)[:, None] + ac * (vc / denom)[:, None]
        # Voronoi regions, written from the last tested to the first so that the first
        # region that holds wins, as in the sequential algorithm.
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
        result = np.where(on_bc[:, None], b + (c - b) * w_bc[:, None], result)
        on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        result = np.where(on_ac[:, None], a + ac * (d2 / (d2 - d6))[:, None], result)
        result = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, result)
        on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        result = np.where(on_ab[:, None], a + ab * (d1 / (d1 - d3))[:, None], result)
        result = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, result)
        result = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, result)
    bad = ~np.isfinite(result).all(axis=1)
    if bad.any():  # 0/0 on degenerate triangles: the best of the three edges is exact
        result[bad] = _closest_on_edges(p[bad], t[bad])
    return result


def _closest_on_edges(p, t):
    best, best_d = None, None
    for i, j in ((0, 1), (1, 2), (2, 0)):
        a, b = t[:, i], t[:, j]
        ab = b - a
        length2 = np.einsum("ij,ij->i", ab, ab)
        s = np.where(length2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(length2 > 0, length2, 1.0), 0.0)
        q = a + ab * np.clip(s, 0.0, 1.0)[:, None]
        d = np.linalg.norm(p - q, axis=1)
        if best is None:
            best, best_d = q, d
        else:
            closer = d < best_d
            best[closer], best_d[closer] = q[closer], d[closer]
    return best


class MeshDistance:
    """Exact distances from points to one triangle mesh, its AABB tree built once.

    Parameters
    ----------
    vertices : (v, 3) float
    faces : (m, 3) int
      Any triangles (degenerate ones count as their segment or point); vertices no face
      uses are not part of the surface.
    """

    def __init__(self, vertices, faces):
        import igl  # a hard dependency (setup.cfg); imported here so acapkit loads fast

        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64).reshape(-1, 3)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64).reshape(-1, 3)
        if len(self.faces) == 0:
            raise ValueError("a mesh with no faces has no surface to measure distances to")
        self._tree = igl.AABB()
        self._tree.init(self.vertices, self.faces)

    def query(self, points):
        """Squared distances ``(n,)``, closest faces ``(n,) int`` and closest points ``(n, 3)``."""
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if len(p) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
        return self._tree.squared_distance(self.vertices, self.faces, p)

    def distance(self, points):
        """Distances ``(n,)`` from points ``(n, 3)`` to the surface."""
        return np.sqrt(self.query(points)[0])


def points_to_mesh_distance(points, vertices, faces):
    """Exact distance from each point to the nearest point of a triangle mesh.

    One-shot :class:`MeshDistance` (build a :class:`MeshDistance` to query one mesh
    several times).

    Parameters
    ----------
    points : (n, 3) float
    vertices : (v, 3) float
    faces : (m, 3) int

    Returns
    -------
    distance : (n,) float
    """
    return MeshDistance(vertices, faces).distance(points)


def closest_points_on_mesh(points, vertices, faces):
    """Closest surface points ``(n, 3)`` and their faces ``(n,) int`` for points ``(n, 3)``."""
    _, face, closest = MeshDistance(vertices, faces).query(points)
    return closest, face


def points_to_mesh_distance_reference(points, vertices, faces):
    """Exact distance from each point to a triangle mesh, in numpy: the tests' oracle.

    The implementation before libigl: a mesh vertex bounds each answer from above, the
    triangles around the nearest centroids sharpen the bound, and every triangle whose
    bounding sphere reaches into that ball is tested exactly (:func:`closest_points_on_triangles`).

    Parameters and returns as :func:`points_to_mesh_distance`.
    """
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces, dtype=np.int64)]
    centroid = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centroid[:, None], axis=2).max(axis=1)
    # A mesh vertex is a point of the surface: its distance bounds the answer from above.
    best = cKDTree(v).query(p)[0]
    big = radius > _BIG_TRIANGLE * np.median(radius)
    small = np.flatnonzero(~big)
    if len(small):
        tree = cKDTree(centroid[small])
        # Sharpen the bound with the triangles around the nearest centroids, so that
        # the exact search below looks in a ball barely larger than the answer.
        k = min(8, len(small))
        _, near = tree.query(p, k=k)
        near = near.reshape(len(p), k)
        pairs_p = np.repeat(np.arange(len(p)), k)
        best = np.minimum(best, _pair_distances(p, tri, pairs_p, small[near.ravel()]).reshape(len(p), k).min(axis=1))
        reach = best + radius[small].max()
        candidates = tree.query_ball_point(p, reach)
        counts = np.array([len(c) for c in candidates])
        if counts.sum():
            pairs_p = np.repeat(np.arange(len(p)), counts)
            pairs_t = small[np.concatenate([np.asarray(c, dtype=np.int64) for c in candidates])]
            # keep triangles whose bounding sphere reaches into the ball of the bound
            keep = np.linalg.norm(p[pairs_p] - centroid[pairs_t], axis=1) - radius[pairs_t] <= best[pairs_p]
            pairs_p, pairs_t = pairs_p[keep], pairs_t[keep]
            np.minimum.at(best, pairs_p, _pair_distances(p, tri, pairs_p, pairs_t))
    big_idx = np.flatnonzero(big)
    if len(big_idx):
        pairs_p = np.repeat(np.arange(len(p)), len(big_idx))
        pairs_t = np.tile(big_idx, len(p))
        np.minimum.at(best, pairs_p, _pair_distances(p, tri, pairs_p, pairs_t))
    return best


def _pair_distances(p, tri, pairs_p, pairs_t):
    """Distances of the (point, triangle) pairs, in chunks of bounded memory."""
    out = np.empty(len(pairs_p))
    for start in range(0, len(pairs_p), _CHUNK_PAIRS):
        sl = slice(start, start + _CHUNK_PAIRS)
        q = p[pairs_p[sl]]
        out[sl] = np.linalg.norm(q - closest_points_on_triangles(q, tri[pairs_t[sl]]), axis=1)
    return out
