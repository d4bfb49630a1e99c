"""Connectivity and differential quantities of triangle meshes, over plain arrays.

All functions take ``vertices : (n, 3) float`` and ``faces : (m, 3) int`` and return
numpy arrays or scipy sparse matrices; nothing is cached here (see
:class:`acapkit.geometry.template.Template` for that).
"""

import numpy as np
import scipy.sparse as sp

from acapkit.errors import InputError


def unique_edges(faces):
    """Undirected edges of a triangle mesh, each once, sorted.

    Parameters
    ----------
    faces : (m, 3) int

    Returns
    -------
    edges : (e, 2) int
      ``edges[:, 0] < edges[:, 1]``, rows sorted lexicographically.
    """
    faces = np.asarray(faces, dtype=np.int64)
    e = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    e = np.sort(e, axis=1)
    return np.unique(e, axis=0)


def cross(a, b):
    """Row-wise cross products of ``(n, 3)`` arrays (several times faster than np.cross)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def face_areas(vertices, faces):
    """Triangle areas, ``(m,) float``."""
    v = np.asarray(vertices, dtype=np.float64)[faces]
    return 0.5 * np.linalg.norm(cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)


def cotangent_weights(vertices, faces):
    """Cotangent weights ``c_ij = (cot a + cot b) / 2`` of every undirected edge.

    ``a`` and ``b`` are the angles opposite the edge in its (one or two) triangles;
    a boundary edge has one term. Degenerate triangles give NaN or inf terms, left
    as they are: callers decide (see :func:`acapkit.geometry.acap.sexp_weights`).

    Returns
    -------
    edges : (e, 2) int
      As :func:`unique_edges`.
    weights : (e,) float
    """
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    # Corner k of a face is opposite the edge (k+1, k+2).
    cots = []
    pairs = []
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            i, j, o = faces[:, (k + 1) % 3], faces[:, (k + 2) % 3], faces[:, k]
            a, b = v[i] - v[o], v[j] - v[o]
            cots.append(np.einsum("ij,ij->i", a, b) / np.linalg.norm(cross(a, b), axis=1))
            pairs.append(np.stack([i, j], axis=1))
    pairs = np.sort(np.concatenate(pairs), axis=1)
    cots = np.concatenate(cots)
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    weights = np.zeros(len(edges))
    np.add.at(weights, inverse.ravel(), 0.5 * cots)
    return edges, weights


def vertex_normals(vertices, faces, weighting="area"):
    """Unit vertex normals from the incident faces' normals.

    Parameters
    ----------
    weighting : {"area", "uniform"}
      Sum the faces' area-scaled normals, or their unit normals (OpenMesh's default,
      which the ACAP reference code uses).

    Returns
    -------
    normals : (n, 3) float
      Zero rows for vertices with no (non-degenerate) incident face.
    """
    v = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    fn = cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])
    if weighting == "uniform":
        length = np.linalg.norm(fn, axis=1, keepdims=True)
        fn = np.divide(fn, length, out=np.zeros_like(fn), where=length > 0)
    elif weighting != "area":
        raise ValueError(f"unknown weighting {weighting!r}")
    normals = vertex_face_incidence(faces, len(v)) @ fn
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return np.divide(normals, length, out=np.zeros_like(normals), where=length > 0)


def vertex_face_incidence(faces, n_vertices):
    """Sparse ``(n, m)`` CSR with a 1 where vertex i is a corner of face f."""
    faces = np.asarray(faces, dtype=np.int64)
    m = len(faces)
    return sp.csr_matrix(
        (np.ones(3 * m), (faces.ravel(), np.repeat(np.arange(m), 3))), shape=(n_vertices, m)
    )


def adjacency(edges, n_vertices, weights=None):
    """Symmetric sparse adjacency matrix, ``(n, n)`` CSR, of an undirected edge list."""
    edges = np.asarray(edges, dtype=np.int64)
    w = np.ones(len(edges)) if weights is None else np.asarray(weights, dtype=np.float64)
    rows = np.concatenate([edges[:, 0], edges[:, 1]])
    cols = np.concatenate([edges[:, 1], edges[:, 0]])
    return sp.csr_matrix((np.concatenate([w, w]), (rows, cols)), shape=(n_vertices, n_vertices))


def laplacian(edges, weights, n_vertices):
    """Weighted graph Laplacian ``L = D - W``, ``(n, n)`` CSR.

    ``(L p)_i = sum_j w_ij (p_i - p_j)``.
    """
    w = adjacency(edges, n_vertices, weights)
    return (sp.diags(np.asarray(w.sum(axis=1)).ravel()) - w).tocsr()


def check_mesh(vertices, faces, source="mesh"):
    """Validate a triangle mesh's arrays and return them as float64 / int64.

    Raises
    ------
    InputError
      Wrong shapes, no faces, out-of-range indices or non-finite coordinates.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise InputError(source, f"vertices must be (n, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise InputError(source, f"faces must be a non-empty (m, 3) array, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise InputError(source, "face indices must be integers")
    f = f.astype(np.int64)
    if f.min() < 0 or f.max() >= len(v):
        raise InputError(source, f"face index out of range [0, {len(v)})")
    bad = ~np.isfinite(v).all(axis=1)
    if bad.any():
        raise InputError(source, f"{int(bad.sum())} vertices have NaN or infinite coordinates")
    return v, f
