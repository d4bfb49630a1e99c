import copy
import json
import os

import numpy as np
import pytest
import trimesh

from acapkit.errors import InputError
from acapkit.geometry.boxes import Box, fit_obb
from acapkit.parts.semantics import load_semantics
from acapkit.parts.tree import (
    CHECKS,
    Edge,
    PartNode,
    PartTree,
    box_mesh,
    compute_boxes,
    format_tree,
    node_geometry,
    read_structurenet,
    tree_from_structurenet,
    tree_to_structurenet,
    validate_tree,
    write_structurenet,
)

EXAMPLE = os.path.join(os.path.dirname(__file__), "fixtures", "structurenet_chair.json")


def example_data():
    with open(EXAMPLE) as fh:
        return json.load(fh)


def box_leaf(label, center, size, node_id=None):
    mesh = trimesh.creation.box(extents=size)
    mesh.apply_translation(center)
    return PartNode(label, node_id, mesh=(np.asarray(mesh.vertices), np.asarray(mesh.faces)))


# -- StructureNet JSON ------------------------------------------------------------------


def test_example_round_trips_as_data_and_as_text(tmp_path):
    tree = read_structurenet(EXAMPLE)
    assert tree_to_structurenet(tree) == example_data()
    out = tmp_path / "out" / "chair.json"
    write_structurenet(tree, out)
    with open(EXAMPLE) as fh:
        assert out.read_text() == fh.read()  # key order, floats and spacing all kept
    assert os.listdir(out.parent) == ["chair.json"]  # no temporary file left


def test_example_labels_semantics_and_edges():
    tree = read_structurenet(EXAMPLE)
    assert tree.semantics.category == "Chair"  # guessed from the root label
    legs = [n for n in tree.nodes() if n.label == "leg"]
    assert len(legs) == 4
    assert {n.full_label for n in legs} == {"chair/chair_base/regular_leg_base/leg"}
    assert {n.semantic_id for n in legs} == {29}
    assert [n.label for n in tree.root.children] == ["chair_back", "chair_seat", "chair_base"]
    assert tree.root.edges[:2] == [Edge(0, 1, "ADJ"), Edge(1, 0, "ADJ")]
    base = legs and tree.root.children[2].children[0]
    assert len(base.edges) == 36 and {e.type for e in base.edges} == {"ROT_SYM", "TRANS_SYM", "REF_SYM"}
    assert all(e.params == () for e in base.edges)  # the example stores symmetries without params
    assert len(tree.leaves()) == 6 and not tree.has_geometry
    np.testing.assert_allclose(tree.root.obb.center, example_data()["box"][:3])


def test_unknown_keys_key_order_and_empty_lists_survive():
    data = {
        "label": "chair",
        "custom": {"note": [1, 2]},
        "id": 7,
        "children": [{"id": 8, "label": "chair_seat", "children": [], "edges": []}],
        "edges": [{"part_a": 0, "part_b": 0, "type": "ADJ", "params": []}],
    }
    out = tree_to_structurenet(tree_from_structurenet(copy.deepcopy(data)))
    assert out == data
    assert list(out) == list(data)
    assert list(out["children"][0]) == ["id", "label", "children", "edges"]


