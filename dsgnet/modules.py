"""DSG-Net's building blocks: mesh convolution, the conditional part VAE, graph child
encoders/decoders, the box head and the latent sampler.

Every block works on flat batches (rows of nodes plus index tensors), so the same code
serves one parent at a time (the per-shape reference path) and all parents of a depth
across a batch (the fast path).
"""

import numpy as np
import torch
from scipy import sparse
from torch import nn
from torch.nn import functional as F

from acapkit import topology
from acapkit.template import SEGMENTS, box_mesh, get_template
from dsgnet.acap_torch import csr_pair, sparse_apply

#: LeakyReLU slope (StructureNet's MLPs use LeakyReLU; the paper: no batch norm).
SLOPE = 0.1


def act(x):
    return F.leaky_relu(x, SLOPE)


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
        for (i, wi) in options[0]:
            for (j, wj) in options[1]:
                for (k, wk) in options[2]:
                    rows.append(v)
                    cols.append(lookup[(i, j, k)])
                    vals.append(wi * wj * wk)
    up = sparse.csr_matrix((vals, (rows, cols)), shape=(len(fine), len(coarse)))
    down = sparse.csr_matrix(up.T)
    down = sparse.diags(1.0 / np.asarray(down.sum(axis=1)).ravel()) @ down
    return down.tocsr(), up


class VertexOperator:
    """A fixed sparse ``(Vo, Vi)`` map over the vertices of every part.

    Applied to *vertex-major* features, ``(Vi, P, C) -> (Vo, P, C)``: that layout is one
    contiguous ``(Vi, P * C)`` matrix, so no transpose is copied around the product, and
    the backward pass uses a cached transpose (CSR, per device and dtype).
    """

    def __init__(self, matrix):
        self.matrix = matrix.tocsr()
        self._torch = {}

    def __call__(self, x):
        key = (str(x.device), x.dtype)
        if key not in self._torch:
            self._torch[key] = csr_pair(self.matrix, x.device, x.dtype)
        V, P, C = x.shape
        return sparse_apply(x.reshape(V, P * C), *self._torch[key]).reshape(-1, P, C)


class MeshConv(nn.Module):
    """Mesh graph convolution on the template: ``y_i = W_s x_i + W_n mean_{j ~ i} x_j + b``.

    Shapes: vertex-major ``(V, P, c_in) -> (V, P, c_out)``. The neighbour mean is taken
    on whichever of ``x`` and ``W_n x`` has fewer channels (they commute).
    """

    def __init__(self, c_in, c_out, operator):
        super().__init__()
        self.own = nn.Linear(c_in, c_out)
        self.neighbors = nn.Linear(c_in, c_out, bias=False)
        self.mean = operator  # the shared VertexOperator of neighbour means, not a parameter

    def forward(self, x):
        if self.neighbors.out_features < x.shape[-1]:
            return self.own(x) + self.mean(self.neighbors(x))
        return self.own(x) + self.neighbors(self.mean(x))


class PartEncoder(nn.Module):
    """Enc_PG: ``([X ; c], f^S) -> f^G``: two mesh convolutions, then fully connected.

    The first convolution runs on the template, the second on the half-resolution cube
    after pooling (:func:`grid_pooling`), so the fully connected layer sees 1352
    vertices instead of 5402 (4x fewer weights and flops, the bulk of the part VAE).

    Shapes: features ``(P, V, 9)`` (normalised), centres ``(P, 3)``, condition
    ``(P, cond)`` -> ``(P, feat)``.
    """

    def __init__(self, pyramid, cond, feat, channels=(8, 8), hidden=256):
        super().__init__()
        c1, c2 = channels
        self.pyramid = pyramid
        self.conv1 = MeshConv(9, c1, pyramid.fine)
        self.conv2 = MeshConv(c1, c2, pyramid.coarse)
        self.flat = nn.Linear(pyramid.n_coarse * c2, hidden)
        self.out = nn.Linear(hidden + 3 + cond, feat)

    def forward(self, features, centers, cond):
        x = features.transpose(0, 1).contiguous()  # vertex-major (V, P, 9)
        h = act(self.conv2(self.pyramid.down(act(self.conv1(x)))))
        h = act(self.flat(h.transpose(0, 1).reshape(len(features), -1)))
        return act(self.out(torch.cat([h, centers, cond], dim=-1)))


class PartDecoder(nn.Module):
    """Dec_PG: ``(f^G, f^S) -> (X, c)``: fully connected, then two mesh convolutions
    (on the half-resolution cube, then, unpooled, on the template).

    Shapes: ``(P, feat), (P, cond) -> (P, V, 9)`` normalised features, ``(P, 3)`` centres.
    """

    def __init__(self, pyramid, cond, feat, channels=(8, 8), hidden=256):
        super().__init__()
        c1, c2 = channels
        self.pyramid, self.c2 = pyramid, c2
        self.inp = nn.Linear(feat + cond, hidden)
        self.flat = nn.Linear(hidden, pyramid.n_coarse * c2)
        self.conv1 = MeshConv(c2, c1, pyramid.coarse)
        self.conv2 = MeshConv(c1, 9, pyramid.fine)
        self.center = nn.Sequential(nn.Linear(feat + cond, hidden), nn.LeakyReLU(SLOPE), nn.Linear(hidden, 3))

    def forward(self, feat, cond):
        x = torch.cat([feat, cond], dim=-1)
        h = act(self.flat(act(self.inp(x)))).reshape(len(x), self.pyramid.n_coarse, self.c2)
        h = self.pyramid.up(act(self.conv1(h.transpose(0, 1).contiguous())))  # vertex-major
        return self.conv2(h).transpose(0, 1), self.center(x)


