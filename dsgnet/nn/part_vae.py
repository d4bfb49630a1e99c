"""The conditional part VAE's networks: mesh convolution, Enc_PG and Dec_PG."""

import torch
from torch import nn

from dsgnet.nn.blocks import SLOPE, act
from dsgnet.nn.fast_linear import WideLinear, narrow_linear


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
