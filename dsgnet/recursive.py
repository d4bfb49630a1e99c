"""The per-shape reference path: DSG-Net's encode and teacher-forced decode, one node at a time.

This is how the authors' code (and StructureNet's) walks trees: Python recursion over
one shape, each parent's children as one small tensor. It uses the same blocks as
:class:`dsgnet.model.DSGNet` and exists to check the batched, level-by-level path
(the tests compare losses and gradients) and to measure what batching buys
(``benchmarks/bench_training.py``). It is not used for training.

It imports nothing from :mod:`dsgnet.model` or :mod:`dsgnet.losses`: the child matching
(:func:`child_cost`, :func:`match_slots`) is written here again from its definition, one
parent at a time, so that the test compares two implementations rather than one with itself.
"""

from collections import defaultdict

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch.nn import functional as F

from dsgnet.nn import act, box_points, kl_divergence, point_chamfer

#: The reconstruction terms of one decode (:data:`dsgnet.model.RECON_TERMS`; the test checks they agree).
TERMS = ("box", "exists", "label", "leaf", "edges", "sym", "adj", "geometry", "vertex")


def scale_grad(x, scale):
    """``x`` forward; its gradient times ``scale`` backward (``scale * x + (1 - scale) * stop_gradient(x)``)."""
    return x * scale + x.detach() * (1.0 - scale)


def allowed_logits(logits, allowed):
    """Label logits ``(..., n_labels)`` with the labels not allowed under the parent pushed to -1e4."""
    return torch.where(allowed, logits, torch.full_like(logits, -1e4))


def child_cost(model, sd, slot_points, child_points, child_labels, parent_label):
    """What giving each true child of one parent each decoded slot costs: ``(k, K)``.

    The paper's cost is the Chamfer distance between the slot's box and the child's
    (as point sets, 26 points a box). With ``config.match_scores`` = w the slot's own
    claim on the child adds ``w * (-log sigmoid(exists) - log p(child's label))``; with
    ``config.slot_prior`` = q, ``-q * log`` of the share of past matches of this (parent
    label, child label) that took the slot. Nothing here carries a gradient.

    Parameters
    ----------
    sd : dict                   the structure decoder's output for this parent (batch of 1)
    slot_points : (K, 26, 3)     the slots' decoded box points
    child_points : (k, 26, 3)    the true children's box points
    child_labels : (k,) long
    parent_label : int
    """
    cost = point_chamfer(slot_points.detach()[None], child_points[:, None])  # (k, K): every child with every slot
    w, q = model.config.match_scores, model.config.slot_prior
    if w:
        exists = sd["exists"][0].detach()
        log_p = torch.log_softmax(allowed_logits(sd["labels"][0].detach(), model.allowed[parent_label]), dim=-1)
        cost = cost + w * (-F.logsigmoid(exists)[None] - log_p[:, child_labels].T)
    if q:
        counts = model.slot_counts[parent_label][child_labels]  # (k, K)
        cost = cost - q * torch.log(counts / counts.sum(-1, keepdim=True))
    return cost


def match_slots(cost):
    """The slot of each true child: the one-to-one assignment of least total cost (Hungarian), ``(k,)`` long."""
    rows, cols = linear_sum_assignment(cost.detach().cpu().double().numpy())
    slot = np.empty(len(rows), dtype=np.int64)
    slot[rows] = cols
    return torch.as_tensor(slot, device=cost.device)


