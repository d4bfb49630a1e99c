"""Dec_RvS / Dec_RvG: a parent's code to its child slots (and, for the structure, their existence,
labels and relations)."""

import torch
from torch import nn
from torch.nn import functional as F

from dsgnet.nn.blocks import act
from dsgnet.nn.message_passing import message_pass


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
