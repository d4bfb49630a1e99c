"""Part trees: the model, StructureNet's JSON, node boxes, and the filters.

A shape is a tree of semantic parts. Each :class:`PartNode` has a level label
(``chair_back``), the full label (the '/'-joined path from the root,
``chair/chair_back``), the semantic id of that full label in its category's
:class:`~acapkit.parts.semantics.Semantics`, an oriented box in StructureNet's 12 numbers, its
children, the relations among those children (:class:`Edge`, listed on the parent), and,
on leaves read from PartNet, the leaf's geometry.

StructureNet JSON (docs/design.md) is read and written exactly: keys are kept in their order,
keys the model does not interpret are carried through, and boxes and edge parameters are
written as read, so a file written back from a read tree equals the original as JSON data.

Filters (:func:`validate_tree`) return every reason a tree is unusable for training
instead of raising on the first, so a batch can report them all and go on.
"""

import json
import os
from dataclasses import dataclass, field

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry.boxes import UNIT_CORNERS, Box, fit_obb, hull_points
from acapkit.io.atomic import read_json, write_atomic
from acapkit.parts.semantics import Semantics, guess_category, load_semantics

#: Relation types and their parameter counts (docs/design.md): ROT_SYM pivot(3), axis(3),
#: angle; TRANS_SYM offset(3); REF_SYM point(3), plane normal(3).
EDGE_TYPES = {"ADJ": 0, "ROT_SYM": 7, "TRANS_SYM": 3, "REF_SYM": 6}

#: The most children a parent may have (the paper's limit).
MAX_CHILDREN = 10

#: The deepest tree (levels, the root is level 1) that is read; PartNet's are under 10.
#: Deeper trees are refused with one line, before anything recursive runs on them.
MAX_DEPTH = 100

#: The checks :func:`validate_tree` runs, in the order it reports them.
CHECKS = ("cycle", "duplicate_id", "unlabeled", "unknown_label", "too_many_children", "empty_leaf")

# Key order of a node written from scratch (StructureNet's own order).
_NODE_KEYS = ("id", "label", "box", "children", "edges")

# Triangles of a box over UNIT_CORNERS (index bits: x=4, y=2, z=1), outward normals.
_BOX_FACES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5],  # -x, +x
     [0, 4, 5], [0, 5, 1], [2, 3, 7], [2, 7, 6],  # -y, +y
     [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]  # -z, +z
)  # fmt: skip


@dataclass(frozen=True)
class Edge:
    """A relation between two children of one parent.

    Attributes
    ----------
    part_a, part_b : int   child indices
    type : str             one of :data:`EDGE_TYPES`
    params : tuple of float
      Empty for ADJ; for symmetries, the transform taking ``part_a`` onto ``part_b``
      (files may also store symmetries without parameters, as StructureNet's example does).
    """

    part_a: int
    part_b: int
    type: str
    params: tuple = ()


@dataclass(eq=False)
class PartNode:
    """One part. Compared by identity: two nodes are the same part only if they are one object.

    Attributes
    ----------
    label : str                  the label at this level
    id : int or str or None      the part's id in its source (PartNet's node id)
    box : (12,) float or None    StructureNet box: center, size, xdir, ydir
    children : list of PartNode
    edges : list of Edge         relations among ``children``
    mesh : ((n, 3) float, (m, 3) int) or None
      A leaf's geometry (vertices, faces); None where there is none (StructureNet trees).
    full_label : str             '/'-joined path from the root; set by :class:`PartTree`
    semantic_id : int or None    id of ``full_label`` in the tree's semantics
    extra : dict                 JSON keys the model does not interpret, written back as read
    json_keys : tuple of str     key order of the JSON node it was read from
    """

    label: str
    id: object = None
    box: np.ndarray = None
    children: list = field(default_factory=list)
    edges: list = field(default_factory=list)
    mesh: tuple = None
    full_label: str = ""
    semantic_id: int = None
    extra: dict = field(default_factory=dict)
    json_keys: tuple = ()

    @property
    def is_leaf(self):
        return not self.children

    @property
    def obb(self):
        """The node's :class:`~acapkit.geometry.boxes.Box`, or None when it has no box."""
        return None if self.box is None else Box.from_structurenet(self.box)

    @property
    def name(self):
        """A readable name for messages: the full label, with the id where there is one."""
        return self.full_label if self.id is None else f"{self.full_label} (id {self.id})"


