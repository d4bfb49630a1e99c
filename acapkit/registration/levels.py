"""The template at each resolution of the coarse-to-fine fit, and the maps between them (cached)."""

import functools

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from acapkit.geometry import acap, topology
from acapkit.geometry.proximity import closest_points_on_triangles
from acapkit.geometry.template import get_template
from acapkit.registration.folds import _FoldPieces
from acapkit.registration.mesh import _barycentric, _face_normals


class _Level:
    """What every registration reuses about one template resolution."""

    def __init__(self, segments):
        from acapkit.geometry.template import box_mesh

        if segments == 30:
            t = get_template()
            vertices, faces, ref = t.vertices, t.faces, t.acap
        else:
            vertices, faces = box_mesh(segments)
            ref = acap.ACAPReference(vertices, faces)
        n = len(vertices)
        self.vertices, self.faces, self.acap = vertices, faces, ref
        # uniform edge weights: the template's cotangent weights vanish on quad diagonals,
        # which would leave shear unregularised
        self.laplacian = topology.laplacian(ref.edges, np.ones(len(ref.edges)), n).tocsr()
        e = vertices[ref.src] - vertices[ref.dst]
        self.arap_operator = acap.one_ring_operator(ref.src, ref.dst, e, n)
        self.neighbors = topology.adjacency(ref.edges, n)
        self.face_normals = _face_normals(vertices, faces)
        self.degree = np.asarray(self.neighbors.sum(axis=1)).ravel()
        # faces around each vertex, padded with -1 (closest-point queries)
        vf = topology.vertex_face_incidence(faces, n).tocsr()
        width = int(np.diff(vf.indptr).max())
        self.vertex_faces = -np.ones((n, width), dtype=np.int64)
        for k in range(width):
            has = np.diff(vf.indptr) > k
            self.vertex_faces[has, k] = vf.indices[vf.indptr[:-1][has] + k]
        # the fold test's pieces (:func:`_folded_faces`, called every untangle and
        # fold-free step): face corners and edge ends as contiguous index arrays, and the
        # sum of a face's corner gradients as one sparse product
        self.corners = [np.ascontiguousarray(faces[:, k]) for k in range(3)]
        self.edge_ends = [np.ascontiguousarray(ref.edges[:, k]) for k in range(2)]
        m = len(faces)
        self.corner_sum = sp.csr_matrix((np.ones(3 * m), (np.repeat(np.arange(m), 3), faces.ravel())), shape=(m, n))
        self.length_scale = acap.NORMAL_ROW_SCALE / ref.degree
        self.moment_inv_entries = np.ascontiguousarray(ref.moment_inv.reshape(n, 9).T)  # (9, n)
        self.fold_pieces = _FoldPieces(self)

    def arap_rhs(self, rotations_times_box):
        """``b_i = sum_j (R_i + R_j) B e_ij`` for ``(n, 3, 3)`` matrices ``R_i B``, ``(n, 3)``."""
        return (self.arap_operator @ rotations_times_box.reshape(-1)).reshape(-1, 3)

    def upsample_from(self, coarse):
        """Sparse ``(n, n_coarse)`` map: barycentric interpolation of a coarser level's
        vertices at this level's vertices (both tile the same cube)."""
        tri = coarse.vertices[coarse.faces]
        _, cand = cKDTree(tri.mean(axis=1)).query(self.vertices, k=8)
        best = np.zeros(len(self.vertices), dtype=np.int64)
        best_d = np.full(len(self.vertices), np.inf)
        for k in range(cand.shape[1]):
            c = closest_points_on_triangles(self.vertices, tri[cand[:, k]])
            d = np.linalg.norm(c - self.vertices, axis=1)
            better = d < best_d - 1e-12
            best[better], best_d[better] = cand[better, k], d[better]
        bary = _barycentric(self.vertices, tri[best])
        rows = np.repeat(np.arange(len(self.vertices)), 3)
        shape = (len(self.vertices), len(coarse.vertices))
        return sp.csr_matrix((bary.ravel(), (rows, coarse.faces[best].ravel())), shape=shape)


@functools.lru_cache(maxsize=4)
def _level(segments):
    return _Level(segments)


@functools.lru_cache(maxsize=4)
def _upsampling(fine, coarse):
    return _level(fine).upsample_from(_level(coarse))
