import functools
import json
import os
import re

import pytest
from partnet_shapes import chair_hierarchy, leaf, leg_base, write_chair
from test_reliability_cli import invoke

from acapkit.cli import main
from acapkit.parts.tree import read_structurenet

EXAMPLE = os.path.join(os.path.dirname(__file__), "fixtures", "structurenet_chair.json")


@pytest.fixture
def run():
    return functools.partial(invoke, main)  # fails the test when an exception escapes


def test_show_structurenet(run):
    result = run("tree", "show", EXAMPLE)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0].startswith("chair (id 0, semantic id 1)  center (0.007, 0.114, 0.106)")
    assert "  edge 0-1 ADJ" in lines
    assert sum("edge" in line and "SYM" in line for line in lines) == 36
    assert "13 nodes, 6 leaves, 40 edges (Chair)" in result.stderr
    quiet = run("tree", "show", "--quiet", EXAMPLE)
    assert quiet.stdout == result.stdout and quiet.stderr == ""


def test_show_partnet_folder_detects_relations(run, tmp_path):
    folder = write_chair(str(tmp_path / "172"))
    result = run("tree", "show", folder)
    assert result.exit_code == 0, result.output
    assert "mesh 8 vertices, 12 faces" in result.stdout
    assert re.search(
        r"edge 0-1 ROT_SYM pivot \(0\.000, 0\.200, 0\.000\) axis \(0\.000, -?1\.000, 0\.000\) angle 90\.0 deg",
        result.stdout,
    )
    plain = run("tree", "show", "--no-relations", folder)
    assert "edge" not in plain.stdout


def test_show_json_writes_structurenet(run, tmp_path):
    with open(EXAMPLE) as fh:
        assert run("tree", "show", "--json", "-q", EXAMPLE).stdout == fh.read() + "\n"
    converted = tmp_path / "172.json"
    converted.write_text(run("tree", "show", "--json", "-q", write_chair(str(tmp_path / "172"))).stdout)
    tree = read_structurenet(converted)
    assert [n.id for n in tree.nodes()][:3] == [0, 1, 2]
    assert {e.type for e in leg_base(tree).edges} == {"ROT_SYM", "TRANS_SYM", "REF_SYM"}
    assert all(n.box is not None for n in tree.nodes())


def test_show_errors_name_input_and_reason(run, tmp_path):
    result = run("tree", "show", tmp_path / "missing.json")
    assert result.exit_code == 1
    assert result.stderr.strip() == f"Error: {tmp_path / 'missing.json'}: no such file or folder"
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert "bad.json: malformed JSON (line 1" in run("tree", "show", bad).stderr
    both = run("tree", "show", "--category", "Chair", "--semantics", EXAMPLE, EXAMPLE)
    assert both.exit_code == 2 and "not both" in both.stderr


def test_show_with_named_or_own_semantics(run, tmp_path):
    assert "semantic id 29" not in run("tree", "show", "--category", "SynChair", EXAMPLE).stdout
    own = tmp_path / "Mine.txt"
    own.write_text("1 chair subcomponents\n2 chair/chair_back subcomponents\n")
    result = run("tree", "show", "--semantics", own, EXAMPLE)
    assert "0: chair_back (id 0, semantic id 2)" in result.stdout
    assert "0: chair_seat" not in result.stdout and "chair_seat (id 0, not in semantics)" in result.stdout
    own.write_text("oops\n")
    assert "Mine.txt:1: expected" in run("tree", "show", "--semantics", own, EXAMPLE).stderr


