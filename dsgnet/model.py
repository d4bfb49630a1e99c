"""DSG-Net: structure VAE + geometry VAE + conditional part VAE, with cycled disentanglement.

The paper's section 3, processed a whole batch at a time, level by level:

- **Encoding** (bottom-up). Each leaf's structure code is ``Enc_PS([label ; instance])``;
  its geometry code is ``Enc_PG([X ; c], f^S)``, conditioned on the structure code. A
  parent's codes come from its children by two rounds of message passing along the
  relations and max-pooling (``Enc_RvS`` with the parent's ``[label ; instance]``,
  ``Enc_RvG``). The roots go through two Gaussian samplers: ``z_s``, ``z_g``.
- **Decoding** (top-down, teacher-forced in training). ``Dec_RvS`` turns a parent's
  structure feature into 10 child slots with existence, label (restricted to the
  parent's allowed children), leaf and relation logits; ``Dec_RvG`` turns its geometry
  feature into 10 slots, told each slot's predicted existence and label, passing
  messages along the *predicted* relations. A box per
  slot, from both features, matches slots to the ground-truth children (Hungarian on box
  Chamfer plus each slot's existence and label scores: :func:`matching_cost`). Matched
  leaves decode their ACAP feature and centre with ``Dec_PG``, conditioned on the
  decoded structure feature.
- **Losses** (per shape, summed over its nodes; the batch loss is the mean over shapes):
  existence, label, leaf, relation logits, box Chamfer, StructureNet's symmetry and
  adjacency terms on the boxes, the normalised ACAP + centre error, a vertex error
  through the differentiable ACAP decode, the two KL terms, and the cycle: for pairs
  ``(A, B)`` the shape ``C = (S_A, G_B)`` is decoded along A's structure, re-encoded, its
  codes pulled to ``(S_A, G_B)``, and ``A' = (S_C, G_A)``, ``B' = (S_B, G_C)`` are
  reconstructed against A and B.

:mod:`dsgnet.recursive` walks the same blocks one node at a time, as the authors' code
does; the tests check that both give the same losses and gradients.
"""

from collections import defaultdict
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from dsgnet.data import EDGE_TYPES
from dsgnet.losses import (
    level_edges,
    level_losses,
    masked_labels,
    match_children,
    matching_cost,
    pick_slots,
    sibling_pairs,
)
from dsgnet.nn import (
    BoxHead,
    ChildDecoder,
    ChildEncoder,
    MeshPyramid,
    PartDecoder,
    PartEncoder,
    Sampler,
    WideLinear,
    act,
    box_points,
    kl_divergence,
    point_chamfer,
    unpooled_squared_error,
    world_size,
)
from dsgnet.nn.acap_decode import ACAPDecoder

#: Loss weights: StructureNet's for the structure terms, the paper's 100 for geometry, the
#: authors' 0.001 for KL.
LOSS_WEIGHTS = {
    "box": 20.0, "exists": 1.0, "label": 0.1, "leaf": 1.0, "edges": 1.0, "sym": 1.0, "adj": 1.0,
    "geometry": 100.0, "vertex": 100.0, "kl_s": 0.001, "kl_g": 0.001, "cycle_code": 1.0, "cycle_recon": 1.0,
    "part_recon": 100.0, "kl_p": 0.001,
}  # fmt: skip

#: The per-shape reconstruction terms (those a decode produces).
RECON_TERMS = ("box", "exists", "label", "leaf", "edges", "sym", "adj", "geometry", "vertex")
#: Those of them that score the parts' meshes.
GEOMETRY_TERMS = ("geometry", "vertex")

#: The conditional part VAE's own terms (the paper's Eq. 1), summed over a shape's parts.
PART_TERMS = ("part_recon", "kl_p")


