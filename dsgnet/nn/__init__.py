"""DSG-Net's building blocks: mesh convolution, the conditional part VAE, graph child
encoders/decoders, the box head and the latent sampler.

Every block works on flat batches (rows of nodes plus index tensors), so the same code
serves one parent at a time (the per-shape reference path) and all parents of a depth
across a batch (the fast path).
"""

from typing import NamedTuple

import numpy as np
import torch
from scipy import sparse
from torch import nn
from torch.nn import functional as F

from acapkit.geometry import topology
from acapkit.geometry.template import SEGMENTS, box_mesh, get_template
from dsgnet.nn.acap_decode import SparseOperator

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


class VertexOperator(SparseOperator):
    """A fixed sparse ``(Vo, Vi)`` map over the vertices of every part.

    Applied to *vertex-major* features, ``(Vi, P, C) -> (Vo, P, C)``: that layout is one
    contiguous ``(Vi, P * C)`` matrix, so no transpose is copied around the product.
    """

    def __call__(self, x):
        V, P, C = x.shape
        return super().__call__(x.reshape(V, P * C)).reshape(-1, P, C)


def narrow_linear(layer, x):
    """``layer(x)`` for an ``nn.Linear`` with few channels applied to many rows.

    On the CPU the GEMM runs 2-3x below memory speed when the inner dimension is 8 or
    9 (the part VAE's channels); pairing rows, ``x`` as ``(n/2, 2 c_in)`` times
    ``diag(W^T, W^T)``, doubles it for the same result (measured here: 294k rows of 8
    channels, 4.3 ms instead of 9.6 forward and 3.7 instead of 12 for the weight's gradient).
    """
    n = x.numel() // x.shape[-1]
    if n % 2 or x.device.type != "cpu":
        return layer(x)
    w = layer.weight.t()
    pair = torch.block_diag(w, w)
    rows = x.reshape(n // 2, 2 * x.shape[-1])
    y = rows @ pair if layer.bias is None else torch.addmm(layer.bias.repeat(2), rows, pair)
    return y.reshape(*x.shape[:-1], layer.out_features)


def native_bfloat16():
    """True when this CPU multiplies bfloat16 matrices in hardware (AVX-512 BF16 or AMX):
    there a bfloat16 product of the part VAE's widest layers runs 4-5x faster than float32."""
    probes = ("_is_avx512_bf16_supported", "_is_amx_tile_supported")
    return any(getattr(torch.cpu, name, lambda: False)() for name in probes)


class WideLinear(nn.Linear):
    """``nn.Linear`` that multiplies in bfloat16 while training when :attr:`low_precision` is set.

    For the part VAE's widest layers (``10816 x 256``, most of a step's floating-point
    work). Mixed precision as on GPUs: the weights stay float32 (the optimiser updates
    them); inputs and weights are rounded to bfloat16 for the product, which accumulates
    in float32, is rounded to bfloat16 and returned as float32 (the gradients likewise).
    Only products whose gradient is taken are rounded: evaluation (``model.eval()``) and
    anything under ``torch.no_grad()`` (the checkpoint's code statistics) run in float32.
    The same parameters as ``nn.Linear``, so checkpoints do not depend on it.
    """

    low_precision = False

    def forward(self, x):
        if not (self.low_precision and self.training and torch.is_grad_enabled()):
            return super().forward(x)
        bias = None if self.bias is None else self.bias.bfloat16()
        return F.linear(x.bfloat16(), self.weight.bfloat16(), bias).float()


class MeshConv(nn.Module):
    """Mesh graph convolution on the template: ``y_i = W_s x_i + W_n mean_{j ~ i} x_j + b``.

    Shapes: vertex-major ``(V, P, c_in) -> (V, P, c_out)``. The neighbour mean is taken
    on whichever of ``x`` and ``W_n x`` has fewer channels (they commute).
    :meth:`pooled` and :meth:`unpooled` evaluate the same convolution next to a change
    of resolution without materialising the full-resolution result.
    """

    def __init__(self, c_in, c_out, operator):
        super().__init__()
        self.own = nn.Linear(c_in, c_out)
        self.neighbors = nn.Linear(c_in, c_out, bias=False)
        self.mean = operator  # the shared VertexOperator of neighbour means, not a parameter

    def forward(self, x):
        if self.neighbors.out_features < x.shape[-1]:
            return narrow_linear(self.own, x) + self.mean(narrow_linear(self.neighbors, x))
        return narrow_linear(self.own, x) + narrow_linear(self.neighbors, self.mean(x))

    def pooled(self, x, pool):
        """``D conv(x)``: the convolution averaged onto the coarse vertices (a strided convolution).

        ``pool`` is ``[D ; D M]`` (:attr:`MeshPyramid.pool`); as ``D`` averages,
        ``D conv(x) = W_s (D x) + W_n (D M x) + b``: one sparse product over the fine
        vertices, the weights applied at the coarse ones. ``(V, P, c_in) -> (Vc, P, c_out)``.
        """
        return self.from_pooled(pool(x))

    def from_pooled(self, px):
        """:meth:`pooled` given ``px = pool(x)`` ``(2 Vc, P, c_in)`` (which
        :attr:`MeshPyramid.roundtrip` makes from coarse features)."""
        own, neighbors = px.chunk(2)
        return narrow_linear(self.own, own) + narrow_linear(self.neighbors, neighbors)

    def unpooled(self, h, unpool):
        """``conv(U h)`` for coarse features ``h``: ``(Vc, P, c_in) -> (V, P, c_out)``.

        ``unpool`` is ``[U, M U]`` (:attr:`MeshPyramid.unpool`); as ``U`` interpolates,
        ``conv(U h) = U (W_s h + b) + M U (W_n h)``: the weights applied at the coarse
        vertices, one sparse product to the fine ones. The same function as
        ``self(U h)``, with no full-resolution intermediate.
        """
        return unpool(self.unpool_input(h))

    def unpool_input(self, h):
        """``a = [W_s h + b ; W_n h]`` ``(2 Vc, P, c_out)``, with :meth:`unpooled` ``= unpool a``."""
        return torch.cat([narrow_linear(self.own, h), narrow_linear(self.neighbors, h)])


class PartEncoder(nn.Module):
    """Enc_PG: ``([X ; c], f^S) -> f^G``: two mesh convolutions, then fully connected.

    The first convolution is strided onto the half-resolution cube (:meth:`MeshConv.pooled`),
    the second runs there, so the fully connected layer sees 1352 vertices instead of
    5402 (4x fewer weights and flops, the bulk of the part VAE) and only one sparse
    product touches the full resolution.

    Shapes: vertex-major normalised features ``(V, P, 9)``, centres ``(P, 3)``, condition
    ``(P, cond)`` -> ``(P, feat)``.
    """

    def __init__(self, pyramid, cond, feat, channels=(8, 8), hidden=256):
        super().__init__()
        c1, c2 = channels
        self.pyramid = pyramid
        self.conv1 = MeshConv(9, c1, pyramid.fine)
        self.conv2 = MeshConv(c1, c2, pyramid.coarse)
        self.flat = WideLinear(pyramid.n_coarse * c2, hidden)
        self.out = nn.Linear(hidden + 3 + cond, feat)

    def forward(self, features, centers, cond, pooled=False):
        """``pooled``: ``features`` is already ``pyramid.pool`` of them, ``(2 Vc, P, 9)`` (see :class:`PartDecoder`)."""
        first = self.conv1.from_pooled(features) if pooled else self.conv1.pooled(features, self.pyramid.pool)
        h = act(self.conv2(act(first)))
        h = act(self.flat(h.transpose(0, 1).reshape(len(centers), -1)))
        return act(self.out(torch.cat([h, centers, cond], dim=-1)))


class PartDecoder(nn.Module):
    """Dec_PG: ``(f^G, f^S) -> (X, c)``: fully connected, then two mesh convolutions
    (on the half-resolution cube, then, unpooled, on the template: :meth:`MeshConv.unpooled`).

    Shapes: ``(P, feat), (P, cond) ->`` vertex-major normalised features ``(V, P, 9)``,
    centres ``(P, 3)``.
    """

    def __init__(self, pyramid, cond, feat, channels=(8, 8), hidden=256):
        super().__init__()
        c1, c2 = channels
        self.pyramid, self.c2 = pyramid, c2
        self.inp = nn.Linear(feat + cond, hidden)
        self.flat = WideLinear(hidden, pyramid.n_coarse * c2)
        self.conv1 = MeshConv(c2, c1, pyramid.coarse)
        self.conv2 = MeshConv(c1, 9, pyramid.fine)
        self.center = nn.Sequential(nn.Linear(feat + cond, hidden), nn.LeakyReLU(SLOPE), nn.Linear(hidden, 3))

    def forward(self, feat, cond, output="vertices"):
        """``output``: what of the features ``X`` to return.

        - ``"vertices"``: ``X`` itself ``(V, P, 9)``;
        - ``"pooled"``: ``pyramid.pool X`` ``(2 Vc, P, 9)``, what :class:`PartEncoder`
          reads first (the cycle re-encodes decoded parts): pool after unpool is one sparse
          operator, :attr:`MeshPyramid.roundtrip`, with fewer entries than the two;
        - ``"coarse"``: ``a`` ``(2 Vc, P, 9)`` with ``X = pyramid.unpool a``, for the losses
          (:func:`unpooled_squared_error`), which then need no full-resolution ``X``.
        """
        x = torch.cat([feat, cond], dim=-1)
        h = act(self.flat(act(self.inp(x)))).reshape(len(x), self.pyramid.n_coarse, self.c2)
        h = act(self.conv1(h.transpose(0, 1).contiguous()))
        a = self.conv2.unpool_input(h)
        if output == "coarse":
            return a, self.center(x)
        if output not in ("vertices", "pooled"):
            raise ValueError(f"unknown output {output!r}")
        return (self.pyramid.roundtrip if output == "pooled" else self.pyramid.unpool)(a), self.center(x)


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


class _ScatterMax(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values, index, n):
        index = index.contiguous()  # a strided index (a column of an edge list) takes a 20x slower kernel
        out = values.new_zeros(n, values.shape[1])
        out = out.scatter_reduce(0, index[:, None].expand_as(values), values, reduce="amax", include_self=False)
        won = (values == out.index_select(0, index)).to(values.dtype)
        ties = torch.zeros_like(out).index_add_(0, index, won)
        if (ties > 1).any():
            won = won / ties.index_select(0, index)
        ctx.save_for_backward(index, won)
        return out

    @staticmethod
    def backward(ctx, grad):
        index, share = ctx.saved_tensors
        return grad.index_select(0, index) * share, None, None


def scatter_max(values, index, n):
    """Row-wise max of ``values`` ``(E, C)`` grouped by ``index`` ``(E,)`` into ``(n, C)``; 0 for empty groups.

    ``scatter_reduce(amax, include_self=False)`` with the same gradient (split evenly
    among ties), whose own backward pass is 20x slower than its forward on the CPU and
    was a fifth of a training step.
    """
    return _ScatterMax.apply(values, index, n)


def message_pass(h, edges, op):
    """One round of edge-conditioned messages, max-aggregated at the receiving node.

    Parameters
    ----------
    h : (n, hidden) float
    edges : (E, 3) long    directed (sender, receiver, type)
    op : nn.Linear         (2 hidden + n_types) -> hidden, over [h_a ; h_b ; type one-hot]

    Returns
    -------
    (n, hidden) float: the largest incoming message, 0 for nodes without edges.
    """
    if len(edges) == 0:
        return h.new_zeros(h.shape[0], op.out_features)
    # W [h_a ; h_b ; onehot(t)] + b = (W_a h)_a + (W_b h + b)_b + W_t[:, t]: the products
    # per node, not per edge (edges outnumber nodes ~10x early in training)
    k = h.shape[1]
    sender = F.linear(h, op.weight[:, :k])
    receiver = F.linear(h, op.weight[:, k : 2 * k], op.bias)
    kind = op.weight[:, 2 * k :].t()  # (n_types, out)
    a, b, t = edges.t().contiguous()  # contiguous indices: strided ones take slow kernels
    msg = act(sender.index_select(0, a) + receiver.index_select(0, b) + kind.index_select(0, t))
    return scatter_max(msg, b, h.shape[0])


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
        self.child = nn.Linear(feat, hidden)
        self.edge_ops = nn.ModuleList(nn.Linear(2 * hidden + n_types, hidden) for _ in range(iterations))
        self.parent = nn.Linear(hidden * (iterations + 1) + n_extra, feat)

    def forward(self, x, parent, n_parents, edges, extra=None):
        h = act(self.child(x))
        directed = both_directions(edges)
        rounds = [h]
        for op in self.edge_ops:
            h = message_pass(h, directed, op)
            rounds.append(h)
        h = torch.cat(rounds, dim=-1)
        pooled = scatter_max(h, parent, n_parents)
        if extra is not None:
            pooled = torch.cat([pooled, extra], dim=-1)
        return act(self.parent(pooled))


class ChildDecoder(nn.Module):
    """Dec_RvS / Dec_RvG: a parent's feature -> up to ``max_children`` child slots.

    With ``n_labels`` (the structure decoder) it also predicts, per slot, existence, label
    and leaf logits, and per slot pair the relation logits (symmetric); messages then
    pass along the predicted relations. Without (the geometry decoder), messages pass
    along the relations it is given.

    ``context`` (width ``context``): what each slot gets to know besides the parent's
    feature; the geometry decoder is told what the structure decoder made of each slot.

    ``forward(parent (n, feat), edges=None (E, 3) long directed over the n * K slot rows,
    context=None (n, K, context))`` returns a dict with ``children (n, K, feat)`` and, for the structure decoder,
    ``exists (n, K)``, ``labels (n, K, n_labels)``, ``leaf (n, K)``,
    ``edges (n, K, K, n_types)`` logits and ``edge_list`` (the directed edges used).
    """

    def __init__(self, feat, hidden, max_children=10, iterations=2, n_types=4, n_labels=None, context=0):
        super().__init__()
        self.K, self.hidden = max_children, hidden
        self.slots = nn.Linear(feat, hidden * max_children)
        self.context = nn.Linear(context, hidden) if context else None
        self.edge_ops = nn.ModuleList(nn.Linear(2 * hidden + n_types, hidden) for _ in range(iterations))
        self.child = nn.Linear(hidden * (iterations + 1), feat)
        self.structure = n_labels is not None
        if self.structure:
            self.exists = nn.Linear(hidden, 1)
            self.edge_latent = nn.Linear(2 * hidden, hidden)
            self.edge_exists = nn.Linear(hidden, n_types)
            self.labels = nn.Linear(feat, n_labels)
            self.leaf = nn.Linear(feat, 1)

    def forward(self, parent, edges=None, use_edges=True, context=None):
        n, K = parent.shape[0], self.K
        h = self.slots(parent).reshape(n, K, self.hidden)
        if self.context is not None:
            h = h + self.context(context)
        h = act(h)
        out = {}
        if self.structure:
            out["exists"] = self.exists(h)[..., 0]
            # W [h_i ; h_j] + b as (W_1 h)_i + (W_2 h + b)_j: per slot, not per slot pair
            w = self.edge_latent.weight
            first, second = F.linear(h, w[:, : self.hidden]), F.linear(h, w[:, self.hidden :], self.edge_latent.bias)
            logits = self.edge_exists(act(first[:, :, None] + second[:, None]))
            logits = 0.5 * (logits + logits.transpose(1, 2))
            out["edges"] = logits
            none = logits.new_zeros((0, 3), dtype=torch.long)
            edges = predicted_edges(logits, out["exists"]) if use_edges else none
            out["edge_list"] = edges
        flat = h.reshape(n * K, self.hidden)
        rounds = [flat]
        for op in self.edge_ops:
            flat = message_pass(flat, edges, op)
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


class LatentNorm(nn.Module):
    """Batch normalisation of the codes' means, without a learned scale (BN-VAE, Zhu et al. 2020).

    Each dimension of the means is standardised over the batch (over all processes,
    under ``torch.distributed``) in training and by running statistics otherwise, so
    the codes of different shapes stay about one unit apart however small the
    encoder's differences are, and their spread matches the N(0, I) prior that
    generation samples from. ``(B, latent) -> (B, latent)``.
    """

    def __init__(self, latent, momentum=0.1, eps=1e-5):
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.register_buffer("running_mean", torch.zeros(latent))
        self.register_buffer("running_var", torch.ones(latent))
        self.batch_stats = None

    def forward(self, x, reuse_batch_stats=False):
        """``reuse_batch_stats``: normalise with the statistics of the last training batch
        (the cycle's re-encoded codes are compared with the batch's own)."""
        if reuse_batch_stats and self.training and self.batch_stats is not None:
            mean, var = self.batch_stats
        elif self.training and _global_rows(x) > 1:
            mean, var = _batch_moments(x)
            with torch.no_grad():
                self.running_mean.lerp_(mean, self.momentum)
                self.running_var.lerp_(var, self.momentum)
            self.batch_stats = (mean, var)
        else:
            mean, var = self.running_mean, self.running_var
        return (x - mean) * torch.rsqrt(var + self.eps)

    @torch.no_grad()
    def set_statistics(self, x):
        """Make the running statistics the exact moments of the rows of ``x`` ``(N, latent)``."""
        x64 = x.double()
        mean = x64.mean(0)
        self.running_mean.copy_(mean)
        self.running_var.copy_((x64 - mean).pow(2).mean(0))


def world_size():
    """Processes of the distributed run, 1 without one."""
    dist = torch.distributed
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _global_rows(x):
    return len(x) * world_size()


def _batch_moments(x):
    """Mean and (biased) variance over the rows of ``x`` ``(B, n)``, over every process's rows.

    Summed in float64: the normalisation divides by the spread, which magnifies the
    rounding of the sums (and their order differs between one process and several).
    """
    x64 = x.double()
    if world_size() == 1:
        mean = x64.mean(0)
        return mean.to(x.dtype), (x64 - mean).pow(2).mean(0).to(x.dtype)
    import warnings

    from torch.distributed.nn.functional import all_reduce  # differentiable

    n = _global_rows(x)
    with warnings.catch_warnings():  # deprecated, but the differentiable one
        warnings.simplefilter("ignore", FutureWarning)
        mean = all_reduce(x64.sum(0)) / n
        var = all_reduce((x64 - mean).pow(2).sum(0)) / n
    return mean.to(x.dtype), var.to(x.dtype)


class Sampler(nn.Module):
    """Root feature -> Gaussian latent: ``(B, feat) -> z, mu, logvar`` each ``(B, latent)``.

    ``normalize``: the means go through :class:`LatentNorm`.
    """

    def __init__(self, feat, latent, logvar_init=-6.0, normalize=False):
        super().__init__()
        # no bias before the normalisation: its gradient would be zero but for rounding,
        # which Adam turns into full-size steps
        self.mu = nn.Linear(feat, latent, bias=not normalize)
        self.logvar = nn.Linear(feat, latent)
        self.norm = LatentNorm(latent) if normalize else None
        # Start nearly deterministic (std e^-3): at the default init the noise (std 1) is
        # ~20x the distance between different shapes' codes, and the decoder learns to
        # ignore the code before the encoder can separate shapes (posterior collapse).
        nn.init.zeros_(self.logvar.weight)
        nn.init.constant_(self.logvar.bias, logvar_init)

    def mean(self, x, reuse_batch_stats=False):
        """The codes' means ``(B, latent)`` (see :meth:`LatentNorm.forward`)."""
        mu = self.mu(x)
        return mu if self.norm is None else self.norm(mu, reuse_batch_stats)

    def forward(self, x, noise=None):
        """``noise`` (B, latent) standard normal samples, or None for the mean (no sampling)."""
        mu, logvar = self.mean(x), self.logvar(x)
        if noise is None:
            return mu, mu, logvar
        return mu + noise.to(mu) * torch.exp(0.5 * logvar), mu, logvar


def kl_divergence(mu, logvar):
    """``(B, L) -> (B,)``: KL of N(mu, exp(logvar)) from N(0, I)."""
    return -0.5 * (1.0 + logvar - mu.pow(2) - logvar.exp()).sum(dim=-1)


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