class MeshPyramid:
    """The operators the part VAE shares: neighbour means on the template and on the
    half-resolution cube, and pooling between them (:class:`VertexOperator`, not parameters)."""

    def __init__(self):
        t = get_template()
        cv, cf = box_mesh(SEGMENTS // 2)
        self.fine = VertexOperator(mesh_mean_operator(t.vertices, t.faces))
        self.coarse = VertexOperator(mesh_mean_operator(cv, cf))
        self.down, self.up = (VertexOperator(m) for m in grid_pooling())
        self.n_coarse = len(cv)


def message_pass(h, edges, op, n_types):
    """One round of edge-conditioned messages, max-aggregated at the receiving node.

    Parameters
    ----------
    h : (n, hidden) float
    edges : (E, 3) long    directed (sender, receiver, type)
    op : nn.Linear         (2 hidden + n_types) -> hidden

    Returns
    -------
    (n, hidden) float: the largest incoming message, 0 for nodes without edges.
    """
    out = h.new_zeros(h.shape[0], op.out_features)
    if len(edges) == 0:
        return out
    kind = F.one_hot(edges[:, 2], n_types).to(h.dtype)
    msg = act(op(torch.cat([h.index_select(0, edges[:, 0]), h.index_select(0, edges[:, 1]), kind], dim=-1)))
    index = edges[:, 1:2].expand(-1, msg.shape[1])
    return out.scatter_reduce(0, index, msg, reduce="amax", include_self=False)


def both_directions(edges):
    """``(E, 3) -> (2E, 3)``: each undirected relation as two directed edges."""
    return torch.cat([edges, edges[:, [1, 0, 2]]], dim=0)


class ChildEncoder(nn.Module):
    """Enc_RvS / Enc_RvG: children's features -> the parent's, by message passing and max-pooling.

    ``forward(x (n, feat), parent (n,) long in [0, n_parents), n_parents, edges (E, 3)
    long undirected (a, b, type) over rows of x, extra (n_parents, n_extra) or None)
    -> (n_parents, feat)``
    """

    def __init__(self, feat, hidden, n_extra=0, iterations=2, n_types=4):
        super().__init__()
        self.n_types = n_types
        self.child = nn.Linear(feat, hidden)
        self.edge_ops = nn.ModuleList(nn.Linear(2 * hidden + n_types, hidden) for _ in range(iterations))
        self.parent = nn.Linear(hidden * (iterations + 1) + n_extra, feat)

    def forward(self, x, parent, n_parents, edges, extra=None):
        h = act(self.child(x))
        directed = both_directions(edges)
        rounds = [h]
        for op in self.edge_ops:
            h = message_pass(h, directed, op, self.n_types)
            rounds.append(h)
        h = torch.cat(rounds, dim=-1)
        pooled = h.new_zeros(n_parents, h.shape[1])
        pooled = pooled.scatter_reduce(0, parent[:, None].expand(-1, h.shape[1]), h, reduce="amax", include_self=False)
        if extra is not None:
            pooled = torch.cat([pooled, extra], dim=-1)
        return act(self.parent(pooled))


class ChildDecoder(nn.Module):
    """Dec_RvS / Dec_RvG: a parent's feature -> up to ``max_children`` child slots.

    With ``n_labels`` (the structure decoder) it also predicts, per slot, existence, label
    and leaf logits, and per slot pair the relation logits (symmetric); messages then
    pass along the predicted relations. Without (the geometry decoder), messages pass
    along the relations it is given.

    ``forward(parent (n, feat), edges=None (E, 3) long directed over the n * K slot rows)``
    returns a dict with ``children (n, K, feat)`` and, for the structure decoder,
    ``exists (n, K)``, ``labels (n, K, n_labels)``, ``leaf (n, K)``,
    ``edges (n, K, K, n_types)`` logits and ``edge_list`` (the directed edges used).
    """

    def __init__(self, feat, hidden, max_children=10, iterations=2, n_types=4, n_labels=None):
        super().__init__()
        self.K, self.hidden, self.n_types = max_children, hidden, n_types
        self.slots = nn.Linear(feat, hidden * max_children)
        self.edge_ops = nn.ModuleList(nn.Linear(2 * hidden + n_types, hidden) for _ in range(iterations))
        self.child = nn.Linear(hidden * (iterations + 1), feat)
        self.structure = n_labels is not None
        if self.structure:
            self.exists = nn.Linear(hidden, 1)
            self.edge_latent = nn.Linear(2 * hidden, hidden)
            self.edge_exists = nn.Linear(hidden, n_types)
            self.labels = nn.Linear(feat, n_labels)
            self.leaf = nn.Linear(feat, 1)

    def forward(self, parent, edges=None, use_edges=True):
        n, K = parent.shape[0], self.K
        h = act(self.slots(parent)).reshape(n, K, self.hidden)
        out = {}
        if self.structure:
            out["exists"] = self.exists(h)[..., 0]
            pair = torch.cat([h[:, :, None].expand(-1, -1, K, -1), h[:, None].expand(-1, K, -1, -1)], dim=-1)
            logits = self.edge_exists(act(self.edge_latent(pair)))
            logits = 0.5 * (logits + logits.transpose(1, 2))
            out["edges"] = logits
            none = logits.new_zeros((0, 3), dtype=torch.long)
            edges = predicted_edges(logits, out["exists"]) if use_edges else none
            out["edge_list"] = edges
        flat = h.reshape(n * K, self.hidden)
        rounds = [flat]
        for op in self.edge_ops:
            flat = message_pass(flat, edges, op, self.n_types)
            rounds.append(flat)
        children = act(self.child(torch.cat(rounds, dim=-1))).reshape(n, K, -1)
        out["children"] = children
        if self.structure:
            out["labels"] = self.labels(children)
            out["leaf"] = self.leaf(children)[..., 0]
        return out


def predicted_edges(logits, exists):
    """Directed slot edges ``(E, 3)`` (row, row, type) where a relation logit is positive
    between two slots predicted to exist.

    Rows index the flattened ``(n * K)`` slots; self pairs are left out.
    """
    n, K = logits.shape[:2]
    off = ~torch.eye(K, dtype=torch.bool, device=logits.device)[None, :, :, None]
    alive = exists.detach() > 0
    both = (alive[:, :, None] & alive[:, None, :])[..., None]
    p, i, j, t = torch.nonzero((logits.detach() > 0) & off & both, as_tuple=True)
    return torch.stack([p * K + i, p * K + j, t], dim=1)


class BoxHead(nn.Module):
    """Box of a node from its geometry and structure features.

    ``(n, feat), (n, feat) -> (n, 12)`` StructureNet box: centre, size, xdir, ydir (unit
    and orthogonal by Gram-Schmidt).
    """

    def __init__(self, feat, hidden):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(2 * feat, hidden), nn.LeakyReLU(SLOPE), nn.Linear(hidden, 12))

    def forward(self, geometry, structure):
        raw = self.mlp(torch.cat([geometry, structure], dim=-1))
        x = F.normalize(raw[..., 6:9], dim=-1)
        y = raw[..., 9:12]
        y = F.normalize(y - (y * x).sum(-1, keepdim=True) * x, dim=-1)
        return torch.cat([raw[..., :6], x, y], dim=-1)