def test_validate_reports_each_shape_and_goes_on(run, tmp_path):
    good = write_chair(str(tmp_path / "good"))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "result_after_merging.json").write_text("[{")
    missing = write_chair(str(tmp_path / "missing"))
    os.remove(os.path.join(missing, "objs", "new-3.obj"))
    odd = chair_hierarchy()
    odd["children"].append(leaf(30, "chair_wing", ["new-3"]))
    odd["children"][2]["children"][0]["children"] += [leaf(40 + k, "leg", ["new-10"]) for k in range(7)]
    unknown = write_chair(str(tmp_path / "unknown"), odd)
    result = run("tree", "validate", good, broken, missing, unknown, EXAMPLE)
    assert result.exit_code == 1
    lines = result.stdout.splitlines()
    assert lines[0] == f"{good}: ok"
    assert lines[1].startswith(f"{broken}: result_after_merging.json: malformed JSON (line 1")
    assert lines[2].startswith(f"{missing}: leaf chair/chair_back/back_surface/back_single_surface (id 3): ")
    assert lines[2].endswith("new-3.obj: no such file")
    assert lines[3] == f"{unknown}: chair/chair_wing (id 30): label not in the Chair semantics"
    assert lines[4] == f"{unknown}: chair/chair_base/regular_leg_base (id 9): 11 children (at most 10)"
    assert lines[5] == f"{EXAMPLE}: ok"
    assert len(lines) == 6
    assert "5 shapes: 2 accepted, 3 rejected" in result.stderr
    assert re.search(r"unreadable\s+2", result.stderr) and re.search(r"too_many_children\s+1", result.stderr)


def test_validate_quiet_and_options(run, tmp_path):
    good = write_chair(str(tmp_path / "good"))
    result = run("tree", "validate", "-q", good, EXAMPLE)
    assert result.exit_code == 0 and result.stdout == "" and result.stderr == ""
    strict = run("tree", "validate", "--max-children", "3", "--quiet", good)
    assert strict.exit_code == 1
    assert strict.stdout == f"{good}: chair/chair_base/regular_leg_base (id 9): 4 children (at most 3)\n"
    assert run("tree", "validate").exit_code == 2


def write_tree(path, tree):
    path.write_text(json.dumps(tree))
    return path


def test_tree_distance_pairs_and_mean(run, tmp_path):
    gt = write_tree(tmp_path / "gt.json", {"label": "r", "children": [{"label": "a"}, {"label": "b"}, {"label": "b"}]})
    same = write_tree(
        tmp_path / "same.json", {"label": "r", "children": [{"label": "a"}, {"label": "b"}, {"label": "b"}]}
    )
    fewer = write_tree(tmp_path / "fewer.json", {"label": "r", "children": [{"label": "b"}]})
    result = run("tree-distance", gt, same, gt, fewer, EXAMPLE, EXAMPLE)
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    assert lines[0] == f"{gt} {same}: distance 0, gt nodes 4, score 0.000000"
    assert lines[1] == f"{gt} {fewer}: distance 2, gt nodes 4, score 0.500000"
    assert lines[-1] == "0.166667"
    assert len(lines) == 4
    assert run("tree-distance", "-q", gt, fewer).stdout == "0.500000\n"


def test_tree_distance_bad_inputs(run, tmp_path):
    gt = write_tree(tmp_path / "gt.json", {"label": "r", "children": [{"label": "a"}]})
    bad = tmp_path / "bad.json"
    bad.write_text("{]")
    nolabel = write_tree(tmp_path / "nolabel.json", {"name": "r"})
    result = run("tree-distance", gt, bad, gt, gt, nolabel, gt)
    assert result.exit_code == 1
    assert result.stdout.splitlines()[-1] == "0.000000"  # the good pair only
    errors = result.stderr.splitlines()
    assert errors[0].startswith(f"error: {bad}: malformed JSON (line 1")
    assert errors[1] == f"error: {nolabel}: node under the root has no string 'label'"
    odd = run("tree-distance", gt)
    assert odd.exit_code == 2 and "expected pairs GT PRED, got 1 paths" in odd.stderr
    none = run("tree-distance", bad, gt)
    assert none.exit_code == 1 and "Error: no pair could be scored" in none.stderr
