"""The tree edit distance of HierInsSeg (PT2PC), for comparing part hierarchies.

Trees are JSON nodes: objects with a ``label`` and optional ``children`` (a list of
nodes); other keys are ignored. For two nodes a and b:

- both leaves: ``d(a, b) = 0``;
- one a leaf: the other's subtree size (its node count) minus 1;
- otherwise the children of both are grouped by label; within each label they are
  matched one-to-one by a Hungarian assignment on ``d``, and ``d(a, b)`` is the sum of
  the matched distances plus the subtree size of every unmatched child on either side
  (every child whose label occurs on one side only is unmatched).

The labels of a and b themselves do not count (the caller matched them). A prediction's
score is ``d(gt, pred) / size(gt)``; a benchmark's figure is the mean score over shapes.

The matching minimises the matched distances plus the unmatched sizes. It is solved as a
rectangular assignment on ``d(x, y) - size(x) - size(y)``, the change in total from
matching x with y instead of leaving both unmatched; that is always negative
(``d(x, y) <= size(x) + size(y) - 2``), so matching as many children as possible is
optimal and the assignment, which matches all of the smaller side, finds the minimum.
"""

import os

import numpy as np
from scipy.optimize import linear_sum_assignment

from acapkit.errors import InputError
from acapkit.io.atomic import read_json
from acapkit.parts.tree import check_depth


def tree_size(node):
    """Number of nodes in the subtree of a JSON node (itself included)."""
    count, stack = 0, [node]
    while stack:
        count += 1
        stack.extend(stack.pop().get("children", ()))
    return count


def tree_distance(a, b):
    """``d(a, b)`` between two JSON nodes (see the module docstring).

    Parameters
    ----------
    a, b : dict   nodes with ``label`` and optional ``children``

    Returns
    -------
    int
    """
    children_a, children_b = a.get("children", []), b.get("children", [])
    if not children_a and not children_b:
        return 0
    if not children_a:
        return tree_size(b) - 1
    if not children_b:
        return tree_size(a) - 1
    total = 0
    labels = {child["label"] for child in children_a} | {child["label"] for child in children_b}
    for label in sorted(labels):
        side_a = [c for c in children_a if c["label"] == label]
        side_b = [c for c in children_b if c["label"] == label]
        size_a = np.array([tree_size(x) for x in side_a], dtype=np.int64)
        size_b = np.array([tree_size(y) for y in side_b], dtype=np.int64)
        cost = np.array([[tree_distance(x, y) for y in side_b] for x in side_a], dtype=np.int64)
        cost = cost.reshape(len(side_a), len(side_b))  # keeps 2 dimensions when a side is empty
        # What matching x with y saves over leaving both unmatched: the assignment must
        # weigh it, not d alone, or it may leave the larger subtree unmatched.
        rows, cols = linear_sum_assignment(cost - size_a[:, None] - size_b[None, :])
        total += int(cost[rows, cols].sum())
        total += int(size_a.sum() - size_a[rows].sum() + size_b.sum() - size_b[cols].sum())
    return total


def tree_score(gt, pred):
    """``d(gt, pred) / size(gt)``: 0 for a perfect prediction."""
    return tree_distance(gt, pred) / tree_size(gt)


def check_tree(data, source="tree"):
    """Check that JSON data is a tree of nodes with string labels; return it unchanged.

    Raises
    ------
    InputError
      A node that is not an object, has no string ``label``, or whose ``children`` is
      not a list (the message names the node by its label path), or a tree deeper than
      :data:`acapkit.parts.tree.MAX_DEPTH` levels.
    """
    check_depth(data, source)
    stack = [(data, "")]
    while stack:
        node, parent = stack.pop()
        if not isinstance(node, dict):
            raise InputError(source, f"node under {parent or 'the root'} is not a JSON object")
        label = node.get("label")
        if not isinstance(label, str):
            raise InputError(source, f"node under {parent or 'the root'} has no string 'label'")
        where = f"{parent}/{label}" if parent else label
        children = node.get("children", [])
        if not isinstance(children, list):
            raise InputError(source, f"node {where}: 'children' must be a list")
        stack.extend((child, where) for child in children)
    return data


def read_tree(path):
    """Read and check a JSON tree file (:func:`check_tree`).

    Raises
    ------
    InputError
      Unreadable file, malformed JSON (with line and column), or a bad node.
    """
    path = os.fspath(path)
    return check_tree(read_json(path), path)
