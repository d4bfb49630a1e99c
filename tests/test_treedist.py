import itertools
import json
import os

import numpy as np
import pytest

from acapkit.errors import InputError
from acapkit.parts.tree_distance import check_tree, read_tree, tree_distance, tree_score, tree_size

EXAMPLE = os.path.join(os.path.dirname(__file__), "fixtures", "structurenet_chair.json")


def T(label, *children):
    return {"label": label, "children": list(children)} if children else {"label": label}


def slow_distance(a, b):
    """The definition, with every one-to-one matching tried (small trees only)."""
    ca, cb = a.get("children", []), b.get("children", [])
    if not ca and not cb:
        return 0
    if not ca or not cb:
        return tree_size(b if not ca else a) - 1
    total = 0
    for label in {c["label"] for c in ca} | {c["label"] for c in cb}:
        xs = [c for c in ca if c["label"] == label]
        ys = [c for c in cb if c["label"] == label]
        small, large, swap = (xs, ys, False) if len(xs) <= len(ys) else (ys, xs, True)
        best = None
        for chosen in itertools.permutations(range(len(large)), len(small)):
            cost = sum(
                slow_distance(*((large[j], small[i]) if swap else (small[i], large[j]))) for i, j in enumerate(chosen)
            )
            cost += sum(tree_size(large[j]) for j in range(len(large)) if j not in chosen)
            best = cost if best is None else min(best, cost)
        total += best
    return total


def random_tree(rng, depth=0):
    children = (
        [] if depth >= 3 or rng.random() < 0.35 else [random_tree(rng, depth + 1) for _ in range(rng.integers(1, 4))]
    )
    return T(str(rng.choice(["a", "b", "c"])), *children)


def test_leaves_and_one_sided_leaves():
    assert tree_distance(T("chair"), T("table")) == 0  # the two roots' own labels do not count
    big = T("chair", T("back", T("slat"), T("slat")), T("seat"))
    assert tree_size(big) == 5
    assert tree_distance(T("chair"), big) == 4
    assert tree_distance(big, T("chair")) == 4


def test_hand_computed_mixture():
    gt = T("chair", T("back", T("slat"), T("frame")), T("seat"), T("leg"), T("leg"), T("leg"), T("leg"))
    pred = T("chair", T("back", T("slat")), T("seat", T("cushion")), T("leg"), T("leg"), T("arm"))
    # back: frame unmatched (1); seat: leaf vs 2 nodes (1); legs: 2 of 4 unmatched (2); arm only in pred (1)
    assert tree_distance(gt, pred) == 5
    assert tree_score(gt, pred) == pytest.approx(5 / 9)
    assert tree_distance(pred, gt) == 5


def test_assignment_is_optimal_not_in_order():
    gt = T("r", T("x", T("a"), T("b")), T("x", T("c")))
    pred = T("r", T("x", T("c")), T("x", T("a"), T("b")))
    assert tree_distance(gt, pred) == 0  # in index order it would be 3 + 3


def test_the_matching_weighs_what_stays_unmatched():
    small, large = T("c"), T("c", T("p"), T("q"), T("q"))
    other = T("c", T("p"), T("p"), T("p"))
    assert (tree_distance(small, other), tree_distance(large, other)) == (3, 4)
    # matching `small` (the lower d) leaves `large` (4 nodes): 3 + 4 = 7;
    # matching `large` leaves `small` (1 node): 4 + 1 = 5
    assert tree_distance(T("r", small, large), T("r", other)) == 5


def test_a_label_on_one_side_costs_its_whole_subtree():
    gt = T("r", T("base", T("leg"), T("leg"), T("leg")))
    pred = T("r", T("pedestal", T("column")))
    assert tree_distance(gt, pred) == 4 + 2


def test_identical_trees_and_the_example_score_zero():
    with open(EXAMPLE) as fh:
        chair = json.load(fh)
    assert tree_size(chair) == 13  # other keys (box, edges, id) are ignored
    assert tree_distance(chair, chair) == 0
    pruned = json.loads(json.dumps(chair))
    pruned["children"][2]["children"][0]["children"].pop()  # one leg less
    assert tree_distance(chair, pruned) == 1
    assert tree_score(chair, pruned) == pytest.approx(1 / 13)


def test_matches_brute_force_and_is_symmetric():
    rng = np.random.default_rng(7)
    for _ in range(150):
        a, b = random_tree(rng), random_tree(rng)
        d = tree_distance(a, b)
        assert d == slow_distance(a, b)
        assert d == tree_distance(b, a)
        assert 0 <= d <= tree_size(a) + tree_size(b) - 2


def test_check_tree_errors():
    with pytest.raises(InputError, match="node under the root has no string 'label'"):
        check_tree({"name": "chair"}, "gt.json")
    with pytest.raises(InputError, match="node under chair/back has no string 'label'"):
        check_tree(T("chair", T("back", {"children": []})), "gt.json")
    with pytest.raises(InputError, match="node chair: 'children' must be a list"):
        check_tree({"label": "chair", "children": {}}, "gt.json")
    with pytest.raises(InputError, match="not a JSON object"):
        check_tree([T("chair")], "gt.json")


def test_read_tree(tmp_path):
    good = tmp_path / "gt.json"
    good.write_text(json.dumps(T("chair", T("seat"))))
    assert read_tree(good) == T("chair", T("seat"))
    bad = tmp_path / "bad.json"
    bad.write_text('{"label": "chair"')
    with pytest.raises(InputError, match=r"bad.json: malformed JSON \(line 1"):
        read_tree(bad)
    with pytest.raises(InputError, match="cannot read file"):
        read_tree(tmp_path / "none.json")