def test_symmetry_params_and_a_tree_built_in_code_are_written():
    root = PartNode("chair", 1, box=np.arange(12.0), children=[PartNode("chair_seat", 2), PartNode("chair_seat", 3)])
    root.edges = [Edge(0, 1, "TRANS_SYM", (0.5, 0.0, 0.0)), Edge(0, 1, "ROT_SYM", (0, 0, 0, 0, 1, 0, np.pi))]
    data = tree_to_structurenet(PartTree(root))
    assert list(data) == ["id", "label", "box", "children", "edges"]
    assert data["edges"][1] == {"part_a": 0, "part_b": 1, "type": "ROT_SYM", "params": [0, 0, 0, 0, 1, 0, np.pi]}
    assert data["children"][0] == {"id": 2, "label": "chair_seat"}
    assert tree_to_structurenet(tree_from_structurenet(data)) == data


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d.pop("label"), "'label' must be a string"),
        (lambda d: d["children"][2].update(box=[0.0] * 11), "node chair/chair_base: 'box' must be 12 numbers, got 11"),
        (lambda d: d["children"][0].update(box=[float("nan")] * 12), "chair/chair_back: 'box' holds NaN"),
        (lambda d: d["children"][0].update(box="0 0 0"), "'box' must be a list of numbers"),
        (lambda d: d.update(children={"label": "x"}), "'children' must be a list of objects"),
        (
            lambda d: d["edges"].append({"part_a": 0, "part_b": 3, "type": "ADJ"}),
            "end 3 is not a child index \\(0..2\\)",
        ),
        (lambda d: d["edges"].append({"part_a": 0, "part_b": 1, "type": "NEAR"}), "edge type 'NEAR' is not one of"),
        (
            lambda d: d["edges"].append({"part_a": 0, "part_b": 1, "type": "REF_SYM", "params": [1, 2]}),
            "edge REF_SYM needs 6 params, got 2",
        ),
        (lambda d: d.update(id=[1]), "'id' must be an integer or a string"),
    ],
)
def test_malformed_structurenet_names_node_and_reason(mutate, message):
    data = example_data()
    mutate(data)
    with pytest.raises(InputError, match=message) as info:
        tree_from_structurenet(data, source="shape.json")
    assert str(info.value).startswith("shape.json: ")