class ShapeTensors:
    """One :class:`~dsgnet.data.ShapeItem` as tensors, with its children lists."""

    def __init__(self, item, dtype=torch.float32, device="cpu"):
        self.item = item
        self.children = [[] for _ in range(item.n_nodes)]
        for i in range(1, item.n_nodes):
            self.children[item.parent[i]].append(i)
        self.features = torch.as_tensor(item.features, dtype=dtype, device=device)
        self.centers = torch.as_tensor(item.centers, dtype=dtype, device=device)
        self.vertices = None if item.vertices is None else torch.as_tensor(item.vertices, dtype=dtype, device=device)
        self.box = torch.as_tensor(item.box, dtype=dtype, device=device)
        self.maps = torch.as_tensor(item.sym_maps, dtype=dtype, device=device)
        self.label = torch.as_tensor(item.label, device=device)
        self.instance = torch.as_tensor(item.instance, device=device)
        self.device = device

    def sibling_edges(self, i):
        """Relations among node ``i``'s children: ``(E, 3)`` long (local a, local b, type), and their rows."""
        kids = self.children[i]
        local = {node: k for k, node in enumerate(kids)}
        rows = [r for r, (a, _b, _t) in enumerate(self.item.edges) if a in local]
        e = [(local[self.item.edges[r, 0]], local[self.item.edges[r, 1]], self.item.edges[r, 2]) for r in rows]
        return torch.as_tensor(np.array(e, dtype=np.int64).reshape(-1, 3), device=self.device), rows


def encode_shape(model, shape):
    """Root features ``(1, feat), (1, feat)`` of one shape, by recursion."""
    codes = model.label_codes(shape.label, shape.instance)
    features = model.normalize(shape.features)
    use_edges = model.config.edges

    def visit(i):
        s = act(model.struct_leaf(codes[i : i + 1]))
        if shape.item.leaf[i]:
            p = shape.item.part[i]
            h = model.part_encoder(features[p][:, None], shape.centers[p : p + 1],
                                   scale_grad(s, model.config.structure_grad_geometry))
            return s, model.part_sampler.mu(h)
        kids = [visit(k) for k in shape.children[i]]
        S, G = torch.cat([k[0] for k in kids]), torch.cat([k[1] for k in kids])
        edges, _ = shape.sibling_edges(i)
        edges = edges if use_edges else edges[:0]
        zero = torch.zeros(len(kids), dtype=torch.long, device=S.device)
        s = model.struct_encoder(S, zero, 1, edges, extra=codes[i : i + 1])
        return s, model.geom_encoder(G, zero, 1, edges)

    return visit(0)


def decode_shape(model, shape, z_s, z_g, vertex_mask=None):
    """Teacher-forced decode of one shape from codes ``(1, latent)``: dict name -> scalar."""
    terms = defaultdict(lambda: z_s.new_zeros(()))
    gt_points = box_points(shape.box)
    fs, fg = act(model.struct_root(z_s)), act(model.geom_root(z_g))
    terms["box"] = terms["box"] + point_chamfer(box_points(model.box_head(fg, fs)), gt_points[:1])[0]
    item = shape.item
    mask = np.ones(len(item.centers), dtype=bool) if vertex_mask is None else np.asarray(vertex_mask)
    features = model.normalize(shape.features)

    def visit(i, fs, fg):
        kids = shape.children[i]
        sd = model.struct_decoder(fs, use_edges=model.config.edges)
        gd = model.decode_geometry_slots(fg, sd, shape.label[i : i + 1])
        pts = box_points(model.box_head(gd["children"], sd["children"]))[0]  # (K, 26, 3)
        slot = match_slots(child_cost(model, sd, pts, gt_points[kids], shape.label[kids], int(shape.label[i])))
        target = torch.zeros_like(sd["exists"][0])
        target[slot] = 1.0
        terms["exists"] = terms["exists"] + F.binary_cross_entropy_with_logits(sd["exists"][0], target, reduction="sum")
        allowed = model.allowed[shape.label[i]]
        for k, node in enumerate(kids):
            logits = allowed_logits(sd["labels"][0, slot[k]], allowed)
            terms["label"] = terms["label"] + F.cross_entropy(logits[None], shape.label[node : node + 1])
            leaf = torch.tensor(float(item.leaf[node]), dtype=logits.dtype)
            terms["leaf"] = terms["leaf"] + F.binary_cross_entropy_with_logits(sd["leaf"][0, slot[k]], leaf)
            terms["box"] = terms["box"] + point_chamfer(pts[slot[k]], gt_points[node])
        if model.config.edges:
            _relation_terms(model, shape, i, sd, pts, slot, terms)
        for k, node in enumerate(kids):
            f_s, f_g = sd["children"][0, slot[k]][None], gd["children"][0, slot[k]][None]
            if item.leaf[node]:
                p = item.part[node]
                X, c = model.decode_leaf_geometry(f_g, f_s)
                err = (X[:, 0] - features[p]).pow(2).mean()
                terms["geometry"] = terms["geometry"] + err + (c[0] - shape.centers[p]).pow(2).sum()
                if shape.vertices is not None and mask[p]:
                    v = model.acap(model.denormalize(X.transpose(0, 1)), c)[0]
                    terms["vertex"] = terms["vertex"] + (v - shape.vertices[p]).pow(2).sum(-1).mean()
            else:
                visit(node, f_s, f_g)

    visit(0, fs, fg)
    return {name: terms[name] for name in TERMS}


