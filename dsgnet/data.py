"""Shards -> training trees -> level-by-level batches.

A shape from the shards becomes a :class:`ShapeItem`: flat numpy arrays over its nodes
(parent, depth, semantic index, instance id, leaf flag, box) and its relation edges, plus
the ACAP features, centres and registered vertices of its leaves.

:func:`collate` merges items into a :class:`TreeBatch` whose nodes are sorted by depth,
then shape, then DFS order, so that all nodes of one depth across the whole batch are
one contiguous range of rows, and the children of the depth-``d`` nodes are exactly the
depth-``d+1`` range. The model then processes a batch level by level: one set of tensor
operations per depth instead of one per node.

No model code lives here; only index bookkeeping and the checks that must fail before
training starts (another template, an empty split, a parent with more children than the
model has child slots, labels outside the semantics).

The label set and the child slots come from the shard set: the label set its manifest
stores (``ShardSet.label_set``; the shipped one it names in older sets) and its
``max_children`` (10 in older sets).
"""

from dataclasses import dataclass

import numpy as np
import torch

from acapkit.errors import InputError
from acapkit.geometry.template import get_template
from acapkit.parts.relations import apply_symmetry
from acapkit.parts.tree import MAX_CHILDREN
from acapkit.shards import open_shards

#: Relation types in the order of the model's edge channels.
EDGE_TYPES = ("ADJ", "ROT_SYM", "TRANS_SYM", "REF_SYM")
SYMMETRIES = EDGE_TYPES[1:]


@dataclass
class Vocabulary:
    """A category's labels as contiguous class indices, with who may be whose child and
    how many children a parent may have.

    Attributes
    ----------
    labels : list of str          full labels; index = class
    index : dict of str -> int
    allowed : (n, n) bool         allowed[p, c]: label c may be a child of label p
    leaf_kind : (n,) bool         the semantics mark the label as a leaf
    max_children : int            the model's child slots: :func:`shape_item` refuses more
    """

    labels: list
    index: dict
    allowed: np.ndarray
    leaf_kind: np.ndarray
    max_children: int = MAX_CHILDREN

    @classmethod
    def from_semantics(cls, semantics, max_children=MAX_CHILDREN):
        """The vocabulary of a :class:`~acapkit.parts.semantics.Semantics`, ``max_children`` slots a parent."""
        labels = sorted(semantics.ids, key=semantics.ids.get)
        index = {label: i for i, label in enumerate(labels)}
        allowed = np.zeros((len(labels), len(labels)), dtype=bool)
        for label, i in index.items():
            parent = label.rpartition("/")[0]
            if parent in index:
                allowed[index[parent], i] = True
        leaf_kind = np.array([semantics.is_leaf(label) for label in labels])
        return cls(labels, index, allowed, leaf_kind, int(max_children))

    def __len__(self):
        return len(self.labels)


@dataclass
class ShapeItem:
    """One shape as flat arrays (N nodes in DFS pre-order, P leaves, E relations).

    Attributes
    ----------
    shape_id : str
    parent : (N,) int          parent node, -1 for the root
    depth : (N,) int
    rank : (N,) int            position among its siblings (0 for the root)
    label : (N,) int           class index in the vocabulary
    instance : (N,) int        index among the siblings with the same label
    leaf : (N,) bool
    box : (N, 12) float        StructureNet boxes
    part : (N,) int            row of the leaf's part arrays, -1 for inner nodes
    edges : (E, 3) int         (node a, node b, type index), a and b siblings
    sym_maps : (E, 3, 4) float affine map taking a onto b (x -> M x + t); zero for ADJ
      and for symmetries stored without parameters
    sym_known : (E,) bool
    features : (P, V, 9) float32, centers : (P, 3) float, vertices : (P, V, 3) float32
    """

    shape_id: str
    parent: np.ndarray
    depth: np.ndarray
    rank: np.ndarray
    label: np.ndarray
    instance: np.ndarray
    leaf: np.ndarray
    box: np.ndarray
    part: np.ndarray
    edges: np.ndarray
    sym_maps: np.ndarray
    sym_known: np.ndarray
    features: np.ndarray
    centers: np.ndarray
    vertices: np.ndarray

    @property
    def n_nodes(self):
        return len(self.parent)