@dataclass
class Config:
    """Network sizes and switches (stored in checkpoints)."""

    feat: int = 128
    hidden: int = 128
    latent: int = 128
    part_hidden: int = 256
    part_channels: tuple = (8, 8)  # mesh convolution widths: on the template, on the half-size cube
    # child slots per parent; dsgnet train takes the shards' max_children (each slot widens the
    # child decoders' output layers: docs/dsgnet.md, "Child slots")
    max_children: int = 10
    iterations: int = 2
    edges: bool = True  # False: the paper's "without edges" ablation (no relations anywhere)
    cycle: bool = True  # False: the "without cycle disentanglement" ablation
    part_vae: bool = True  # the part VAE's own reconstruction and KL terms (Eq. 1); False: the code only
    latent_norm: bool = True  # batch-normalised code means (dsgnet.nn.LatentNorm)
    # Scale of the gradient the geometry terms send into the structure features through the
    # part VAE's condition (0: none); see docs/dsgnet.md, "Codes that tell shapes apart".
    structure_grad_geometry: float = 0.0
    # Dec_RvG's slots are told the structure decoder's existence and label of each slot (the
    # paper, section 3.3), so a geometry code read along another structure gives each slot
    # the geometry of its part, not of whatever that code kept in the slot (docs/dsgnet.md,
    # "Slot labels for the geometry decoder")
    slot_labels: bool = True
    # Weight of the slots' existence and label scores in the Hungarian matching (0: boxes
    # only, StructureNet's); see matching_cost
    match_scores: float = 1.0
    # Weight of a label's slot history in the matching: -log of how often children of that
    # label under that parent label took each slot so far (0: off). It makes a label keep
    # its slots across structures, so a geometry code's slot k holds the same kind of part
    # in every shape (docs/dsgnet.md, "Slot layout across structures")
    slot_prior: float = 1.0
    weights: dict = field(default_factory=lambda: dict(LOSS_WEIGHTS))

    def to_json(self):
        d = asdict(self)
        d["part_channels"] = list(self.part_channels)
        return d

    @classmethod
    def from_json(cls, d):
        d = dict(d)
        d["part_channels"] = tuple(d["part_channels"])
        d.setdefault("slot_labels", False)  # checkpoints written before the switches had none
        d.setdefault("slot_prior", 0.0)
        return cls(**d)