class PartTree:
    """A shape's part hierarchy with its category semantics.

    Building the tree sets every node's ``full_label`` and, with semantics, its
    ``semantic_id`` (None for labels outside the set).

    Parameters
    ----------
    root : PartNode
    source : str                    where the tree came from (a path), for messages
    semantics : Semantics or None
    """

    def __init__(self, root, source="tree", semantics=None):
        self.root = root
        self.source = str(source)
        self.semantics = semantics
        for node, ancestors in walk(root):
            node.full_label = "/".join([a.label for a in ancestors] + [node.label])
            node.semantic_id = None if semantics is None else semantics.semantic_id(node.full_label)

    def nodes(self):
        """All nodes, pre-order (parents before children, children in order)."""
        return [node for node, _ in walk(self.root)]

    def leaves(self):
        return [node for node in self.nodes() if node.is_leaf]

    @property
    def has_geometry(self):
        """True when some leaf carries a mesh (the tree was read from PartNet)."""
        return any(leaf.mesh is not None for leaf in self.leaves())


def walk(root):
    """Pre-order ``(node, ancestors)`` pairs; ``ancestors`` is a tuple, root first.

    A child that is one of its own ancestors (a cycle) is not descended into, so the walk
    ends on any object graph; :func:`validate_tree` reports such cycles.
    """
    stack = [(root, ())]
    while stack:
        node, ancestors = stack.pop()
        yield node, ancestors
        below = ancestors + (node,)
        for child in reversed(node.children):
            if not any(child is a for a in below):
                stack.append((child, below))


def resolve_semantics(semantics, root_label):
    """Semantics from a :class:`Semantics`, a category name, or None (guess from the root).

    A guess that finds no category gives None (the tree is still usable; validation
    then rejects it); a named category that does not exist raises :class:`InputError`.
    """
    if isinstance(semantics, Semantics):
        return semantics
    if semantics is not None:
        return load_semantics(semantics)
    try:
        return load_semantics(guess_category(root_label))
    except InputError:
        return None


# -- StructureNet JSON --------------------------------------------------------------------


def tree_from_structurenet(data, source="tree", semantics=None):
    """Build a tree from StructureNet JSON data (the parsed root object).

    Parameters
    ----------
    data : dict
    source : str
    semantics : Semantics or str or None   see :func:`resolve_semantics`

    Raises
    ------
    InputError
      A node that is not an object, a missing or non-string label, a box that is not 12
      finite numbers, or an edge with unknown type, bad indices or bad parameters; the
      message names the node by its label path.
    """
    if isinstance(data, list) and len(data) == 1 and isinstance(data[0], dict) and "name" in data[0]:
        raise InputError(source, "is a PartNet hierarchy file: pass its shape folder (with objs/) instead")
    if not isinstance(data, dict):
        raise InputError(source, f"the root must be a JSON object, got {type(data).__name__}")
    check_depth(data, source)
    root = _node_from_json(data, source, "")
    return PartTree(root, source, resolve_semantics(semantics, root.label))


def tree_depth(data, children="children"):
    """Levels of a JSON tree (the root alone is 1), counted without recursion.

    Parameters
    ----------
    data : dict           a node; its ``children`` (a list of nodes) are followed
    children : str        the key holding a node's children
    """
    deepest, stack = 0, [(data, 1)]
    while stack:
        node, level = stack.pop()
        deepest = max(deepest, level)
        below = node.get(children) if isinstance(node, dict) else None
        if isinstance(below, list):
            stack.extend((child, level + 1) for child in below)
    return deepest


def check_depth(data, source, children="children"):
    """Raise :class:`InputError` for a JSON tree deeper than :data:`MAX_DEPTH` levels."""
    depth = tree_depth(data, children)
    if depth > MAX_DEPTH:
        raise InputError(source, f"the tree is {depth} levels deep; acapkit reads trees of at most {MAX_DEPTH}")


def tree_to_structurenet(tree):
    """The tree as StructureNet JSON data (a dict; ``json.dump`` it)."""
    return _node_to_json(tree.root)


def read_structurenet(path, semantics=None):
    """Read a StructureNet JSON file into a :class:`PartTree` (no geometry).

    Raises
    ------
    InputError
      Unreadable file, malformed JSON (with line and column), or bad content.
    """
    path = os.fspath(path)
    return tree_from_structurenet(read_json(path), path, semantics)


