"""Sampling triangle surfaces, deterministically.

The same seed and the same triangulation give the same faces and barycentric coordinates,
so a rigidly moved (or mirrored) copy of a mesh gets the moved copy of the samples: a
symmetry test between two copies then sees no sampling noise at all.
"""

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry.topology import face_areas


def sample_surface(vertices, faces, count, seed=0, return_faces=False):
    """Points spread uniformly over a mesh's surface (area-weighted faces, uniform in each).

    A mesh without area (every triangle degenerate) is sampled at its face vertices.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    count : int
    seed : int
    return_faces : bool
      Also return the index of the face each point lies on.

    Returns
    -------
    points : (count, 3) float
    faces : (count,) int, only with ``return_faces``
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError("mesh", f"faces must be a non-empty (m, 3) array, got shape {f.shape}")
    rng = np.random.default_rng(seed)
    area = face_areas(v, f)
    total = area.sum()
    if not total > 0:
        corner = rng.integers(0, f.size, count)
        points = v[f.ravel()[corner]]
        return (points, corner // 3) if return_faces else points
    cdf = np.cumsum(area) / total
    face = np.minimum(np.searchsorted(cdf, rng.random(count), side="right"), len(f) - 1)
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)  # sqrt makes the barycentric samples uniform over the triangle
    weights = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = np.einsum("ij,ijk->ik", weights, v[f[face]])
    return (points, face) if return_faces else points


def surface_centroid(vertices, faces):
    """``(3,) float``: the area-weighted centroid of a surface (moves rigidly with it).

    Falls back to the vertex mean for a mesh without area.
    """
    v = np.asarray(vertices, dtype=np.float64)
    tri = v[np.asarray(faces)]
    area = face_areas(v, faces)
    if not area.sum() > 0:
        return v.mean(axis=0)
    return (area[:, None] * tri.mean(axis=1)).sum(axis=0) / area.sum()