def _relation_terms(model, shape, i, sd, pts, slot, terms):
    kids = shape.children[i]
    T = sd["edges"].shape[-1]
    edges, rows = shape.sibling_edges(i)
    gt = torch.zeros(len(kids), len(kids), T, dtype=pts.dtype)
    for a, b, t in edges.tolist():
        gt[a, b, t] = gt[b, a, t] = 1.0
    for a in range(len(kids)):
        for b in range(a + 1, len(kids)):
            pred = sd["edges"][0, slot[a], slot[b]]
            terms["edges"] = terms["edges"] + F.binary_cross_entropy_with_logits(pred, gt[a, b], reduction="sum")
    for (a, b, t), r in zip(edges.tolist(), rows):
        pa, pb = pts[slot[a]], pts[slot[b]]
        if t > 0 and shape.item.sym_known[r]:
            M = shape.maps[r]
            terms["sym"] = terms["sym"] + point_chamfer(pa @ M[:, :3].T + M[:, 3], pb)
        elif t == 0:
            terms["adj"] = terms["adj"] + (pa[:, None] - pb[None]).pow(2).sum(-1).min()


def part_terms(model, shape):
    """The part VAE's own terms of one shape, each part decoded from its code's mean."""
    codes = model.label_codes(shape.label, shape.instance)
    features = model.normalize(shape.features)
    terms = {"part_recon": 0.0, "kl_p": 0.0}
    for node in np.flatnonzero(shape.item.leaf):
        p = shape.item.part[node]
        s = act(model.struct_leaf(codes[node : node + 1]))
        h = model.part_encoder(features[p][:, None], shape.centers[p : p + 1],
                               scale_grad(s, model.config.structure_grad_geometry))
        _, mu, logvar = model.part_sampler(h)
        X, c = model.decode_leaf_geometry(mu, s)
        terms["part_recon"] = terms["part_recon"] + (X[:, 0] - features[p]).pow(2).mean() \
            + (c[0] - shape.centers[p]).pow(2).sum()  # fmt: skip
        terms["kl_p"] = terms["kl_p"] + kl_divergence(mu, logvar)[0]
    return terms


def shape_losses(model, items, vertex_masks=None, z=None):
    """The reference path over a batch: the weighted total and the per-shape terms.

    ``z``: optional list of ``(z_s, z_g)`` per shape (each ``(1, latent)``); by default the
    samplers' means, as the batched path decodes without noise.
    """
    w = model.config.weights
    per_shape = []
    for b, item in enumerate(items):
        shape = ShapeTensors(item, dtype=model.feature_mean.dtype)
        s_root, g_root = encode_shape(model, shape)
        _, mu_s, logvar_s = model.struct_sampler(s_root)
        _, mu_g, logvar_g = model.geom_sampler(g_root)
        z_s, z_g = (mu_s, mu_g) if z is None else z[b]
        terms = decode_shape(model, shape, z_s, z_g, None if vertex_masks is None else vertex_masks[b])
        terms["kl_s"] = kl_divergence(mu_s, logvar_s)[0]
        terms["kl_g"] = kl_divergence(mu_g, logvar_g)[0]
        if model.config.part_vae:
            terms.update(part_terms(model, shape))
        per_shape.append(terms)
    names = per_shape[0].keys()
    means = {name: torch.stack([t[name] for t in per_shape]).mean() for name in names}
    return {"loss": sum(w[name] * v for name, v in means.items()), "terms": means}