def write_structurenet(tree, path):
    """Write the tree as StructureNet JSON (atomically: a temporary name, then rename)."""
    data = tree_to_structurenet(tree)
    write_atomic(path, lambda fh: json.dump(data, fh))


def _node_from_json(data, source, parent_path):
    label = data.get("label")
    where = f"{parent_path}/{label}" if parent_path else str(label)
    if not isinstance(label, str):
        raise InputError(source, f"node under {parent_path or 'the root'}: 'label' must be a string, got {label!r}")
    node_id = data.get("id")
    if node_id is not None and (isinstance(node_id, bool) or not isinstance(node_id, (int, str))):
        raise InputError(source, f"node {where}: 'id' must be an integer or a string, got {node_id!r}")
    box = None
    if data.get("box") is not None:
        box = _numbers(data["box"], source, f"node {where}: 'box'")
        if box.shape != (12,):
            raise InputError(source, f"node {where}: 'box' must be 12 numbers, got {box.size}")
    children_json = data.get("children", [])
    if not isinstance(children_json, list) or not all(isinstance(c, dict) for c in children_json):
        raise InputError(source, f"node {where}: 'children' must be a list of objects")
    children = [_node_from_json(c, source, where) for c in children_json]
    edges_json = data.get("edges", [])
    if not isinstance(edges_json, list):
        raise InputError(source, f"node {where}: 'edges' must be a list")
    edges = [_edge_from_json(e, len(children), source, where) for e in edges_json]
    extra = {k: v for k, v in data.items() if k not in _NODE_KEYS}
    return PartNode(label, node_id, box, children, edges, extra=extra, json_keys=tuple(data))


def _edge_from_json(data, n_children, source, where):
    if not isinstance(data, dict):
        raise InputError(source, f"node {where}: an edge must be an object, got {data!r}")
    kind = data.get("type")
    if kind not in EDGE_TYPES:
        raise InputError(source, f"node {where}: edge type {kind!r} is not one of {', '.join(EDGE_TYPES)}")
    ends = (data.get("part_a"), data.get("part_b"))
    for end in ends:
        if isinstance(end, bool) or not isinstance(end, int) or not 0 <= end < n_children:
            valid = f"0..{n_children - 1}" if n_children else "the node has no children"
            raise InputError(source, f"node {where}: edge {kind} end {end!r} is not a child index ({valid})")
    params = _numbers(data.get("params", []), source, f"node {where}: edge {kind} 'params'")
    if params.size not in (0, EDGE_TYPES[kind]):
        raise InputError(source, f"node {where}: edge {kind} needs {EDGE_TYPES[kind]} params, got {params.size}")
    return Edge(ends[0], ends[1], kind, tuple(params.tolist()))


def _numbers(value, source, what):
    if not isinstance(value, list) or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
        raise InputError(source, f"{what} must be a list of numbers")
    array = np.asarray(value, dtype=np.float64)
    if not np.isfinite(array).all():
        raise InputError(source, f"{what} holds NaN or infinite numbers")
    return array


def _node_to_json(node):
    values = {"id": node.id, "label": node.label}
    if node.box is not None:
        values["box"] = [float(x) for x in node.box]
    elif "box" in node.json_keys:
        values["box"] = None
    if node.children or "children" in node.json_keys:
        values["children"] = [_node_to_json(c) for c in node.children]
    if node.edges or "edges" in node.json_keys:
        values["edges"] = [
            {"part_a": e.part_a, "part_b": e.part_b, "type": e.type, "params": [float(p) for p in e.params]}
            for e in node.edges
        ]
    if node.id is None and "id" not in node.json_keys:
        del values["id"]
    values.update(node.extra)
    order = [k for k in node.json_keys if k in values] + [k for k in values if k not in node.json_keys]
    return {k: values[k] for k in order}


# -- geometry and boxes -------------------------------------------------------------------


def box_mesh(params):
    """The 12-triangle surface of a StructureNet box.

    Parameters
    ----------
    params : (12,) float

    Returns
    -------
    vertices : (8, 3) float    corners in the order of :data:`acapkit.geometry.boxes.UNIT_CORNERS`
    faces : (12, 3) int        outward normals
    """
    return Box.from_structurenet(params).from_unit_cube(UNIT_CORNERS), _BOX_FACES.copy()


