"""The part's mesh as registration reads it: cleaning, face normals turned outward, barycentric coordinates."""

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry import topology


def clean_mesh(vertices, faces, source="part"):
    """Weld duplicated vertices and drop degenerate, non-finite or repeated faces, keeping the shape.

    A face on the same three vertices as an earlier one, wound either way, is dropped:
    PartNet-Mobility's meshes are two-sided, every triangle given twice, once each way,
    which closes every edge of an open sheet and puts four faces on every edge of a
    closed one (so no edge would read as sharp, :func:`~acapkit.registration.start._sharp_edge_points`).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    vertices : (k, 3) float   only the vertices some kept face uses
    faces : (l, 3) int
    notes : dict              counts of what was welded and dropped

    Raises
    ------
    InputError
      Nothing with area is left (empty mesh, all NaN, all degenerate).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if len(v) == 0 or len(f) == 0:
        raise InputError(source, "empty mesh (no vertices or no faces)")
    f = f.astype(np.int64)
    in_range = ((f >= 0) & (f < len(v))).all(axis=1)
    finite = np.isfinite(v).all(axis=1)
    keep = in_range.copy()
    keep[in_range] = finite[f[in_range]].all(axis=1)
    notes = {"input_vertices": len(v), "input_faces": len(f), "dropped_non_finite_or_bad_faces": int((~keep).sum())}
    f = f[keep]
    if len(f) == 0:
        raise InputError(source, "no face with finite vertices")
    # weld: vertices equal up to 1e-9 of the extent become one
    used = np.unique(f)
    extent = float(np.ptp(v[used], axis=0).max())
    if extent <= 0:
        raise InputError(source, "zero-size mesh (all vertices coincide)")
    key = np.round(v[used] / (extent * 1e-9)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    remap = np.empty(len(v), dtype=np.int64)
    remap[used] = inverse.ravel()
    f = remap[f]
    v = v[used][first]
    notes["welded_vertices"] = int(len(used) - len(v))
    # drop faces that collapse (repeated index or no area)
    area = topology.face_areas(v, f)
    good = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]) & (area > (extent * 1e-12) ** 2)
    notes["dropped_degenerate_faces"] = int((~good).sum())
    f = f[good]
    if len(f) == 0:
        raise InputError(source, "every face is degenerate (no surface area)")
    _, first_face = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    notes["dropped_repeated_faces"] = int(len(f) - len(first_face))
    f = f[np.sort(first_face)]
    used = np.unique(f)
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f], notes


def outward_normals(vertices, faces, frame):
    """Unit face normals turned to point out of the part, ``(m, 3)``.

    Part meshes are often wound inconsistently. Each connected piece whose winding is
    consistent keeps its relative orientation and is flipped as a whole: by its signed
    volume if it is closed, else by an area-weighted vote against the outward normal of
    the nearest face of the part's box; faces of inconsistently wound pieces vote one
    by one.

    Parameters
    ----------
    vertices : (n, 3) float       the part, centred on its box
    faces : (m, 3) int
    frame : ((3, 3) float, (3,) float)   the box's rotation and size in these units
    """
    import trimesh

    rotation, size = frame
    normals = _face_normals(vertices, faces)
    tri = vertices[faces]
    area = topology.face_areas(vertices, faces)
    # the box face outward normal nearest each face centroid (in box units)
    local = (tri.mean(axis=1) @ rotation) / np.maximum(size / 2.0, 1e-12)
    axis = np.argmax(np.abs(local), axis=1)
    box_normal = rotation[:, axis].T * np.sign(local[np.arange(len(local)), axis])[:, None]
    vote = np.einsum("ij,ij->i", normals, box_normal) * area
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    pieces = trimesh.graph.connected_components(mesh.face_adjacency, nodes=np.arange(len(faces)), min_len=1)
    sign = np.sign(vote)
    for piece in pieces:
        sub = trimesh.Trimesh(vertices, faces[piece], process=False)
        if not sub.is_winding_consistent:
            continue  # face-by-face votes
        if sub.is_watertight:
            signed = np.einsum("ij,ij->", tri[piece, 0], topology.cross(tri[piece, 1], tri[piece, 2]))
            sign[piece] = 1.0 if signed >= 0 else -1.0
        else:
            sign[piece] = 1.0 if vote[piece].sum() >= 0 else -1.0
    return normals * np.where(sign == 0, 1.0, sign)[:, None]


def _face_normals(vertices, faces):
    tri = vertices[faces]
    n = topology.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def _barycentric(p, tri):
    """Barycentric coordinates ``(k, 3)`` of points ``(k, 3)`` in triangles ``(k, 3, 3)``."""
    v0, v1 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    v2 = p - tri[:, 0]
    d00, d01, d11 = (np.einsum("ij,ij->i", a, b) for a, b in ((v0, v0), (v0, v1), (v1, v1)))
    d20, d21 = np.einsum("ij,ij->i", v2, v0), np.einsum("ij,ij->i", v2, v1)
    denom = np.maximum(d00 * d11 - d01 * d01, 1e-300)
    b1 = (d11 * d20 - d01 * d21) / denom
    b2 = (d00 * d21 - d01 * d20) / denom
    return np.clip(np.stack([1.0 - b1 - b2, b1, b2], axis=1), 0.0, 1.0)