def symmetry_map(kind, params):
    """``(3, 4)``: the affine map ``x -> M x + t`` of a symmetry, as ``[M | t]``."""
    basis = np.vstack([np.zeros(3), np.eye(3)])
    image = apply_symmetry(kind, params, basis)
    return np.hstack([(image[1:] - image[0]).T, image[0][:, None]])


def shape_item(rec, vocab, max_children=None):
    """A :class:`ShapeItem` from a shard record; raises InputError naming the shape.

    ``max_children`` defaults to the vocabulary's (the model's child slots).
    """
    source = f"shape {rec.shape_id}"
    max_children = vocab.max_children if max_children is None else max_children
    rows = []  # (node json, parent row, depth, rank, full label)

    def visit(node, parent, depth, rank, path):
        label = f"{path}/{node['label']}" if path else node["label"]
        row = len(rows)
        rows.append((node, parent, depth, rank, label))
        children = node.get("children") or []
        if len(children) > max_children:
            raise InputError(source, f"{label} has {len(children)} children; the model takes at most {max_children}")
        for k, child in enumerate(children):
            visit(child, row, depth + 1, k, label)

    visit(rec.tree, -1, 0, 0, "")
    n = len(rows)
    if n < 2:
        raise InputError(source, "the tree has no parts below its root")
    unknown = sorted({r[4] for r in rows if r[4] not in vocab.index})
    if unknown:
        raise InputError(source, f"labels outside the semantics: {', '.join(unknown)}")
    parent = np.array([r[1] for r in rows], dtype=np.int64)
    label = np.array([vocab.index[r[4]] for r in rows], dtype=np.int64)
    leaf = np.array([not r[0].get("children") for r in rows])
    instance = np.zeros(n, dtype=np.int64)
    seen = {}
    for i in range(1, n):
        key = (parent[i], label[i])
        instance[i] = seen.get(key, 0)
        seen[key] = instance[i] + 1
    part = np.full(n, -1, dtype=np.int64)
    part[np.asarray(rec.leaf_nodes, dtype=np.int64)] = np.arange(len(rec.leaf_nodes))
    if not np.array_equal(np.flatnonzero(leaf), np.sort(np.asarray(rec.leaf_nodes))):
        raise InputError(source, "the stored leaf parts do not match the tree's leaves")

    children_of = [[] for _ in range(n)]
    for i in range(1, n):
        children_of[parent[i]].append(i)
    edges, maps, known = [], [], []
    for i, (node, *_rest) in enumerate(rows):
        for e in node.get("edges") or []:
            kind = e["type"]
            if kind not in EDGE_TYPES:
                raise InputError(source, f"unknown relation type {kind!r}")
            a, b = children_of[i][e["part_a"]], children_of[i][e["part_b"]]
            params = e.get("params") or []
            has_map = kind in SYMMETRIES and len(params) > 0
            edges.append((a, b, EDGE_TYPES.index(kind)))
            maps.append(symmetry_map(kind, params) if has_map else np.zeros((3, 4)))
            known.append(has_map)
    return ShapeItem(
        shape_id=rec.shape_id,
        parent=parent,
        depth=np.array([r[2] for r in rows], dtype=np.int64),
        rank=np.array([r[3] for r in rows], dtype=np.int64),
        label=label,
        instance=instance,
        leaf=leaf,
        box=np.asarray(rec.boxes, dtype=np.float64),
        part=part,
        edges=np.array(edges, dtype=np.int64).reshape(-1, 3),
        sym_maps=np.array(maps, dtype=np.float64).reshape(-1, 3, 4),
        sym_known=np.array(known, dtype=bool),
        features=None if rec.features is None else np.asarray(rec.features, dtype=np.float32),
        centers=np.asarray(rec.centers, dtype=np.float64),
        vertices=None if rec.vertices is None else np.asarray(rec.vertices, dtype=np.float32),
    )


