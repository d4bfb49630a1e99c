"""PartNet as published: v0 and Mobility layouts, bad parts, mixed folders, splits, the lock."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from acapkit.errors import InputError
from acapkit.io.locks import output_lock
from acapkit.parts.partnet import PartMeshError, read_partnet, read_shape
from pipelines.cli import preprocess_command
from pipelines.preprocess import plan_shapes, preprocess
from pipelines.splits import read_splits
from pipelines.stages import Params, process_shape

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "partnet"
SAMPLES = Path(os.environ.get("PARTNET_SAMPLES", Path(__file__).resolve().parents[2] / "shared" / "partnet-samples"))


def leaves_by_id(tree):
    return {leaf.id: leaf for leaf in tree.leaves()}


def test_v0_parts_keep_only_their_own_vertices():
    tree = read_partnet(FIXTURES / "v0" / "1001")
    leaves = leaves_by_id(tree)
    assert all(leaf.mesh[0].shape == (8, 3) and leaf.mesh[1].shape == (12, 3) for leaf in leaves.values())
    # each leg's box is its own, not one spanning both legs (each file lists all 24 vertices)
    np.testing.assert_allclose(leaves[6].box[:6], [0.2, 0.2, 0.2, 0.05, 0.4, 0.05], atol=1e-9)
    np.testing.assert_allclose(leaves[7].box[:6], [-0.2, 0.2, 0.2, 0.05, 0.4, 0.05], atol=1e-9)


def test_mobility_folder_reads_textured_objs_as_exported():
    folder = FIXTURES / "mobility" / "2001"
    tree = read_partnet(folder)
    assert tree.semantics.category == "Table"
    for leaf in tree.leaves():  # triangles with v/vt/vn, quads with v//vn and -k, polygons in groups
        vertices, faces = leaf.mesh
        assert vertices.shape == (8, 3) and faces.shape == (12, 3) and faces.min() == 0 and faces.max() == 7
    np.testing.assert_allclose(leaves_by_id(tree)[5].box[:6], [0.4, 0.36, 0.2, 0.05, 0.72, 0.05], atol=1e-9)
    assert read_shape(folder / "result.json").has_geometry  # the file, with its folder's textured_objs/


def test_objs_folder_wins_over_textured_objs(tmp_path):
    folder = tmp_path / "2001"
    shutil.copytree(FIXTURES / "mobility" / "2001", folder)
    (folder / "objs").mkdir()
    for name in ("original-1", "original-2", "original-3"):
        (folder / "objs" / f"{name}.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert all(leaf.mesh[0].shape == (3, 3) for leaf in read_partnet(folder).leaves())


@pytest.mark.parametrize(
    "text, reason",
    [
        (None, "objs/new-2.obj: no such file"),
        ("", "objs/new-2.obj: no triangles in file"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles in file (its 3 vertices are all unreferenced)"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n", "a face refers to a vertex out of range (the file has 3)"),
        ("v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n", "1 vertices have NaN or infinite coordinates"),
    ],
)
def test_a_bad_part_is_one_line_naming_shape_part_and_reason(tmp_path, text, reason):
    folder = tmp_path / "1001"
    shutil.copytree(FIXTURES / "v0" / "1001", folder)
    target = folder / "objs" / "new-2.obj"
    target.unlink() if text is None else target.write_text(text)
    with pytest.raises(PartMeshError) as info:
        read_partnet(folder)
    assert info.value.leaf == "chair/chair_base/regular_leg_base/leg (id 7)"
    assert reason in str(info.value) and "\n" not in str(info.value) and str(info.value).startswith(str(folder))


def test_nan_in_a_vertex_no_face_uses_is_harmless(tmp_path):
    folder = tmp_path / "1001"
    shutil.copytree(FIXTURES / "v0" / "1001", folder)
    path = folder / "objs" / "new-0.obj"
    path.write_text(path.read_text().replace("v -0.175000 0.000000 0.175000", "v nan nan nan", 1))
    assert "nan" in path.read_text()  # a leg's vertex, unused by the seat's faces
    assert leaves_by_id(read_partnet(folder))[3].mesh[0].shape == (8, 3)


def test_bad_fixture_is_rejected_under_its_part(tmp_path):
    outcome = process_shape(str(FIXTURES / "bad" / "3001"), Params(), str(tmp_path / "cache"))
    assert outcome["status"] == "rejected"
    (rejection,) = outcome["rejections"]
    assert rejection["check"] == "unreadable"
    assert rejection["node"] == "chair/chair_base/regular_leg_base/leg (id 7)"
    assert rejection["reason"].startswith("objs/new-2.obj: a face refers to a vertex out of range")


def test_mixed_folder_needs_a_category():
    with pytest.raises(InputError) as info:
        plan_shapes(FIXTURES / "mixed")
    assert "3 categories (Chair 1, StorageFurniture 1, Table 1): pass --category" in str(info.value)
    folders, skipped = plan_shapes(FIXTURES / "mixed", "Chair")
    assert [os.path.basename(f) for f in folders] == ["4001"]
    assert skipped == [("4002", "Table"), ("4003", "StorageFurniture")]
    with pytest.raises(InputError, match=r"no Lamp shapes \(found Chair 1, StorageFurniture 1, Table 1\)"):
        plan_shapes(FIXTURES / "mixed", "Lamp")


def test_mixed_folder_refused_in_one_line_without_category(tmp_path):
    result = CliRunner().invoke(preprocess_command, [str(FIXTURES / "mixed"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and "pass --category" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_preprocess_category_and_split(tmp_path):
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"val": ["4001"], "test": ["9999", "4002"]}))
    out = tmp_path / "out"
    args = [str(FIXTURES / "mixed"), "--out", str(out), "--category", "Chair", "--split", str(split), "--workers", "1"]
    result = CliRunner().invoke(preprocess_command, args)
    assert result.exit_code == 0, result.output
    assert "skipped 2 shapes not of category Chair: StorageFurniture 1 (4003); Table 1 (4002)" in result.output
    assert "warning: --split lists 1 ids of no shape" in result.output and "9999" in result.output
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["split"] == {"4001": "val"}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["shapes_in"] == 1 and summary["shapes_written"] == 1
    assert summary["shapes_skipped"] == {"StorageFurniture": 1, "Table": 1}


def test_split_lists(tmp_path):
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "train_no_other_less_than_10_parts.txt").write_text("1\n2\n\n")
    (tmp_path / "lists" / "test_no_other_less_than_10_parts.txt").write_text("3\n")
    (tmp_path / "val.txt").write_text("4\n")
    assert read_splits([tmp_path / "lists", tmp_path / "val.txt"]) == {
        "1": "train",
        "2": "train",
        "3": "test",
        "4": "val",
    }
    (tmp_path / "other.json").write_text('{"train": [1], "test": [1]}')
    with pytest.raises(InputError, match="shape 1 is listed as test and as train"):
        read_splits([tmp_path / "other.json"])
    (tmp_path / "ids.txt").write_text("1\n")
    with pytest.raises(InputError, match="must start with train, val, test"):
        read_splits([tmp_path / "ids.txt"])


HOLDER = """
import sys, time
from acapkit.io.locks import output_lock
with output_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_a_second_run_into_a_held_folder_is_refused(tmp_path):
    out = tmp_path / "out"
    preprocess(FIXTURES / "bad", out, Params(), workers=1)  # claims and marks the folder
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(InputError) as info:
            preprocess(FIXTURES / "bad", out, Params(), workers=1)
        assert f"another acapkit preprocess (pid {holder.pid}) is writing this folder" in str(info.value)
    finally:
        holder.send_signal(signal.SIGKILL)  # a crash: the kernel releases the lock
        holder.wait()
    with output_lock(out):
        pass
    assert preprocess(FIXTURES / "bad", out, Params(), workers=1)["shapes_in"] == 1


