"""Enc_RvS / Enc_RvG: a parent's code from its children's."""

import torch
from torch import nn

from dsgnet.nn.blocks import act
from dsgnet.nn.message_passing import both_directions, message_pass, scatter_max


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
