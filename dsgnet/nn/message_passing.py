"""Edge-conditioned message passing over flat node batches, max-aggregated (both child networks use it)."""

import torch
from torch.nn import functional as F

from dsgnet.nn.blocks import act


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