def node_geometry(node):
    """The surface a node stands for: the union of its leaves' meshes.

    A leaf without a mesh (a StructureNet tree) stands for its box. Returns None when no
    leaf below has a mesh or a box.

    Returns
    -------
    vertices : (n, 3) float
    faces : (m, 3) int
    """
    parts = []
    for leaf, _ in walk(node):
        if not leaf.is_leaf:
            continue
        if leaf.mesh is not None and len(leaf.mesh[1]):
            parts.append(leaf.mesh)
        elif leaf.mesh is None and leaf.box is not None:
            parts.append(box_mesh(leaf.box))
    if not parts:
        return None
    offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    vertices = np.concatenate([v for v, _ in parts])
    faces = np.concatenate([f + o for (_, f), o in zip(parts, offsets)])
    return vertices, faces


def compute_boxes(tree):
    """Fit every node's box from geometry, in place (:func:`acapkit.geometry.boxes.fit_obb`).

    A leaf's box is fitted to its mesh; an internal node's box to the union of all its
    descendant leaves' geometry (not to its children's boxes, which would inflate it). A
    leaf without a mesh keeps its stored box and counts with its 8 corners, so a
    StructureNet tree gets internal boxes consistent with its leaves. Nodes with nothing
    below them keep the box they had (:func:`validate_tree` reports empty leaves).

    Returns
    -------
    tree : PartTree   the same object
    """
    _fit_subtree(tree.root, tree.source, ())
    return tree


def _fit_subtree(node, source, ancestors):
    """Fit the boxes below ``node``; the hull points of its leaves, ``(k, 3)``, or None.

    A parent's box is fitted to its children's hull points: the same box as from every
    vertex below it (:func:`acapkit.geometry.boxes.hull_points`), without the cost.
    """
    if node.is_leaf:
        if node.mesh is not None:
            points = node.mesh[0] if len(node.mesh[1]) else None
        else:
            points = None if node.box is None else box_mesh(node.box)[0]
    else:
        below = ancestors + (node,)
        point_sets = [
            _fit_subtree(child, source, below) for child in node.children if not any(child is a for a in below)
        ]
        point_sets = [p for p in point_sets if p is not None]
        points = np.concatenate(point_sets) if point_sets else None
    if points is None:
        return None
    where = f"{source}: {node.full_label}"
    hull = hull_points(points, source=where)
    if node.mesh is not None or not node.is_leaf:
        node.box = fit_obb(hull, source=where).to_structurenet()
    return hull


# -- filters ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rejection:
    """Why a tree is unusable.

    Attributes
    ----------
    check : str    one of :data:`CHECKS`
    node : str     the offending node (:attr:`PartNode.name`)
    reason : str   one line, for people
    """

    check: str
    node: str
    reason: str

    def __str__(self):
        return f"{self.node}: {self.reason}"


