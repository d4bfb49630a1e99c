"""Issue 15: deep trees and PartNet's own hierarchy file on the tree commands."""

import shutil

import pytest
from partnet_shapes import write_chair
from test_reliability_cli import error_line, invoke

from acapkit.cli import main
from acapkit.errors import InputError
from acapkit.parts.partnet import read_shape
from acapkit.parts.tree import MAX_DEPTH, read_structurenet
from acapkit.parts.tree_distance import read_tree


def chain(depth):
    """StructureNet JSON text of a tree of ``depth`` levels: every node has one child
    (written as text: ``json.dumps`` itself stops at about 500 levels)."""
    leaf = '{"label": "leaf", "box": [0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0]}'
    return '{"label": "chair", "children": [' * (depth - 1) + leaf + "]}" * (depth - 1)


def partnet_chain(folder, depth):
    write_chair(folder)
    leaf = '{"id": 0, "name": "leaf", "text": "leaf", "objs": ["new-3"]}'
    text = "[" + '{"name": "chair", "text": "part", "children": [' * (depth - 1) + leaf + "]}" * (depth - 1) + "]"
    (folder / "result_after_merging.json").write_text(text)


@pytest.mark.parametrize("depth", [MAX_DEPTH + 1, 449, 2000])
def test_tree_commands_refuse_a_deep_tree_in_one_line_and_go_on(tmp_path, depth):
    deep = tmp_path / "deep.json"
    deep.write_text(chain(depth))
    ok = tmp_path / "ok.json"
    ok.write_text(chain(3))
    why = f"at most {MAX_DEPTH}" if depth < 450 else "nested too deeply"  # deeper: beyond Python's JSON reader
    line = error_line(invoke(main, "tree", "show", deep))
    assert line.startswith(f"Error: {deep}: ") and why in line
    result = invoke(main, "tree", "validate", deep, ok)
    assert result.exit_code == 1 and f"{ok}: " in result.output  # the batch goes on
    assert f"{deep}: " in result.output and why in result.output and "2 shapes" in result.output
    result = invoke(main, "tree-distance", deep, ok, ok, ok)
    assert result.exit_code == 1 and why in result.output
    assert result.output.strip().splitlines()[-1] == "0.000000"


def test_a_tree_of_max_depth_is_read_shown_validated_and_compared(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text(chain(MAX_DEPTH))
    assert len(read_structurenet(deep).nodes()) == MAX_DEPTH
    assert invoke(main, "tree", "show", deep, "-q").exit_code == 0
    result = invoke(main, "tree-distance", deep, deep)
    assert result.exit_code == 0 and result.output.strip().splitlines()[-1] == "0.000000"
    result = invoke(main, "tree", "validate", deep, "-q")
    assert "levels deep" not in result.output


def test_a_deep_partnet_folder_is_refused_with_its_name(tmp_path):
    folder = tmp_path / "deep"
    partnet_chain(folder, 300)
    with pytest.raises(InputError, match=f"levels deep; acapkit reads trees of at most {MAX_DEPTH}"):
        read_shape(folder)


def test_json_nested_beyond_the_parser_is_one_error(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(InputError, match="nested too deeply"):
        read_tree(deep)


def test_tree_validate_accepts_partnets_own_result_file(tmp_path):
    folder = tmp_path / "172"
    write_chair(folder)
    result = invoke(main, "tree", "validate", folder / "result_after_merging.json", "--category", "Chair")
    assert result.exit_code == 0, result.output
    assert f"{folder / 'result_after_merging.json'}: ok" in result.output
    result = invoke(main, "tree", "show", folder / "result_after_merging.json", "--no-relations", "-q")
    assert result.exit_code == 0 and "mesh" in result.output  # read with its meshes


def test_a_partnet_list_elsewhere_says_to_pass_the_folder(tmp_path):
    folder = tmp_path / "172"
    write_chair(folder)
    copy = tmp_path / "copy.json"
    shutil.copy(folder / "result_after_merging.json", copy)
    line = error_line(invoke(main, "tree", "show", copy))
    assert "a PartNet hierarchy file: pass its shape folder" in line
