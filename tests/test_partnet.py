import json
import os

import numpy as np
import pytest
from partnet_shapes import LEG_CENTERS, chair_hierarchy, leaf, leg_base, node, seat_vertices, write_chair

from acapkit.errors import InputError, MeshReadError
from acapkit.geometry.boxes import fit_obb
from acapkit.parts.partnet import find_result_file, read_partnet, read_shape
from acapkit.parts.relations import detect_relations
from acapkit.parts.tree import validate_tree

EXAMPLE = os.path.join(os.path.dirname(__file__), "fixtures", "structurenet_chair.json")


def test_reads_hierarchy_labels_and_meshes(tmp_path):
    tree = read_partnet(write_chair(str(tmp_path / "1234")))
    assert tree.source == str(tmp_path / "1234")
    assert tree.semantics.category == "Chair"
    labels = [n.full_label for n in tree.nodes()]
    assert labels[:4] == [
        "chair",
        "chair/chair_back",
        "chair/chair_back/back_surface",
        "chair/chair_back/back_surface/back_single_surface",
    ]
    assert labels.count("chair/chair_base/regular_leg_base/leg") == 4
    assert [n.id for n in tree.nodes()] == [0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13]
    assert [n.semantic_id for n in tree.nodes()][:4] == [1, 9, 16, 17]
    assert tree.has_geometry
    assert all(n.mesh is None for n in tree.nodes() if not n.is_leaf)
    seat = next(n for n in tree.leaves() if n.label == "seat_single_surface")
    assert seat.mesh[0].shape == (16, 3) and seat.mesh[1].shape == (24, 3)  # two OBJs, unioned
    assert seat.mesh[1].max() == 15
    assert validate_tree(tree) == []


def test_every_node_gets_a_box(tmp_path):
    tree = read_partnet(write_chair(str(tmp_path / "1")))
    legs = leg_base(tree).children
    for leg, center in zip(legs, LEG_CENTERS):
        np.testing.assert_allclose(leg.box[:6], [*center, 0.05, 0.4, 0.05], atol=1e-9)
    seat = next(n for n in tree.nodes() if n.label == "chair_seat")
    np.testing.assert_allclose(seat.box, fit_obb(seat_vertices()).to_structurenet(), atol=1e-9)
    # the root box holds the whole chair: legs from y = 0 to the back's top at 1.05
    np.testing.assert_allclose(tree.root.box[:6], [0, 0.525, 0, 0.5, 1.05, 0.5], atol=1e-9)


def test_result_json_is_the_fallback_and_merging_is_preferred(tmp_path):
    folder = write_chair(str(tmp_path / "a"), result_file="result.json")
    assert find_result_file(folder).endswith("result.json")
    assert len(read_partnet(folder).nodes()) == 13
    merged = chair_hierarchy()
    merged["children"] = merged["children"][:2]
    with open(os.path.join(folder, "result_after_merging.json"), "w") as fh:
        json.dump([merged], fh)
    assert find_result_file(folder).endswith("result_after_merging.json")
    assert [n.label for n in read_partnet(folder).root.children] == ["chair_back", "chair_seat"]


def test_missing_obj_names_leaf_and_file(tmp_path):
    folder = write_chair(str(tmp_path / "7"))
    os.remove(os.path.join(folder, "objs", "new-12.obj"))
    with pytest.raises(MeshReadError) as info:
        read_partnet(folder)
    message = str(info.value)
    assert message.startswith(folder + ": ")
    assert "chair/chair_base/regular_leg_base/leg (id 12)" in message
    assert "objs/new-12.obj: no such file" in message


def test_malformed_json_and_layouts(tmp_path):
    folder = tmp_path / "9"
    folder.mkdir()
    with pytest.raises(InputError, match="no result_after_merging.json or result.json"):
        read_partnet(folder)
    (folder / "result.json").write_text('[{"id": 0, "name": "chair",]')
    with pytest.raises(InputError, match=r"result.json: malformed JSON \(line 1, column"):
        read_partnet(folder)
    (folder / "result.json").write_text('{"id": 0, "name": "chair"}')
    with pytest.raises(InputError, match="expected a list holding one root object"):
        read_partnet(folder)
    (folder / "result.json").write_text('[{"id": 0, "text": "Chair"}]')
    with pytest.raises(InputError, match="'name' must be a string"):
        read_partnet(folder)
    with pytest.raises(InputError, match="no such folder"):
        read_partnet(tmp_path / "nope")


@pytest.mark.parametrize("objs, message", [(["../../etc/passwd"], "bad obj name"), ("new-1", "'objs' must be a list")])
def test_bad_obj_entries(tmp_path, objs, message):
    folder = str(tmp_path / "5")
    write_chair(folder, node(0, "chair", [leaf(1, "chair_seat", objs)]))
    with pytest.raises(InputError, match=message):
        read_partnet(folder)