class DSGNet(nn.Module):
    """The whole network.

    Parameters
    ----------
    n_labels : int
    allowed : (n_labels, n_labels) bool   allowed[p, c]: label c may be a child of p
    config : Config
    feature_mean, feature_std : (9,) float  per-channel ACAP normalisation (from the training set)
    leaf_kind : (n_labels,) bool or None  labels the semantics mark as leaves (decoding ends
      their branch); default: the labels that may have no children
    """

    def __init__(self, n_labels, allowed, config=None, feature_mean=None, feature_std=None, leaf_kind=None):
        super().__init__()
        self.config = c = config or Config()
        K = c.max_children
        self.n_labels = n_labels
        self.register_buffer("allowed", torch.as_tensor(np.asarray(allowed), dtype=torch.bool))
        leaf_kind = ~np.asarray(allowed).any(axis=1) if leaf_kind is None else np.asarray(leaf_kind)
        # not persistent: it follows from the vocabulary, which every checkpoint is loaded with
        self.register_buffer("leaf_kind", torch.as_tensor(leaf_kind, dtype=torch.bool), persistent=False)
        mean = np.zeros(9) if feature_mean is None else np.asarray(feature_mean)
        std = np.ones(9) if feature_std is None else np.asarray(feature_std)
        self.register_buffer("feature_mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("feature_std", torch.as_tensor(std, dtype=torch.float32))
        if c.slot_prior:
            # slot_counts[p, l, k]: matches of a child labelled l under a parent labelled p
            # to slot k, plus one (trained state, as batch-norm statistics: in checkpoints)
            self.register_buffer("slot_counts", torch.ones(n_labels, n_labels, K))
        self._pending_slots = None  # this process's additions not yet shared (sync_slot_counts)
        pyramid = self.pyramid = MeshPyramid()
        self.struct_leaf = nn.Linear(n_labels + K, c.feat)
        self.struct_encoder = ChildEncoder(c.feat, c.hidden, n_labels + K, c.iterations, len(EDGE_TYPES))
        self.geom_encoder = ChildEncoder(c.feat, c.hidden, 0, c.iterations, len(EDGE_TYPES))
        self.part_encoder = PartEncoder(pyramid, c.feat, c.feat, c.part_channels, c.part_hidden)
        self.part_decoder = PartDecoder(pyramid, c.feat, c.feat, c.part_channels, c.part_hidden)
        self.part_sampler = Sampler(c.feat, c.feat)  # the part code is the leaf's geometry feature
        self.struct_sampler = Sampler(c.feat, c.latent, normalize=c.latent_norm)
        self.geom_sampler = Sampler(c.feat, c.latent, normalize=c.latent_norm)
        self.struct_root = nn.Linear(c.latent, c.feat)
        self.geom_root = nn.Linear(c.latent, c.feat)
        self.struct_decoder = ChildDecoder(c.feat, c.hidden, K, c.iterations, len(EDGE_TYPES), n_labels)
        slot_context = n_labels + 1 if c.slot_labels else 0
        self.geom_decoder = ChildDecoder(c.feat, c.hidden, K, c.iterations, len(EDGE_TYPES), context=slot_context)
        self.box_head = BoxHead(c.feat, c.hidden)
        self.acap = ACAPDecoder()

    # -- features ---------------------------------------------------------------------

    def normalize(self, features):
        return (features - self.feature_mean) / self.feature_std

    def part_features(self, batch):
        """The batch's ACAP features normalised and vertex-major: ``(P, V, 9) -> (V, P, 9)``.

        The layout of the part VAE (see :class:`~dsgnet.nn.VertexOperator`), made
        in one pass: ``x / std - mean / std`` written straight into the transposed layout.
        """
        x = batch.features.transpose(0, 1)
        out = torch.empty(x.shape, dtype=x.dtype, device=x.device)
        scale = 1.0 / self.feature_std
        return torch.addcmul(-self.feature_mean * scale, x, scale, out=out)

    def part_targets(self, batch):
        """The batch's :meth:`part_features` as the part VAE's losses and Enc_PG read them
        (:class:`~dsgnet.nn.PartTargets`, at the coarse vertices)."""
        return self.pyramid.targets(self.part_features(batch))

    def denormalize(self, features):
        return features * self.feature_std + self.feature_mean

    def label_codes(self, labels, instance):
        """``[label one-hot ; instance one-hot]``: ``(n,), (n,) -> (n, n_labels + K)``."""
        K = self.config.max_children
        dtype = self.feature_mean.dtype
        return torch.cat([F.one_hot(labels, self.n_labels).to(dtype),
                          F.one_hot(instance.clamp(max=K - 1), K).to(dtype)], dim=-1)  # fmt: skip

    # -- encoding ---------------------------------------------------------------------

    def encode_parts(self, batch, codes, features, centers, pooled=False):
        """Enc_PG of every part in one call (a leaf's condition is its own leaf code, known up front).

        ``pooled``: ``features`` are the pooled ones :meth:`decode_leaf_geometry` gives with ``pooled``.
        Returns the condition ``(P, feat)`` and the encoder's output ``(P, feat)``, which
        :attr:`part_sampler` turns into the part code.
        """
        cond = act(self.struct_leaf(codes[_part_nodes(batch)]))
        return cond, self.part_encoder(features, centers, scale_grad(cond, self.config.structure_grad_geometry),
                                       pooled=pooled)  # fmt: skip

    def encode(self, batch, codes=None, edges=None, part_geometry=None):
        """Root features ``(B, feat), (B, feat)`` (structure, geometry) of a batch's trees.

        ``codes`` (N, n_labels + K) and ``edges`` (E, 3) replace the batch's own, and
        ``part_geometry`` (P, feat) the leaves' geometry features (the part codes' means)
        made from its parts (the cycle re-encodes decoded shapes).
        """
        codes = self.label_codes(batch.label, batch.instance) if codes is None else codes
        edges = batch.edges if edges is None else edges
        if not self.config.edges:
            edges = edges[:0]
        if part_geometry is None:
            encoded = self.encode_parts(batch, codes, self.part_features(batch), batch.centers)[1]
            part_geometry = self.part_sampler.mu(encoded)
        s_next = g_next = None
        for d in reversed(range(batch.depth)):
            lo, hi = batch.levels[d]
            s = act(self.struct_leaf(codes[lo:hi]))
            g = s.new_zeros(hi - lo, self.config.feat)
            leaves = torch.nonzero(batch.leaf[lo:hi])[:, 0]
            if len(leaves):
                g = g.index_put((leaves,), part_geometry[batch.part[lo + leaves]])
            if d + 1 < batch.depth:
                clo, chi = batch.levels[d + 1]
                parent = batch.parent[clo:chi] - lo
                relations = level_edges(edges, clo, chi)
                inner = torch.nonzero(~batch.leaf[lo:hi])[:, 0]
                s_in = self.struct_encoder(s_next, parent, hi - lo, relations, extra=codes[lo:hi])
                g_in = self.geom_encoder(g_next, parent, hi - lo, relations)
                s = s.index_put((inner,), s_in[inner])
                g = g.index_put((inner,), g_in[inner])
            s_next, g_next = s, g
        return s_next, g_next

    # -- teacher-forced decoding --------------------------------------------------------

    def decode(self, batch, z_s, z_g, targets=None):
        """Decode codes ``(B, latent)`` along the batch's trees; the reconstruction losses.

        ``targets``: the batch's :meth:`part_targets`, if already made.

        Returns
        -------
        terms : dict of str -> (B,) float   per-shape sums of :data:`RECON_TERMS`
        trace : list of dict                per level, what the cycle reuses
        """
        B = batch.n_shapes
        terms = defaultdict(lambda: z_s.new_zeros(B))

        def add(name, values, shapes):
            terms[name] = terms[name].index_add(0, shapes, values)

        gt_points = box_points(batch.box)
        fs, fg = act(self.struct_root(z_s)), act(self.geom_root(z_g))
        root_box = self.box_head(fg, fs)
        add("box", point_chamfer(box_points(root_box), gt_points[batch.roots]), batch.shape[batch.roots])
        trace, leaf_inputs = [], []
        targets = self.part_targets(batch) if targets is None else targets
        for d in range(batch.depth - 1):
            lo, hi = batch.levels[d]
            clo, chi = batch.levels[d + 1]
            inner = torch.nonzero(~batch.leaf[lo:hi])[:, 0]
            pos_of = torch.full((hi - lo,), -1, dtype=torch.long, device=inner.device)
            pos_of[inner] = torch.arange(len(inner), device=inner.device)
            child = torch.arange(clo, chi, device=inner.device)
            cpos = pos_of[batch.parent[child] - lo]
            crank = batch.rank[child]
            parent_rows = lo + inner
            sd = self.struct_decoder(fs[inner], use_edges=self.config.edges)
            gd = self.decode_geometry_slots(fg[inner], sd, batch.label[lo + inner])
            pts = box_points(self.box_head(gd["children"], sd["children"]))  # (n, K, 26, 3)
            cost = matching_cost(self, sd, pts, gt_points[child], batch.label[child], batch.label[parent_rows], cpos)
            slot = match_children(cost, cpos)
            if self.config.slot_prior and self.training:
                self.count_slots(batch.label[parent_rows][cpos], batch.label[child], slot)
            level = level_losses(self, batch, sd, pts, gt_points, child, cpos, crank, slot, parent_rows, clo, chi)
            leaf_inputs.append(_leaf_inputs(batch, gd, sd, child, cpos, slot))  # decoded once per batch, below
            for name, (values, shapes) in level.items():
                add(name, values, shapes)
            trace.append({"inner": inner, "cpos": cpos, "slot": slot, "sd": sd, "clo": clo, "chi": chi})
            fs, fg = pick_slots(sd["children"], cpos, slot), pick_slots(gd["children"], cpos, slot)
        # every leaf's geometry in one Dec_PG call, in part order: it lines up with the batch's features
        a, c = self.decode_leaf_geometry(*_in_part_order(leaf_inputs), output="coarse")
        shapes = batch.shape[_part_nodes(batch)]
        sel = torch.nonzero(batch.vertex_mask)[:, 0]
        if batch.vertices is None:
            sel = sel[:0]
        error, a_sel = unpooled_squared_error(a, targets, self.pyramid, sel)  # a_sel: the vertex loss's parts
        add("geometry", error + (c - batch.centers).pow(2).sum(-1), shapes)
        if len(sel):  # one differentiable ACAP decode for the whole batch
            X_sel = self.pyramid.unpool(a_sel)
            v = self.acap(self.denormalize(X_sel.transpose(0, 1)), c[sel])
            add("vertex", (v - batch.vertices[sel]).pow(2).sum(-1).mean(-1), shapes[sel])
        return {name: terms[name] for name in RECON_TERMS}, trace

    @torch.no_grad()
    def count_slots(self, parent_labels, labels, slot):
        """Add matched children ``(nc,)`` (their parents' labels, their labels, their slots)
        to :attr:`slot_counts`. In a distributed run the additions are also kept until
        :meth:`sync_slot_counts`, which gives every process the whole batch's."""
        added = torch.zeros_like(self.slot_counts).index_put_(
            (parent_labels, labels, slot), torch.ones_like(slot, dtype=self.slot_counts.dtype), accumulate=True)
        self.slot_counts += added
        if world_size() > 1:
            self._pending_slots = added if self._pending_slots is None else self._pending_slots + added

    @torch.no_grad()
    def sync_slot_counts(self):
        """Every process's slot counts since the last call, added on every process (a
        collective: all processes call it once a step, whatever their batches' depths)."""
        if not self.config.slot_prior:
            return
        mine = torch.zeros_like(self.slot_counts) if self._pending_slots is None else self._pending_slots
        everyone = mine.clone()
        torch.distributed.all_reduce(everyone)
        self.slot_counts += everyone - mine
        self._pending_slots = None

    def decode_geometry_slots(self, fg, sd, parent_labels):
        """Dec_RvG of parents' geometry features ``(n, feat)``, given what the structure
        decoder ``sd`` made of the same parents (labels ``(n,)``): their predicted relations
        and, with ``config.slot_labels``, each slot's existence and allowed-label
        probabilities (detached: the geometry terms do not train the structure's logits)."""
        context = None
        if self.config.slot_labels:
            allowed = self.allowed[parent_labels][:, None]  # (n, 1, n_labels)
            labels = torch.softmax(masked_labels(sd["labels"], allowed), dim=-1)
            context = torch.cat([torch.sigmoid(sd["exists"])[..., None], labels], dim=-1).detach()
        return self.geom_decoder(fg, edges=sd["edge_list"], context=context)

    def decode_leaf_geometry(self, geometry, structure, output="vertices"):
        """Dec_PG: ``(n, feat), (n, feat) -> (V, n, 9)`` normalised vertex-major features, ``(n, 3)`` centres.

        ``output`` (:class:`~dsgnet.nn.PartDecoder`): ``"pooled"``, the features as
        Enc_PG's first layer pools them, ``(2 Vc, n, 9)``, for re-encoding without the full
        resolution; ``"coarse"``, ``a`` ``(2 Vc, n, 9)`` with ``X = pyramid.unpool a``, for the losses.
        """
        return self.part_decoder(geometry, scale_grad(structure, self.config.structure_grad_geometry), output=output)

    # -- decoding without ground truth ---------------------------------------------------

    @torch.no_grad()
    def decode_trees(self, z_s, z_g, root_label=0, max_depth=6, max_parts=64):
        """Decode codes ``(B, latent)`` into new trees (inference: no teacher forcing).

        A slot is a child when its existence logit is positive; its label is the best
        allowed one; it is a leaf when its label is a leaf kind of the semantics, when
        its leaf logit is positive, when it has no existing children, or at
        ``max_depth``; once a shape has ``max_parts`` leaves, no more children are added
        (an untrained model would grow trees without end). Leaves decode their ACAP
        feature and centre with Dec_PG; relations are the positive relation logits among
        existing siblings.

        Returns
        -------
        list of dict, one per shape: ``root`` (nested nodes ``{label, box (12,),
        children, edges [(a, b, type)], part}``, ``part`` the leaf's row or None),
        ``features (P, V, 9)`` and ``centers (P, 3)`` (float32 numpy, denormalised).
        """
        shapes = []
        for b in range(len(z_s)):
            fs, fg = act(self.struct_root(z_s[b : b + 1])), act(self.geom_root(z_g[b : b + 1]))
            parts = []  # (geometry, structure) features of the leaves, decoded in one call
            root = self._decode_node(fs, fg, root_label, 0, (max_depth, max_parts), parts)
            X, c = self.decode_leaf_geometry(torch.cat([p[0] for p in parts]), torch.cat([p[1] for p in parts]))
            features = self.denormalize(X.transpose(0, 1)).cpu().numpy()
            shapes.append({"root": root, "features": features, "centers": c.cpu().numpy()})
        return shapes

    def _decode_node(self, fs, fg, label, depth, limits, parts, leaf=False):
        max_depth, max_parts = limits
        node = {"label": int(label), "box": self.box_head(fg, fs)[0].cpu().numpy(), "children": [], "edges": [],
                "part": None}  # fmt: skip
        if not leaf and depth < max_depth and len(parts) < max_parts:
            sd = self.struct_decoder(fs, use_edges=self.config.edges)
            gd = self.decode_geometry_slots(fg, sd, torch.tensor([label], device=fg.device))
            alive = torch.nonzero(sd["exists"][0] > 0)[:, 0].tolist()
            labels = masked_labels(sd["labels"][0], self.allowed[label]).argmax(-1)
            for k in alive:
                if len(parts) >= max_parts:  # the remaining slots are dropped
                    break
                is_leaf = bool(self.leaf_kind[labels[k]] or sd["leaf"][0, k] > 0) or depth + 1 >= max_depth
                node["children"].append(self._decode_node(sd["children"][:, k], gd["children"][:, k], int(labels[k]),
                                                          depth + 1, limits, parts, is_leaf))  # fmt: skip
            alive = alive[: len(node["children"])]
            if self.config.edges:
                for a in range(len(alive)):
                    for b in range(a + 1, len(alive)):
                        for t in torch.nonzero(sd["edges"][0, alive[a], alive[b]] > 0)[:, 0].tolist():
                            node["edges"].append((a, b, t))
        if not node["children"]:
            node["edges"] = []
            node["part"] = len(parts)
            parts.append((fg, fs))
        return node

    @torch.no_grad()
    def encode_means(self, batch):
        """The codes' means ``(B, latent), (B, latent)`` (structure, geometry) of a batch's shapes."""
        (mu_s, _), (mu_g, _) = self.encode_posteriors(batch)
        return mu_s, mu_g

    def encode_posteriors(self, batch):
        """The codes' posteriors of a batch's shapes: ``(mu_s, logvar_s), (mu_g, logvar_g)``,
        each ``(B, latent)``."""
        s_root, g_root = self.encode(batch)
        return tuple((sampler.mean(root), sampler.logvar(root))
                     for sampler, root in ((self.struct_sampler, s_root), (self.geom_sampler, g_root)))  # fmt: skip

    def set_low_precision(self, enabled):
        """Training products of the part VAE's widest layers in bfloat16 (:class:`~dsgnet.nn.WideLinear`)."""
        for module in self.modules():
            if isinstance(module, WideLinear):
                module.low_precision = bool(enabled)

    @torch.no_grad()
    def calibrate_latent_norm(self, batches):
        """Set the samplers' :class:`~dsgnet.nn.LatentNorm` statistics to the exact
        moments of the code means over ``batches`` (TreeBatch iterable), as precise BN does.

        Training keeps running averages, which trail the weights: on an overfit run the
        codes they normalise decoded 8 of 12 trees exactly, the exact moments 10 of 12
        (docs/dsgnet.md, "Codes that tell shapes apart").
        """
        samplers = (self.struct_sampler, self.geom_sampler)
        if all(s.norm is None for s in samplers):
            return
        means = ([], [])
        for batch in batches:
            for rows, sampler, root in zip(means, samplers, self.encode(batch)):
                rows.append(sampler.mu(root))
        for sampler, rows in zip(samplers, means):
            if sampler.norm is not None and rows:
                sampler.norm.set_statistics(torch.cat(rows))

    # -- the cycle ---------------------------------------------------------------------

    def decode_geometry_along(self, batch, trace, z_g):
        """Leaf geometry decoded from ``z_g`` along the structure a decode traced.

        Returns the batch's leaves' features pooled for Enc_PG ``(2 Vc, P, 9)`` (the cycle
        only re-encodes them; :meth:`decode_leaf_geometry`) and centres ``(P, 3)``.
        """
        fg = act(self.geom_root(z_g))
        leaf_inputs = []
        for (lo, _hi), tr in zip(batch.levels, trace):
            sd, cpos, slot = tr["sd"], tr["cpos"], tr["slot"]
            gd = self.decode_geometry_slots(fg[tr["inner"]], sd, batch.label[lo + tr["inner"]])
            child = torch.arange(tr["clo"], tr["chi"], device=cpos.device)
            leaf_inputs.append(_leaf_inputs(batch, gd, sd, child, cpos, slot))
            fg = pick_slots(gd["children"], cpos, slot)
        return self.decode_leaf_geometry(*_in_part_order(leaf_inputs), output="pooled")

    def traced_structure(self, batch, trace):
        """Soft label codes ``(N, n_labels + K)`` and predicted relations ``(E, 3)`` of a traced decode.

        Labels are the softmax of the (allowed) label logits, so the re-encoded structure
        code is differentiable; instance ids and the root's label are the batch's.
        """
        codes = [self.label_codes(batch.label[: batch.levels[0][1]], batch.instance[: batch.levels[0][1]])]
        K = self.config.max_children
        edges = []
        for tr in trace:
            sd, cpos, slot, clo, chi = tr["sd"], tr["cpos"], tr["slot"], tr["clo"], tr["chi"]
            child = torch.arange(clo, chi, device=cpos.device)
            parent_label = batch.label[batch.parent[child]]
            logits = masked_labels(pick_slots(sd["labels"], cpos, slot), self.allowed[parent_label])
            inst = F.one_hot(batch.instance[child].clamp(max=K - 1), K).to(logits.dtype)
            codes.append(torch.cat([torch.softmax(logits, dim=-1), inst], dim=-1))
            ii, jj = sibling_pairs(cpos, batch.rank[child])
            on = sd["edges"][cpos[ii], slot[ii], slot[jj]].detach() > 0  # (pairs, T)
            k, t = torch.nonzero(on, as_tuple=True)
            edges.append(torch.stack([child[ii[k]], child[jj[k]], t], dim=1))
        flat = torch.cat(edges) if edges else batch.edges[:0]
        return torch.cat(codes), flat

    # -- the loss ----------------------------------------------------------------------

    def forward(self, batch, pair_batch=None, noise=None, part_noise=None, parts_only=False):
        """Per-shape loss terms and the weighted total.

        Parameters
        ----------
        batch : TreeBatch
        pair_batch : TreeBatch or None
          The cycle's targets: ``batch``'s shapes followed by the same shapes rolled by
          one (``B_i = A_{i+1}``). None (or ``config.cycle`` off) skips the cycle.
        noise : (B, 2, latent) float or None
          Standard normal samples for ``z_s`` and ``z_g``; None decodes the means. The
          trainer draws them per shape and step, so they do not depend on how a batch
          is split over processes.
        part_noise : (P, feat) float or None
          The same for the part codes (the batch's parts in order).
        parts_only : bool
          Only the part VAE's terms (the first stage of cascaded training).

        Returns
        -------
        dict: ``loss`` (scalar), ``terms`` (name -> scalar batch mean), ``shape_terms``
        (name -> (B,) per shape, detached).
        """
        w = self.config.weights
        targets = self.part_targets(batch)
        codes = self.label_codes(batch.label, batch.instance)
        cond, h = self.encode_parts(batch, codes, targets.pooled, batch.centers, pooled=True)
        z_p, mu_p, logvar_p = self.part_sampler(h, part_noise)
        terms = {}
        if self.config.part_vae or parts_only:
            terms.update(self.part_terms(batch, targets, cond, z_p, mu_p, logvar_p))
        if not parts_only:
            s_root, g_root = self.encode(batch, codes=codes, part_geometry=mu_p)
            z_s, mu_s, logvar_s = self.struct_sampler(s_root, None if noise is None else noise[:, 0])
            z_g, mu_g, logvar_g = self.geom_sampler(g_root, None if noise is None else noise[:, 1])
            recon, trace = self.decode(batch, z_s, z_g, targets)
            terms.update(recon)
            terms["kl_s"] = kl_divergence(mu_s, logvar_s)
            terms["kl_g"] = kl_divergence(mu_g, logvar_g)
            if self.config.cycle and pair_batch is not None and batch.n_shapes > 1:
                terms.update(self.cycle_terms(batch, pair_batch, trace, z_s, z_g, mu_s, mu_g, targets))
        means = {name: value.mean() for name, value in terms.items()}
        loss = sum(w[name] * value for name, value in means.items())
        return {"loss": loss, "terms": means, "shape_terms": {k: v.detach() for k, v in terms.items()}}

    def part_terms(self, batch, targets, cond, z_p, mu_p, logvar_p):
        """The part VAE's own terms (Eq. 1), per shape ``(B,)``: each part decoded from its
        own code, and the codes' KL."""
        a, c = self.decode_leaf_geometry(z_p, cond, output="coarse")
        shapes = batch.shape[_part_nodes(batch)]
        error = unpooled_squared_error(a, targets, self.pyramid)[0]
        per_part = {"part_recon": error + (c - batch.centers).pow(2).sum(-1),
                    "kl_p": kl_divergence(mu_p, logvar_p)}  # fmt: skip
        return {k: z_p.new_zeros(batch.n_shapes).index_add(0, shapes, v) for k, v in per_part.items()}

    def cycle_terms(self, batch, pair_batch, trace, z_s, z_g, mu_s, mu_g, targets=None):
        """The Cycled Disentanglement terms ``cycle_code`` and ``cycle_recon``, per shape ``(B,)``.

        ``targets``: the batch's :meth:`part_targets`, if already made (the pair batch's
        are the same parts', reordered: :func:`_pair_parts`).
        """
        B = batch.n_shapes
        targets = self.part_targets(batch) if targets is None else targets
        pair_targets = targets.select(_pair_parts(batch, pair_batch))
        perm = torch.roll(torch.arange(B, device=z_s.device), -1)
        pooled_c, c_c = self.decode_geometry_along(batch, trace, z_g[perm])
        codes_c, edges_c = self.traced_structure(batch, trace)
        geometry_c = self.part_sampler.mu(self.encode_parts(batch, codes_c, pooled_c, c_c, pooled=True)[1])
        s_root, g_root = self.encode(batch, codes=codes_c, edges=edges_c, part_geometry=geometry_c)
        s_c = self.struct_sampler.mean(s_root, reuse_batch_stats=True)
        g_c = self.geom_sampler.mean(g_root, reuse_batch_stats=True)
        code = (s_c - mu_s.detach()).pow(2).sum(-1) + (g_c - mu_g[perm].detach()).pow(2).sum(-1)
        pair_terms, _ = self.decode(pair_batch, torch.cat([s_c, z_s[perm]]), torch.cat([z_g, g_c]), pair_targets)
        w = self.config.weights
        # B' = (S_B, G_C) is scored in full. A' = (S_C, G_A) only on its geometry: its tree comes
        # from S_C, which is not yet S_A, and fitting the structure decoder to it blurred A's
        # tree (docs/dsgnet.md, "The cycle's reconstructions")
        b_recon = sum(w[name] * pair_terms[name][B:] for name in RECON_TERMS)
        a_recon = sum(w[name] * pair_terms[name][:B] for name in GEOMETRY_TERMS)
        return {"cycle_code": code, "cycle_recon": 0.5 * (a_recon + b_recon)}


# -- helpers shared with the reference path -------------------------------------------------


def scale_grad(x, scale):
    """``x`` in the forward pass; its gradient times ``scale`` in the backward pass."""
    if scale == 1.0:
        return x
    return x.detach() if scale == 0.0 else x * scale + x.detach() * (1.0 - scale)


def _leaf_inputs(batch, gd, sd, child, cpos, slot):
    """The level's leaves for Dec_PG: geometry and structure features ``(l, feat)``, part rows ``(l,)``."""
    leaves = torch.nonzero(batch.leaf[child])[:, 0]
    g = pick_slots(gd["children"], cpos[leaves], slot[leaves])
    return g, pick_slots(sd["children"], cpos[leaves], slot[leaves]), batch.part[child[leaves]]


def _in_part_order(leaf_inputs):
    """Concatenate per-level :func:`_leaf_inputs` and sort them by part: ``(P, feat), (P, feat)``.

    Every part is a leaf of exactly one level, so the part rows are a permutation of 0..P-1.
    """
    g, s, parts = (torch.cat(x) for x in zip(*leaf_inputs))
    rows = torch.empty_like(parts)
    rows[parts] = torch.arange(len(parts), device=parts.device)
    return g.index_select(0, rows), s.index_select(0, rows)


def _pair_parts(batch, pair_batch):
    """``(2 P,)`` long: the part of ``batch`` behind each part of the cycle's ``pair_batch``
    (its shapes, then the same rolled by one: parts are numbered shape by shape)."""
    P = len(batch.centers)
    if len(pair_batch.centers) != 2 * P:
        raise ValueError(f"the cycle's pair batch has {len(pair_batch.centers)} parts, not twice the batch's {P}")
    first = int((batch.shape[_part_nodes(batch)] == 0).sum())
    parts = torch.arange(P, device=batch.centers.device)
    return torch.cat([parts, parts.roll(-first)])


def _part_nodes(batch):
    """``(P,)`` long: the node row of each part (parts and leaves are one to one)."""
    leaves = torch.nonzero(batch.leaf)[:, 0]
    nodes = torch.empty_like(leaves)
    nodes[batch.part[leaves]] = leaves
    return nodes