def _referenced_counts(path):
    """Vertices an OBJ file's faces use, counted by a plain reading of its lines."""
    n, used = 0, set()
    for line in path.read_text().splitlines():
        tokens = line.split()
        if tokens[:1] == ["v"]:
            n += 1
        elif tokens[:1] == ["f"]:
            for token in tokens[1:]:
                index = int(token.split("/")[0])
                used.add(index - 1 if index > 0 else n + index)
    return len(used)


@pytest.mark.skipif(not SAMPLES.is_dir(), reason="no ../shared/partnet-samples")
@pytest.mark.parametrize("shape_id", ["32354", "24152", "45940"])
def test_real_partnet_mobility_shapes(shape_id):
    folder = SAMPLES / shape_id
    tree = read_partnet(folder)
    assert tree.leaves() and all(leaf.mesh is not None for leaf in tree.leaves())
    objs = {leaf.id: json_objs for leaf, json_objs in _leaf_objs(folder, tree)}
    for leaf in tree.leaves():
        expected = sum(_referenced_counts(folder / "textured_objs" / f"{obj}.obj") for obj in objs[leaf.id])
        assert len(leaf.mesh[0]) == expected
        assert leaf.mesh[1].max() == len(leaf.mesh[0]) - 1


def _leaf_objs(folder, tree):
    data = json.loads((folder / "result_after_merging.json").read_text())
    found = {}

    def walk(node):
        if not node.get("children"):
            found[node["id"]] = node.get("objs", [])
        for child in node.get("children", []):
            walk(child)

    walk(data[0])
    return [(leaf, found[leaf.id]) for leaf in tree.leaves()]
