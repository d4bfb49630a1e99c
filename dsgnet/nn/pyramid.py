"""The template's sparse operators (neighbour means, pooling onto the half-resolution cube)
and the squared error of unpooled features scored at the coarse vertices."""

from typing import NamedTuple

import numpy as np
import torch
from scipy import sparse

from acapkit.geometry import topology
from acapkit.geometry.template import SEGMENTS, box_mesh, get_template
from dsgnet.nn.acap_decode import SparseOperator


def mesh_mean_operator(vertices, faces):
    """``(V, V)`` scipy CSR: row ``i`` averages the one-ring neighbours of vertex ``i``."""
    nb = topology.adjacency(topology.unique_edges(faces), len(vertices))
    degree = np.asarray(nb.sum(axis=1)).ravel()
    return (sparse.diags(1.0 / degree) @ nb).tocsr()


def grid_pooling(coarse_segments=SEGMENTS // 2):
    """Pooling between the template and the cube of half its segments (1352 vertices).

    The template's grid holds every vertex of the coarse cube. Unpooling interpolates
    each template vertex bilinearly from the coarse vertices of its grid cell (1, 2 or 4,
    all on the same cube face); pooling averages, with the same weights, the template
    vertices around each coarse one.

    Returns
    -------
    down : (Vc, V) scipy CSR, rows sum to 1
    up : (V, Vc) scipy CSR, rows sum to 1
    """
    fine = get_template().vertices
    coarse, _ = box_mesh(coarse_segments)
    lo, span = fine.min(axis=0), np.ptp(fine, axis=0)
    n = 2 * coarse_segments
    fine_ijk = np.rint((fine - lo) / span * n).astype(np.int64)
    coarse_ijk = np.rint((coarse - lo) / span * coarse_segments).astype(np.int64)
    lookup = {tuple(c): k for k, c in enumerate(coarse_ijk)}
    rows, cols, vals = [], [], []
    for v, ijk in enumerate(fine_ijk):
        options = [[(c // 2, 1.0)] if c % 2 == 0 else [(c // 2, 0.5), (c // 2 + 1, 0.5)] for c in ijk]
        for i, wi in options[0]:
            for j, wj in options[1]:
                for k, wk in options[2]:
                    rows.append(v)
                    cols.append(lookup[(i, j, k)])
                    vals.append(wi * wj * wk)
    up = sparse.csr_matrix((vals, (rows, cols)), shape=(len(fine), len(coarse)))
    down = sparse.csr_matrix(up.T)
    down = sparse.diags(1.0 / np.asarray(down.sum(axis=1)).ravel()) @ down
    return down.tocsr(), up


class VertexOperator(SparseOperator):
    """A fixed sparse ``(Vo, Vi)`` map over the vertices of every part.

    Applied to *vertex-major* features, ``(Vi, P, C) -> (Vo, P, C)``: that layout is one
    contiguous ``(Vi, P * C)`` matrix, so no transpose is copied around the product.
    """

    def __call__(self, x):
        V, P, C = x.shape
        return super().__call__(x.reshape(V, P * C)).reshape(-1, P, C)


class PartTargets(NamedTuple):
    """A batch's normalised part features ``f`` ``(V, P, 9)`` as the part VAE reads them
    (:meth:`MeshPyramid.targets`); no full-resolution copy is kept. Data: no gradient."""

    pooled: torch.Tensor  # (2 Vc, P, 9) pyramid.pool f, Enc_PG's first input
    projected: torch.Tensor  # (2 Vc, P, 9) unpool^T f
    energy: torch.Tensor  # (P,) float64 |f|^2 of each part

    def select(self, parts):
        """The targets of parts ``(k,)`` long, in that order."""
        return PartTargets(self.pooled.index_select(1, parts), self.projected.index_select(1, parts),
                           self.energy.index_select(0, parts))  # fmt: skip


class MeshPyramid:
    """The operators the part VAE shares (:class:`VertexOperator`, not parameters).

    ``fine``, ``coarse``: neighbour means ``M`` on the template and on the half-resolution
    cube; ``pool = [D ; D M]`` ``(2 Vc, V)`` and ``unpool = [U, M U]`` ``(V, 2 Vc)``, the
    pooling of :func:`grid_pooling` fused with the template's neighbour mean;
    ``roundtrip = pool unpool`` ``(2 Vc, 2 Vc)``, coarse to coarse; ``gram = unpool^T unpool``
    ``(2 Vc, 2 Vc)``, with which :func:`unpooled_squared_error` scores ``unpool a`` at the
    coarse vertices.
    """

    def __init__(self):
        t = get_template()
        cv, cf = box_mesh(SEGMENTS // 2)
        mean = mesh_mean_operator(t.vertices, t.faces)
        down, up = grid_pooling()
        self.fine = VertexOperator(mean)
        self.coarse = VertexOperator(mesh_mean_operator(cv, cf))
        self.pool = VertexOperator(sparse.vstack([down, down @ mean]))
        self.unpool = VertexOperator(sparse.hstack([up, mean @ up]))
        self.roundtrip = VertexOperator(self.pool.matrix @ self.unpool.matrix)  # 67k entries, the two 86k
        self.gram = VertexOperator((self.unpool.matrix.T @ self.unpool.matrix).tocsr())  # 67k entries
        self._targets = VertexOperator(sparse.vstack([self.pool.matrix, self.unpool.matrix.T]))
        self.n_coarse = len(cv)
        self.n_fine = len(t.vertices)

    def targets(self, features):
        """:class:`PartTargets` of normalised features ``(V, P, 9)``: one sparse product."""
        with torch.no_grad():
            V, P, C = features.shape
            both = self._targets(features)
            energy = features.reshape(V, P * C).pow(2).sum(0, dtype=torch.float64).reshape(P, C).sum(1)
        n = 2 * self.n_coarse
        return PartTargets(both[:n], both[n:], energy)


class _UnpooledSquaredError(torch.autograd.Function):
    @staticmethod
    def forward(ctx, a, projected, energy, pyramid, parts):
        n, P, C = a.shape
        residual = pyramid.gram(a) - projected  # unpool^T (unpool a - f)
        # the two sums nearly cancel at a close fit: added up in float64
        cross = (a * (residual - projected)).reshape(n, P * C).sum(0, dtype=torch.float64).reshape(P, C).sum(1)
        ctx.scale = 1.0 / (pyramid.n_fine * C)
        ctx.save_for_backward(residual, parts)
        error = ((cross + energy) * ctx.scale).clamp_(min=0.0).to(a.dtype)
        return error, a.index_select(1, parts)

    @staticmethod
    def backward(ctx, grad, grad_parts):
        residual, parts = ctx.saved_tensors
        g = residual * (grad * (2.0 * ctx.scale))[None, :, None]
        if grad_parts is not None and len(parts):
            g.index_add_(1, parts, grad_parts)
        return g, None, None, None, None


def unpooled_squared_error(a, targets, pyramid, parts=None):
    """Mean squared difference per part of ``X = pyramid.unpool a`` and the features of
    ``targets``, without ``X``: ``(2 Vc, P, 9) -> (P,)``, and ``a.index_select(1, parts)``.

    ``|U a - f|^2 = a^T (U^T U) a - 2 a^T (U^T f) + |f|^2``: one product with the Gram
    matrix at the coarse vertices (:attr:`MeshPyramid.gram`) instead of the unpooling, the
    squared difference and, backwards, the transposed unpooling, all at full resolution;
    the gradient, ``2 U^T (U a - f)``, is that product less ``U^T f``. The value is the
    difference of two sums of the size of ``|f|^2``, added up in float64: exact to about
    ``1e-8`` of a part's mean ``f^2`` in float32 (rounding below zero reads 0); the
    gradient has no such cancellation.

    ``parts`` ``(k,)``: the parts whose ``a`` is also returned (the vertex loss decodes
    them), from the same autograd node: ``a``'s gradient is then made in one pass, where a
    separate ``index_select`` would fill a full-size zero gradient that autograd then adds.
    """
    parts = a.new_zeros(0, dtype=torch.long) if parts is None else parts
    return _UnpooledSquaredError.apply(a, targets.projected, targets.energy, pyramid, parts)