def validate_tree(tree, semantics=None, max_children=MAX_CHILDREN):
    """Every reason to filter the tree out; an empty list means it is usable.

    Checks (:data:`CHECKS`):

    - ``cycle``: a node is its own ancestor, as an object or by id;
    - ``duplicate_id``: two nodes share an id. A tree whose nodes all share one id (all
      0 in StructureNet's exported examples) is taken to carry no ids;
    - ``unlabeled``: an empty label or PartNet's catch-all ``other`` (also
      ``other_*``); such a node is not also reported as unknown;
    - ``unknown_label``: the full label is not in the semantics (or there are none);
    - ``too_many_children``: a parent with more than ``max_children`` children;
    - ``empty_leaf``: a leaf with no geometry: without mesh triangles in a tree that has
      geometry, without a box in one that has none.

    Parameters
    ----------
    tree : PartTree
    semantics : Semantics, optional     defaults to ``tree.semantics``
    max_children : int

    Returns
    -------
    list of Rejection
    """
    semantics = tree.semantics if semantics is None else semantics
    found = {check: [] for check in CHECKS}
    if semantics is None:
        found["unknown_label"].append(
            Rejection("unknown_label", tree.root.name, f"no known category has root label {tree.root.label!r}")
        )
    ids = [node.id for node in tree.nodes() if node.id is not None]
    check_ids = len(set(map(_id_key, ids))) > 1
    first_with_id = {}
    has_geometry = tree.has_geometry
    for node, ancestors in walk(tree.root):
        below = ancestors + (node,)
        for child in node.children:
            if any(child is a for a in below):
                found["cycle"].append(
                    Rejection("cycle", node.name, f"child {child.label!r} is an ancestor of its parent")
                )
        if check_ids and node.id is not None:
            key = _id_key(node.id)
            if any(a.id is not None and _id_key(a.id) == key for a in ancestors):
                found["cycle"].append(Rejection("cycle", node.name, f"id {node.id} repeats an ancestor's id"))
            elif key in first_with_id:
                other = first_with_id[key]
                found["duplicate_id"].append(
                    Rejection("duplicate_id", node.name, f"id {node.id} is also used by {other.full_label}")
                )
            else:
                first_with_id[key] = node
        if _is_unlabeled(node.label):
            found["unlabeled"].append(Rejection("unlabeled", node.name, f"unlabeled part {node.label!r}"))
        elif semantics is not None and node.full_label not in semantics:
            found["unknown_label"].append(
                Rejection("unknown_label", node.name, f"label not in the {semantics.category} semantics")
            )
        if len(node.children) > max_children:
            found["too_many_children"].append(
                Rejection("too_many_children", node.name, f"{len(node.children)} children (at most {max_children})")
            )
        if node.is_leaf and _is_empty(node, has_geometry):
            found["empty_leaf"].append(
                Rejection(
                    "empty_leaf", node.name, "empty leaf (no mesh triangles)" if has_geometry else "empty leaf (no box)"
                )
            )
    return [r for check in CHECKS for r in found[check]]


def _id_key(node_id):
    # PartNet ids are integers; a file may spell one as a string. Both name the same part.
    return str(node_id)


def _is_unlabeled(label):
    return not label.strip() or label == "other" or label.startswith("other_")


def _is_empty(leaf, has_geometry):
    if has_geometry:
        return leaf.mesh is None or len(leaf.mesh[1]) == 0
    return leaf.box is None


# -- text ---------------------------------------------------------------------------------


def format_tree(tree, digits=3):
    """The tree as indented text: per node its child index, label, id, semantic id and
    box (center, size, xdir, ydir), then the relations among its children.

    Returns
    -------
    str    one node or edge per line
    """
    lines = []
    _format_node(tree.root, None, (), tree.semantics is not None, digits, lines)
    return "\n".join(lines)


def _format_node(node, index, ancestors, with_semantics, digits, lines):
    def vec(values):
        # + 0.0 turns the -0.0 of rounding into 0.0, so "-0.000" is not printed
        return "(" + ", ".join(f"{round(v, digits) + 0.0:.{digits}f}" for v in values) + ")"

    indent = "  " * len(ancestors)
    tags = [] if node.id is None else [f"id {node.id}"]
    if with_semantics:
        tags.append("not in semantics" if node.semantic_id is None else f"semantic id {node.semantic_id}")
    head = node.label if index is None else f"{index}: {node.label}"
    if tags:
        head += f" ({', '.join(tags)})"
    if node.box is not None:
        b = node.box
        head += f"  center {vec(b[0:3])} size {vec(b[3:6])} xdir {vec(b[6:9])} ydir {vec(b[9:12])}"
    if node.mesh is not None:
        head += f"  mesh {len(node.mesh[0])} vertices, {len(node.mesh[1])} faces"
    lines.append(indent + head)
    for e in node.edges:
        lines.append(f"{indent}  edge {e.part_a}-{e.part_b} {e.type}{_format_params(e, vec)}")
    below = ancestors + (node,)
    for i, child in enumerate(node.children):
        if any(child is a for a in below):
            lines.append(f"{indent}  {i}: {child.label} (an ancestor: cycle, not expanded)")
        else:
            _format_node(child, i, below, with_semantics, digits, lines)


def _format_params(edge, vec):
    p = edge.params
    if not p:
        return ""
    if edge.type == "ROT_SYM":
        return f" pivot {vec(p[0:3])} axis {vec(p[3:6])} angle {np.degrees(p[6]):.1f} deg"
    if edge.type == "TRANS_SYM":
        return f" offset {vec(p[0:3])}"
    return f" point {vec(p[0:3])} normal {vec(p[3:6])}"