def test_unknown_unlabeled_and_empty_parts_are_rejected_by_validation(tmp_path):
    hierarchy = chair_hierarchy()
    hierarchy["children"][0]["children"].append(leaf(20, "back_wing", ["new-3"]))
    hierarchy["children"][1]["children"].append(leaf(21, "other", ["new-6"]))
    hierarchy["children"][2]["children"].append(leaf(22, "chair_arm", []))
    tree = read_partnet(write_chair(str(tmp_path / "3"), hierarchy))
    assert leg_base(tree).box is not None
    found = {(r.check, r.node) for r in validate_tree(tree)}
    assert found == {
        ("unlabeled", "chair/chair_seat/other (id 21)"),
        ("unknown_label", "chair/chair_back/back_wing (id 20)"),
        ("unknown_label", "chair/chair_base/chair_arm (id 22)"),
        ("empty_leaf", "chair/chair_base/chair_arm (id 22)"),
    }


def test_unknown_category_reads_without_semantics(tmp_path):
    tree = read_partnet(write_chair(str(tmp_path / "4"), node(0, "sofa", [leaf(1, "cushion", ["new-6"])])))
    assert tree.semantics is None
    assert [r.check for r in validate_tree(tree)] == ["unknown_label"]
    with pytest.raises(InputError, match="unknown category"):
        read_partnet(tmp_path / "4", semantics="Sofa")


def test_relations_of_the_chair(tmp_path):
    tree = detect_relations(read_partnet(write_chair(str(tmp_path / "6"))))
    # back rests on the seat, the seat on the base; the back does not touch the legs
    assert [(e.part_a, e.part_b, e.type) for e in tree.root.edges] == [(0, 1, "ADJ"), (1, 2, "ADJ")]
    edges = leg_base(tree).edges
    pairs = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    for kind in ("ROT_SYM", "TRANS_SYM", "REF_SYM"):
        assert [(e.part_a, e.part_b) for e in edges if e.type == kind] == pairs
    assert not any(e.type == "ADJ" for e in edges)  # 0.35 apart


def test_read_shape_dispatches_on_folder_or_file(tmp_path):
    write_chair(str(tmp_path / "8"))
    assert read_shape(tmp_path / "8").has_geometry
    assert not read_shape(EXAMPLE).has_geometry
    with pytest.raises(InputError, match="no such file or folder"):
        read_shape(tmp_path / "missing")


@pytest.mark.parametrize(
    "text, vertices, faces",
    [
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 9 9 9\nf 1 2 3\n", 4, [[0, 1, 2]]),  # an unused vertex is kept
        ("v 0 0 0 1 0 0\nv 1 0 0 1 0 0\nv 0 1 0 1 0 0\nf -3 -2 -1\n", 3, [[0, 1, 2]]),  # colours, relative
        ("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2/1/1 3//1 4\n", 4, [[0, 1, 2], [0, 2, 3]]),
        ("o a\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\no b\nv 5 0 0\nv 6 0 0\nv 5 1 0\nusemtl m\nf -3 -2 -1 # c\r\n",
         6, [[0, 1, 2], [3, 4, 5]]),
    ],
)
def test_obj_files_are_read_in_file_order(tmp_path, text, vertices, faces):
    import trimesh

    from acapkit.io.meshes import load_mesh

    path = tmp_path / "part.obj"
    path.write_text(text)
    v, f = load_mesh(path)
    assert v.shape == (vertices, 3) and f.tolist() == faces
    if "usemtl" not in text and "/" not in text:  # trimesh splits materials, mixes up v/vt/vn forms
        mesh = trimesh.load(path, process=False, maintain_order=True, force="mesh")
        np.testing.assert_array_equal(v, mesh.vertices)
        assert {tuple(np.roll(t, -int(np.argmin(t)))) for t in f} == {
            tuple(np.roll(t, -int(np.argmin(t)))) for t in mesh.faces
        }


@pytest.mark.parametrize(
    "text, reason",
    [
        ("v 0 0 0\nv 1 0 0\n", "no triangles in file"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", "a face refers to a vertex out of range (the file has 3)"),
        ("v 0 0 0\nv 1 0 x\nv 0 1 0\nf 1 2 3\n", "malformed vertex line"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "a face with 2 vertices"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 nan\nf 1 2 3\n", "1 vertices have NaN or infinite coordinates"),
    ],
)
def test_bad_obj_files_name_the_file_and_reason(tmp_path, text, reason):
    from acapkit.io.meshes import load_mesh

    path = tmp_path / "bad.obj"
    path.write_text(text)
    with pytest.raises(MeshReadError) as info:
        load_mesh(path)
    assert str(info.value).startswith(f"{path}: {reason}")