class TreeDataset:
    """The shapes of one split of a shard set, as :class:`ShapeItem` objects.

    Opening checks everything that would otherwise fail mid-training: the template, the
    split, and every tree of the split (labels, children counts), reading only JSON.

    Parameters
    ----------
    path : str                 shard folder
    split : str or None        "train", "val", "test", or None for all shapes
    vertices : bool            also read the registered vertices (the vertex loss needs them)
    cache : bool               keep items in memory after the first read
    max_children : int or None the child slots of the model that reads it (``vocab.max_children``);
                               None: the shard set's ``max_children``

    Attributes
    ----------
    semantics : Semantics      the set's label set (``shards.label_set``)
    vocab : Vocabulary
    """

    def __init__(self, path, split="train", vertices=True, cache=True, max_children=None):
        self.shards = open_shards(path, expect_template_sha256=get_template().sha256)
        self.path = str(path)
        self.semantics = self.shards.label_set
        self.vocab = Vocabulary.from_semantics(self.semantics, max_children or self.shards.max_children)
        self.ids = sorted(self.shards.ids) if split is None else sorted(self.shards.split(split))
        if not self.ids:
            raise InputError(self.path, f"the {split!r} split is empty: nothing to train on")
        self.position = {shape_id: i for i, shape_id in enumerate(self.ids)}
        self.vertices = vertices
        self._cache = {} if cache else None
        for shape_id in self.ids:  # trees only: cheap, and every error shows before step 1
            shape_item(self.shards.get(shape_id, features=False, vertices=False), self.vocab)

    def __len__(self):
        return len(self.ids)

    def __getitem__(self, i):
        shape_id = self.ids[i]
        if self._cache is not None and shape_id in self._cache:
            return self._cache[shape_id]
        item = shape_item(self.shards.get(shape_id, vertices=self.vertices), self.vocab)
        if self._cache is not None:
            self._cache[shape_id] = item
        return item

    def feature_stats(self, max_parts=4096, seed=0):
        """Per-channel mean and std ``(9,), (9,)`` of the features over (a sample of) the parts."""
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(self.ids))
        chunks, count = [], 0
        for i in order:
            f = self.shards.get(self.ids[i], vertices=False).features
            chunks.append(f.reshape(-1, 9)[:: max(1, f.shape[1] // 64)])
            count += len(f)
            if count >= max_parts:
                break
        x = np.concatenate(chunks).astype(np.float64)
        return x.mean(axis=0), np.maximum(x.std(axis=0), 1e-3)


@dataclass
class TreeBatch:
    """Several shapes' trees, nodes sorted by (depth, shape, DFS order).

    Rows of every per-node tensor follow that order; ``levels[d]`` is the ``(start,
    stop)`` row range of depth ``d``. All tensors are on one device.

    Attributes
    ----------
    n_shapes : int
    shape : (N,) long         the batch index of each node's shape
    parent : (N,) long        parent row, -1 for roots
    rank, label, instance : (N,) long
    leaf : (N,) bool
    box : (N, 12) float
    part : (N,) long          row in ``features``/``centers``/``vertices`` or -1
    roots : (B,) long         root row of each shape (its batch order)
    levels : list of (int, int)
    edges : (E, 3) long       (row a, row b, type); a, b siblings
    sym_maps : (E, 3, 4) float, sym_known : (E,) bool
    features : (P, V, 9) float, or None (``collate(..., features=False)``)
    centers : (P, 3) float, vertices : (P, V, 3) float or None
    vertex_mask : (P,) bool   the leaves whose vertex loss is computed this step
    items : list of ShapeItem the shapes, in batch order
    """

    n_shapes: int
    shape: torch.Tensor
    parent: torch.Tensor
    rank: torch.Tensor
    label: torch.Tensor
    instance: torch.Tensor
    leaf: torch.Tensor
    box: torch.Tensor
    part: torch.Tensor
    roots: torch.Tensor
    levels: list
    edges: torch.Tensor
    sym_maps: torch.Tensor
    sym_known: torch.Tensor
    features: torch.Tensor
    centers: torch.Tensor
    vertices: torch.Tensor
    vertex_mask: torch.Tensor
    items: list

    @property
    def n_nodes(self):
        return len(self.parent)

    @property
    def depth(self):
        return len(self.levels)


def collate(items, vertex_parts=None, seed=0, device="cpu", dtype=torch.float32, features=True):
    """Merge shapes into a :class:`TreeBatch`.

    Parameters
    ----------
    items : list of ShapeItem
    vertex_parts : int or None
      How many leaves (drawn with ``seed``) get the vertex loss; None = all with vertices.
    features : bool
      False leaves ``features`` None: the cycle's pair batch holds the batch's parts again,
      whose features the model already has (``DSGNet.cycle_terms``).
    """
    node_base = np.cumsum([0] + [it.n_nodes for it in items])
    part_base = np.cumsum([0] + [len(it.centers) for it in items])
    shape = np.concatenate([np.full(it.n_nodes, b) for b, it in enumerate(items)])
    depth = np.concatenate([it.depth for it in items])
    dfs = np.concatenate([np.arange(it.n_nodes) for it in items])
    order = np.lexsort((dfs, shape, depth))  # new row -> old global index
    new_row = np.empty_like(order)
    new_row[order] = np.arange(len(order))

    def cat(name):
        return np.concatenate([getattr(it, name) for it in items])

    parent_old = np.concatenate([np.where(it.parent >= 0, it.parent + node_base[b], -1) for b, it in enumerate(items)])
    parent = np.where(parent_old >= 0, new_row[np.maximum(parent_old, 0)], -1)[order]
    part = np.concatenate([np.where(it.part >= 0, it.part + part_base[b], -1) for b, it in enumerate(items)])[order]
    edges = np.concatenate([np.column_stack([new_row[it.edges[:, :2] + node_base[b]], it.edges[:, 2]])
                            for b, it in enumerate(items)]).reshape(-1, 3)  # fmt: skip
    depth_sorted = depth[order]
    levels = [(int(np.searchsorted(depth_sorted, d)), int(np.searchsorted(depth_sorted, d, side="right")))
              for d in range(int(depth_sorted.max()) + 1)]  # fmt: skip
    have_vertices = all(it.vertices is not None for it in items)
    n_parts = int(part_base[-1])
    mask = np.zeros(n_parts, dtype=bool)
    if have_vertices:
        if vertex_parts is None or vertex_parts >= n_parts:
            mask[:] = True
        elif vertex_parts > 0:
            mask[np.random.default_rng(seed).choice(n_parts, vertex_parts, replace=False)] = True

    def t(x, kind=None):
        return torch.as_tensor(np.ascontiguousarray(x), dtype=kind or dtype, device=device)

    long = torch.long
    return TreeBatch(
        n_shapes=len(items),
        shape=t(shape[order], long),
        parent=t(parent, long),
        rank=t(cat("rank")[order], long),
        label=t(cat("label")[order], long),
        instance=t(cat("instance")[order], long),
        leaf=t(cat("leaf")[order], torch.bool),
        box=t(cat("box")[order]),
        part=t(part, long),
        roots=t(new_row[node_base[:-1]], long),
        levels=levels,
        edges=t(edges, long),
        sym_maps=t(np.concatenate([it.sym_maps for it in items]).reshape(-1, 3, 4)),
        sym_known=t(np.concatenate([it.sym_known for it in items]), torch.bool),
        features=t(cat("features")) if features else None,
        centers=t(cat("centers")),
        vertices=t(cat("vertices")) if have_vertices else None,
        vertex_mask=t(mask, torch.bool),
        items=list(items),
    )