def test_read_structurenet_file_errors(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"label": "chair", "children": [}')
    with pytest.raises(InputError, match=r"bad.json: malformed JSON \(line 1, column"):
        read_structurenet(bad)
    with pytest.raises(InputError, match="cannot read file"):
        read_structurenet(tmp_path / "missing.json")
    top = tmp_path / "list.json"
    top.write_text("[]")
    with pytest.raises(InputError, match="the root must be a JSON object, got list"):
        read_structurenet(top)


def test_semantics_can_be_named_and_unknown_roots_get_none():
    tree = tree_from_structurenet(example_data(), semantics="SynChair")
    assert tree.semantics.category == "SynChair"
    leg = next(n for n in tree.nodes() if n.label == "leg")
    assert leg.semantic_id is None  # SynChair's legs sit directly under chair_base
    assert tree_from_structurenet({"label": "sofa"}).semantics is None


# -- geometry and boxes -------------------------------------------------------------------


def test_box_mesh_is_a_closed_outward_box():
    box = Box(np.array([1.0, 2.0, 3.0]), np.array([0.5, 1.0, 2.0]), np.eye(3))
    vertices, faces = box_mesh(box.to_structurenet())
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight
    assert mesh.volume == pytest.approx(1.0)  # positive: normals point out
    np.testing.assert_allclose(vertices, box.corners())


def test_internal_boxes_are_fitted_to_all_descendant_geometry():
    legs = [
        box_leaf("leg", (x, 0.2, z), (0.05, 0.4, 0.05)) for x, z in [(0.2, 0.2), (-0.2, 0.2), (-0.2, -0.2), (0.2, -0.2)]
    ]
    base = PartNode("regular_leg_base", children=legs)
    seat = box_leaf("chair_seat", (0, 0.425, 0), (0.5, 0.05, 0.5))
    tree = compute_boxes(PartTree(PartNode("chair", children=[PartNode("chair_base", children=[base]), seat])))
    np.testing.assert_allclose(legs[0].box[:6], [0.2, 0.2, 0.2, 0.05, 0.4, 0.05], atol=1e-9)
    np.testing.assert_allclose(base.box[:6], [0, 0.2, 0, 0.45, 0.4, 0.45], atol=1e-9)
    everything = np.concatenate([leaf.mesh[0] for leaf in tree.leaves()])
    np.testing.assert_allclose(tree.root.box, fit_obb(everything).to_structurenet(), atol=1e-12)
    np.testing.assert_allclose(tree.root.box[3:6], [0.5, 0.45, 0.5], atol=1e-9)


def test_box_only_tree_keeps_leaf_boxes_and_encloses_them():
    tree = read_structurenet(EXAMPLE)
    leaf_boxes = [leaf.box.copy() for leaf in tree.leaves()]
    compute_boxes(tree)
    for leaf, before in zip(tree.leaves(), leaf_boxes):
        np.testing.assert_array_equal(leaf.box, before)
    for node in tree.nodes():
        corners = np.concatenate([Box.from_structurenet(leaf.box).corners() for leaf in PartTree(node).leaves()])
        assert node.obb.contains(corners, tol=1e-6).all()
    # a single-leaf chain gets its leaf's box
    back = tree.root.children[0]
    np.testing.assert_allclose(back.box, back.children[0].children[0].box, atol=1e-6)


def test_node_geometry_unions_leaf_meshes_or_boxes():
    a = box_leaf("leg", (0, 0, 0), (1, 1, 1))
    b = box_leaf("leg", (3, 0, 0), (1, 1, 1))
    vertices, faces = node_geometry(PartNode("base", children=[a, b]))
    assert vertices.shape == (16, 3) and faces.shape == (24, 3)
    assert faces.min() == 0 and faces.max() == 15
    np.testing.assert_array_equal(vertices[faces[12:]], b.mesh[0][b.mesh[1]])
    boxed = PartNode("base", children=[PartNode("leg", box=np.r_[0, 0, 0, 1, 2, 3, 1, 0, 0, 0, 1, 0.0])])
    vertices, faces = node_geometry(boxed)
    assert np.ptp(vertices, axis=0) == pytest.approx([1, 2, 3])
    assert node_geometry(PartNode("empty")) is None


# -- filters ------------------------------------------------------------------------------


def chair(*children):
    return PartNode("chair", 0, children=list(children))


def checks_of(tree, **kw):
    return [r.check for r in validate_tree(tree, **kw)]


def test_example_passes_all_filters():
    assert validate_tree(read_structurenet(EXAMPLE)) == []  # its ids are all 0: no ids


def test_too_many_children():
    legs = [PartNode("leg", 10 + k, box=np.r_[k, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0]) for k in range(11)]
    tree = PartTree(
        chair(PartNode("chair_base", 1, children=[PartNode("regular_leg_base", 2, children=legs)])),
        semantics=load_semantics("Chair"),
    )
    rejections = validate_tree(tree)
    assert [r.check for r in rejections] == ["too_many_children"]
    assert str(rejections[0]) == "chair/chair_base/regular_leg_base (id 2): 11 children (at most 10)"
    assert validate_tree(tree, max_children=11) == []


def test_unknown_and_unlabeled_labels():
    box = np.r_[0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0]
    tree = PartTree(
        chair(
            PartNode("chair_back", 1, box=box),
            PartNode("other", 2, box=box),
            PartNode("wing", 3, box=box),
            PartNode("other_leaf", 4, box=box),
            PartNode(" ", 5, box=box),
        ),
        semantics=load_semantics("Chair"),
    )
    rejections = validate_tree(tree)
    assert [r.check for r in rejections] == ["unlabeled", "unlabeled", "unlabeled", "unknown_label"]
    assert rejections[3].node == "chair/wing (id 3)"
    assert rejections[3].reason == "label not in the Chair semantics"
    assert "unlabeled part 'other'" in str(rejections[0])


def test_no_semantics_is_a_rejection():
    tree = PartTree(PartNode("sofa", box=np.r_[0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0]))
    assert [str(r) for r in validate_tree(tree)] == ["sofa: no known category has root label 'sofa'"]


def test_empty_leaves():
    # with geometry: a leaf without triangles is empty
    full = box_leaf("chair_seat", (0, 0, 0), (1, 1, 1), node_id=1)
    empty = PartNode("chair_back", 2)
    no_faces = PartNode("chair_arm", 3, mesh=(np.zeros((0, 3)), np.zeros((0, 3), dtype=int)))
    tree = PartTree(chair(full, empty, no_faces), semantics=load_semantics("Chair"))
    rejections = validate_tree(tree)
    assert [r.node for r in rejections] == ["chair/chair_back (id 2)", "chair/chair_arm (id 3)"]
    assert {r.check for r in rejections} == {"empty_leaf"}
    # without geometry: a leaf without a box is empty
    tree = PartTree(chair(PartNode("chair_seat", 1)), semantics=load_semantics("Chair"))
    assert [str(r) for r in validate_tree(tree)] == ["chair/chair_seat (id 1): empty leaf (no box)"]


def test_duplicate_ids_and_id_cycles():
    box = np.r_[0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0]
    seat = PartNode("chair_seat", 5, children=[PartNode("seat_surface", 0, box=box)])
    tree = PartTree(chair(PartNode("chair_back", 5, box=box), seat), semantics=load_semantics("Chair"))
    rejections = validate_tree(tree)
    assert [r.check for r in rejections] == ["cycle", "duplicate_id"]
    assert rejections[0].reason == "id 0 repeats an ancestor's id"
    assert rejections[1].reason == "id 5 is also used by chair/chair_back"
    # "5" and 5 name the same PartNet part
    tree = PartTree(
        chair(PartNode("chair_back", 5, box=box), PartNode("chair_seat", "5", box=box)),
        semantics=load_semantics("Chair"),
    )
    assert checks_of(tree) == ["duplicate_id"]


def test_object_cycles_are_reported_and_do_not_hang():
    base = PartNode("chair_base", 1, box=np.r_[0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0])
    root = chair(base)
    leg_base = PartNode("regular_leg_base", 2, children=[root])  # the root under its own descendant
    base.children = [leg_base]
    tree = PartTree(root, semantics=load_semantics("Chair"))
    assert [n.label for n in tree.nodes()] == ["chair", "chair_base", "regular_leg_base"]
    rejections = validate_tree(tree)
    assert rejections[0].check == "cycle"
    assert rejections[0].node == "chair/chair_base/regular_leg_base (id 2)"
    assert "ancestor" in format_tree(tree).splitlines()[-1]


def test_rejections_come_in_check_order():
    box = np.r_[0, 0, 0, 1, 1, 1, 1, 0, 0, 0, 1, 0.0]
    many = [PartNode("leg", 100 + k, box=box) for k in range(12)]
    tree = PartTree(
        chair(PartNode("other", 1, box=box), PartNode("chair_base", 1, children=many), PartNode("chair_seat", 3)),
        semantics=load_semantics("Chair"),
    )
    found = checks_of(tree)
    assert found == sorted(found, key=CHECKS.index)
    assert set(found) == {"duplicate_id", "unlabeled", "unknown_label", "too_many_children", "empty_leaf"}


# -- text ---------------------------------------------------------------------------------


def test_format_tree_lists_nodes_boxes_and_edges():
    tree = read_structurenet(EXAMPLE)
    tree.root.edges.append(Edge(0, 2, "ROT_SYM", (0.0, 0.0, 0.0, 0.0, 1.0, 0.0, np.pi / 2)))
    lines = format_tree(tree).splitlines()
    assert lines[0].startswith("chair (id 0, semantic id 1)  center (0.007, 0.114, 0.106) size (0.630, 1.776, 0.576)")
    assert lines[1] == "  edge 0-1 ADJ"
    assert "  edge 0-2 ROT_SYM pivot (0.000, 0.000, 0.000) axis (0.000, 1.000, 0.000) angle 90.0 deg" in lines
    assert sum(line.strip().startswith(("0: leg", "1: leg", "2: leg", "3: leg")) for line in lines) == 4
    assert any(line.startswith("      3: leg (id 0, semantic id 29)") for line in lines)
    assert len(lines) == 1 + 5 + 12 + 36
