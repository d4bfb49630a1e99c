"""The teacher-forced decode scored against the ground truth, one level at a time.

Which decoded slot stands for which ground-truth child (:func:`matching_cost`, Hungarian
:func:`match_children`), then the level's loss terms on the matched slots
(:func:`level_losses`), with the slot indexing they share with :mod:`dsgnet.model` and
the reference path (:mod:`dsgnet.recursive`).
"""

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch.nn import functional as F

from dsgnet.nn import point_chamfer


def pick_slots(x, parent, slot):
    """``x[parent, slot]`` for ``(n, K, ...)`` slot tensors, as one ``index_select``.

    (Advanced indexing backpropagates through an accumulating ``index_put``, which
    deterministic mode serialises; ``index_select`` backpropagates through ``index_add``.)
    """
    return x.flatten(0, 1).index_select(0, parent * x.shape[1] + slot)


def level_edges(edges, clo, chi):
    """The relations among rows ``clo:chi``, re-indexed from 0."""
    sel = (edges[:, 0] >= clo) & (edges[:, 0] < chi)
    e = edges[sel].clone()
    e[:, :2] -= clo
    return e


def masked_labels(logits, allowed):
    return logits.masked_fill(~allowed, -1e4)


def sibling_pairs(cpos, crank):
    """Index pairs ``(i, j)`` of children of one parent with ``rank_i < rank_j``."""
    same = (cpos[:, None] == cpos[None, :]) & (crank[:, None] < crank[None, :])
    ii, jj = torch.nonzero(same, as_tuple=True)
    return ii, jj


def matching_cost(model, sd, pts, gt_points, labels, parent_labels, cpos):
    """What assigning each ground-truth child to each slot of its parent costs: ``(nc, K)``.

    The box Chamfer (``pts`` ``(n, K, 26, 3)`` decoded, ``gt_points`` ``(nc, 26, 3)``
    true), plus ``config.match_scores`` times the slot's own verdict on being that child:
    ``-log sigmoid(exists)`` and the cross-entropy of the child's label (``labels``
    ``(nc,)``, among those allowed under ``parent_labels`` ``(n,)``), as DETR matches.
    On boxes alone the slot a child got changed from shape to shape (the seat, in every
    chair, went to one of 4 slots), so the code had to say which slot each shape uses;
    with the scores a slot that already claims the child keeps it (docs/dsgnet.md,
    "Slot matching").
    """
    cost = point_chamfer(pts[cpos].detach(), gt_points[:, None])
    w = model.config.match_scores
    if w:
        exists = sd["exists"].detach()[cpos]  # (nc, K)
        logits = masked_labels(sd["labels"].detach()[cpos], model.allowed[parent_labels][cpos][:, None])
        label_nll = F.cross_entropy(logits.transpose(1, 2), labels[:, None].expand_as(exists), reduction="none")
        cost = cost + w * (F.softplus(-exists) + label_nll)
    if model.config.slot_prior:
        counts = model.slot_counts[parent_labels[cpos], labels]  # (nc, K)
        cost = cost - model.config.slot_prior * torch.log(counts / counts.sum(-1, keepdim=True))
    return cost


def match_children(cost, cpos):
    """Hungarian assignment of each ground-truth child to a slot of its parent.

    Parameters
    ----------
    cost : (nc, K) float   each child's box Chamfer to each slot of its parent
    cpos : (nc,) long      the child's parent (position among the level's parents)

    Returns
    -------
    (nc,) long: the slot matched to each child.
    """
    cost_np = cost.detach().cpu().double().numpy()
    pos = cpos.cpu().numpy()
    slot = np.empty(len(pos), dtype=np.int64)
    order = np.argsort(pos, kind="stable")
    bounds = np.flatnonzero(np.diff(pos[order])) + 1
    for group in np.split(order, bounds):
        if len(group):
            rows, cols = linear_sum_assignment(cost_np[group])
            slot[group[rows]] = cols
    return torch.as_tensor(slot, device=cost.device)


def level_losses(model, batch, sd, pts, gt_points, child, cpos, crank, slot, parent_rows, clo, chi):
    """The loss terms of one level on its matched slots: name -> (values, shape index of each value).

    ``sd``: the structure decoder's output for the level's parents (``(n, K, ...)`` slots);
    ``pts`` ``(n, K, 26, 3)`` the slots' box points, ``gt_points`` the batch's true ones;
    ``child`` ``(nc,)`` the level's rows; ``cpos``, ``crank``, ``slot`` ``(nc,)`` each
    child's parent position, rank among its siblings and matched slot; ``parent_rows``
    ``(n,)`` the parents' rows; ``clo:chi`` the level's rows.
    """
    out = {}
    n, K = sd["exists"].shape
    shapes_c = batch.shape[child]
    target = torch.zeros_like(sd["exists"])
    target[cpos, slot] = 1.0
    out["exists"] = (F.binary_cross_entropy_with_logits(sd["exists"], target, reduction="none").sum(1),
                     batch.shape[parent_rows])  # fmt: skip
    logits = masked_labels(pick_slots(sd["labels"], cpos, slot), model.allowed[batch.label[parent_rows][cpos]])
    out["label"] = (F.cross_entropy(logits, batch.label[child], reduction="none"), shapes_c)
    leaf = batch.leaf[child].to(logits.dtype)
    leaf_logits = pick_slots(sd["leaf"], cpos, slot)
    out["leaf"] = (F.binary_cross_entropy_with_logits(leaf_logits, leaf, reduction="none"), shapes_c)
    own = pick_slots(pts, cpos, slot)  # (nc, 26, 3) the matched boxes
    out["box"] = (point_chamfer(own, gt_points[child]), shapes_c)
    if model.config.edges:
        e = level_edges(batch.edges, clo, chi)
        maps, known = batch.sym_maps, batch.sym_known
        sel = (batch.edges[:, 0] >= clo) & (batch.edges[:, 0] < chi)
        maps, known = maps[sel], known[sel]
        T = sd["edges"].shape[-1]
        gt = torch.zeros(n, K, K, T, dtype=own.dtype, device=own.device)
        a, b, t = e[:, 0], e[:, 1], e[:, 2]
        gt[cpos[a], crank[a], crank[b], t] = 1.0
        gt[cpos[a], crank[b], crank[a], t] = 1.0
        ii, jj = sibling_pairs(cpos, crank)
        pred = sd["edges"][cpos[ii], slot[ii], slot[jj]]
        out["edges"] = (F.binary_cross_entropy_with_logits(pred, gt[cpos[ii], crank[ii], crank[jj]],
                                                           reduction="none").sum(-1), shapes_c[ii])  # fmt: skip
        sym = known & (t > 0)
        if sym.any():
            pa = own[a[sym]] @ maps[sym][:, :, :3].transpose(1, 2) + maps[sym][:, None, :, 3]
            out["sym"] = (point_chamfer(pa, own[b[sym]]), shapes_c[a[sym]])
        adj = t == 0
        if adj.any():
            d2 = (own[a[adj]][:, :, None] - own[b[adj]][:, None]).pow(2).sum(-1)
            out["adj"] = (d2.flatten(1).min(dim=1).values, shapes_c[a[adj]])
    return out
