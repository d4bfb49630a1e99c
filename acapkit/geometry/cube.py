"""The subdivided cube in the template's vertex and face order, as plain arrays.

The cube [-0.25, 0.25]^3 with 30 segments per edge: 5402 vertices, 10800 triangles,
outward normals, and the same vertex order and faces as the authors' ``ref_cube.obj``.

The authors' file orders the six faces as -z, +x, -y, +y, -x, +z. Each face is a grid
``P(a, b)`` walked row by row (``a`` outer, ``b`` inner); a vertex gets its index the
first time a face visits it, and quad ``(a, b)`` is split into the triangles
``(P(a,b+1), P(a+1,b), P(a,b))`` and ``(P(a,b+1), P(a+1,b+1), P(a+1,b))``.

It sits below both :mod:`acapkit.geometry.acap` (whose default reference it is) and
:mod:`acapkit.geometry.template` (which caches its topology), so neither imports the other's module
in both directions.
"""

import numpy as np

SEGMENTS = 30
HALF_EXTENT = 0.25
N_VERTICES = 5402
N_FACES = 10800


def _face_grids(n):
    """The six face parameterisations ``(a, b) -> integer grid point (i, j, k)``."""
    return [
        lambda a, b: (a, b, 0 * a),  # -z
        lambda a, b: (n + 0 * a, b, a),  # +x
        lambda a, b: (a, 0 * a, n - b),  # -y
        lambda a, b: (a, n + 0 * a, b),  # +y
        lambda a, b: (0 * a, b, n - a),  # -x
        lambda a, b: (n - a, b, n + 0 * a),  # +z
    ]


def box_mesh(segments=SEGMENTS, half_extent=HALF_EXTENT):
    """The subdivided cube in the template's vertex and face order.

    Parameters
    ----------
    segments : int
      Edge subdivisions per cube edge (30 for the DSG-Net template).
    half_extent : float
      The cube is ``[-half_extent, half_extent]^3``.

    Returns
    -------
    vertices : (6 n^2 + 2, 3) float
    faces : (12 n^2, 3) int
      Counter-clockwise seen from outside.
    """
    n = int(segments)
    if n < 1:
        raise ValueError("segments must be >= 1")
    a, b = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    a, b = a.ravel(), b.ravel()
    index = -np.ones((n + 1,) * 3, dtype=np.int64)
    points = []
    face_ids = []
    for grid in _face_grids(n):
        ijk = grid(a, b)
        ids = np.empty(len(a), dtype=np.int64)
        for t, (i, j, k) in enumerate(zip(*ijk)):  # 5766 steps, once per process
            if index[i, j, k] < 0:
                index[i, j, k] = len(points)
                points.append((i, j, k))
            ids[t] = index[i, j, k]
        face_ids.append(ids.reshape(n + 1, n + 1))
    faces = []
    for p in face_ids:
        quads = np.stack(
            [p[:-1, 1:], p[1:, :-1], p[:-1, :-1], p[:-1, 1:], p[1:, 1:], p[1:, :-1]], axis=-1
        )
        faces.append(quads.reshape(-1, 3))
    vertices = np.asarray(points, dtype=np.float64) * (2.0 * half_extent / n) - half_extent
    return vertices, np.concatenate(faces)