class Sampler(nn.Module):
    """Root feature -> Gaussian latent: ``(B, feat) -> z, mu, logvar`` each ``(B, latent)``."""

    def __init__(self, feat, latent):
        super().__init__()
        self.mu = nn.Linear(feat, latent)
        self.logvar = nn.Linear(feat, latent)

    def forward(self, x, noise=None):
        """``noise`` (B, latent) standard normal samples, or None for the mean (no sampling)."""
        mu, logvar = self.mu(x), self.logvar(x)
        if noise is None:
            return mu, mu, logvar
        return mu + noise.to(mu) * torch.exp(0.5 * logvar), mu, logvar


def kl_divergence(mu, logvar):
    """``(B, L) -> (B,)``: KL of N(mu, exp(logvar)) from N(0, I)."""
    return -0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp()).sum(dim=-1)


# -- boxes as points ---------------------------------------------------------------------

#: The 26 surface points of the unit cube's 3x3x3 lattice (corners, edge midpoints, face centres).
_LATTICE = np.array([(x, y, z) for x in (-0.5, 0, 0.5) for y in (-0.5, 0, 0.5) for z in (-0.5, 0, 0.5)
                     if (x, y, z) != (0, 0, 0)])  # fmt: skip


def box_points(boxes):
    """``(..., 12) -> (..., 26, 3)``: surface points of StructureNet boxes."""
    u = torch.as_tensor(_LATTICE, dtype=boxes.dtype, device=boxes.device)
    center, size, x, y = boxes[..., 0:3], boxes[..., 3:6], boxes[..., 6:9], boxes[..., 9:12]
    z = torch.cross(x, y, dim=-1)
    axes = torch.stack([x, y, z], dim=-1) * size[..., None, :]  # columns scaled
    return center[..., None, :] + torch.einsum("...ij,pj->...pi", axes, u)


def point_chamfer(a, b):
    """``(..., n, 3), (..., m, 3) -> (...)``: mean squared nearest distance, both ways, summed."""
    d = (a[..., :, None, :] - b[..., None, :, :]).pow(2).sum(-1)
    return d.min(dim=-1).values.mean(-1) + d.min(dim=-2).values.mean(-1)
