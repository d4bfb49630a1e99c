"""libigl's exact distances (acapkit.geometry.proximity.MeshDistance) against the numpy oracle."""

import numpy as np
import pytest

from acapkit.datasets import procedural
from acapkit.geometry.proximity import (
    MeshDistance,
    closest_points_on_mesh,
    points_to_mesh_distance,
    points_to_mesh_distance_reference,
)


@pytest.mark.parametrize(
    "build",
    [procedural.capsule, procedural.cad_slab, procedural.cad_leg, procedural.cad_l_corner],
    ids=["capsule", "CAD slab", "CAD leg", "CAD L-corner"],
)
def test_igl_distances_equal_the_numpy_oracle(build, rng):
    v, f = build()
    lo, hi = v.min(axis=0), v.max(axis=0)
    span = hi - lo
    points = rng.uniform(lo - 0.3 * span, hi + 0.3 * span, size=(3000, 3))
    points[:500] = v[rng.integers(len(v), size=500)] + rng.normal(scale=1e-4, size=(500, 3))  # near the surface
    oracle = points_to_mesh_distance_reference(points, v, f)
    assert np.abs(points_to_mesh_distance(points, v, f) - oracle).max() < 1e-12 * np.linalg.norm(span)


def test_one_tree_answers_many_queries_with_closest_points_on_their_faces(rng):
    v, f = procedural.cad_leg(bend=0.05)
    tree = MeshDistance(v, f)
    for _ in range(3):
        p = rng.normal(scale=0.3, size=(200, 3))
        d2, face, closest = tree.query(p)
        assert np.allclose(np.sqrt(d2), np.linalg.norm(p - closest, axis=1), atol=1e-12)
        # each closest point lies on its face: barycentric coordinates >= 0 summing to 1
        tri = v[f[face]]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        areas = [np.einsum("ij,ij->i", np.cross(tri[:, (k + 1) % 3] - closest, tri[:, (k + 2) % 3] - closest), n) for k in range(3)]
        bary = np.stack(areas, axis=1) / np.einsum("ij,ij->i", n, n)[:, None]
        assert (bary > -1e-9).all() and np.allclose(bary.sum(axis=1), 1.0)
    c, face = closest_points_on_mesh(p, v, f)
    assert np.allclose(c, closest) and np.array_equal(face, tree.query(p)[1])


def test_degenerate_faces_count_as_segments_and_empty_queries_work():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]])
    f = np.array([[0, 1, 2], [0, 3, 3]])  # a collinear triangle and a segment
    p = np.array([[1.0, 0.5, 0.0], [3.0, 0.0, 0.0]])
    assert np.allclose(points_to_mesh_distance(p, v, f), points_to_mesh_distance_reference(p, v, f))
    assert MeshDistance(v, f).distance(np.zeros((0, 3))).shape == (0,)
    with pytest.raises(ValueError, match="no faces"):
        MeshDistance(v, np.zeros((0, 3), dtype=int))
