"""acapkit import-parts: folders of part meshes and GLB scenes -> PartNet shape folders."""

import collections
import functools
import json
import os
import re

import numpy as np
import pytest
import trimesh
from test_reliability_cli import error_line, invoke

from acapkit.cli import main
from acapkit.errors import InputError
from acapkit.io.meshes import save_mesh
from acapkit.parts import importer
from acapkit.parts.importer import import_parts, label_path_from_name, read_mapping
from acapkit.parts.partnet import read_partnet
from acapkit.parts.tree import validate_tree

LEG = "chair/chair_base/regular_leg_base/leg"
BACK = "chair/chair_back/back_surface/back_single_surface"
SEAT = "chair/chair_seat/seat_support"


@pytest.fixture
def run():
    return functools.partial(invoke, main)


def box(center, size, subdivisions=0):
    """A box part: ``(vertices (n, 3), faces (m, 3))``; each subdivision gives it more vertices."""
    mesh = trimesh.creation.box(extents=size)
    for _ in range(subdivisions):
        mesh = mesh.subdivide()
    return np.asarray(mesh.vertices) + center, np.asarray(mesh.faces)


def write_parts(folder, parts):
    """Write ``{file name: (vertices, faces)}`` into ``folder``; returns the folder."""
    os.makedirs(folder, exist_ok=True)
    for name, (vertices, faces) in parts.items():
        save_mesh(os.path.join(folder, name), vertices, faces)
    return str(folder)


def chair_parts():
    """Six parts in four formats, named by label path with both separators, legs numbered."""
    legs = {f"chair_base__regular_leg_base__leg_{k}.{ext}": box([x, 0.2, z], [0.05, 0.4, 0.05])
            for k, (x, z, ext) in enumerate([(-0.2, -0.2, "obj"), (0.2, -0.2, "ply"), (-0.2, 0.2, "stl"),
                                             (0.2, 0.2, "off")], start=1)}  # fmt: skip
    return {
        "chair_back.back_surface.back_single_surface.obj": box([0, 0.7, -0.22], [0.45, 0.6, 0.04], 1),
        "chair_seat.seat_support.ply": box([0, 0.42, 0], [0.45, 0.04, 0.45], 2),
        **legs,
    }


def full_labels(tree):
    return collections.Counter(leaf.full_label for leaf in tree.leaves())


def test_folder_of_parts_reads_back_with_labels_and_vertex_counts(tmp_path):
    parts = chair_parts()
    source = write_parts(tmp_path / "my_chair", parts)
    path = import_parts(source, tmp_path / "out")
    assert path == str(tmp_path / "out" / "my_chair")
    assert sorted(os.listdir(tmp_path / "out")) == ["my_chair"]  # nothing temporary left beside it
    tree = read_partnet(path, "Chair")
    assert full_labels(tree) == {LEG: 4, BACK: 1, SEAT: 1}
    assert validate_tree(tree) == []
    assert [node.id for node in tree.nodes()] == list(range(len(tree.nodes())))
    by_label = collections.defaultdict(list)
    for leaf in tree.leaves():
        by_label[leaf.full_label].append(len(leaf.mesh[0]))
    assert by_label[BACK] == [len(parts["chair_back.back_surface.back_single_surface.obj"][0])]
    assert by_label[SEAT] == [len(parts["chair_seat.seat_support.ply"][0])]
    assert by_label[LEG] == [8, 8, 8, 8]  # the STL welded back to a box's 8 corners
    legs = [leaf for leaf in tree.leaves() if leaf.full_label == LEG]
    assert np.allclose(legs[1].mesh[0].mean(axis=0), [0.2, 0.2, -0.2])  # leg_2, in numbered order
    with open(os.path.join(path, "result_after_merging.json")) as fh:
        root = json.load(fh)[0]
    assert (root["id"], root["name"], root["text"]) == (0, "chair", "Chair")


def test_labels_from_names():
    assert label_path_from_name("back_surface", "chair", "f") == ("back_surface",)
    assert label_path_from_name("chair_back.back_surface", "chair", "f") == ("chair_back", "back_surface")
    assert label_path_from_name("chair__chair_back__back_surface", "chair", "f") == ("chair_back", "back_surface")
    assert label_path_from_name("leg_12", "chair", "f") == label_path_from_name("leg.001", "chair", "f") == ("leg",)
    assert label_path_from_name("Back Surface", "chair", "f") == ("Back_Surface",)
    for bad in ("_1", "chair_back..seat", "chair"):
        with pytest.raises(InputError, match="^f: name"):
            label_path_from_name(bad, "chair", "f")


def test_plain_labels_go_under_the_root_and_are_warned_about(run, tmp_path):
    source = write_parts(tmp_path / "plain", {"seat.obj": box([0, 0.4, 0], [0.4, 0.05, 0.4]),
                                              "leg_1.obj": box([0, 0.2, 0], [0.05, 0.4, 0.05]),
                                              "leg_2.obj": box([0.3, 0.2, 0], [0.05, 0.4, 0.05])})  # fmt: skip
    result = run("import-parts", source, "-o", tmp_path / "out", "--id", "s1")
    assert result.exit_code == 0, result.output
    path = tmp_path / "out" / "s1"
    assert full_labels(read_partnet(path)) == {"chair/seat": 1, "chair/leg": 2}
    assert f"wrote {path}: 3 parts, 4 nodes" in result.stdout
    assert "  2: seat (id 3, not in semantics)" in result.stdout.replace("  center", "\n").splitlines()
    assert f"warning: {path}: chair/leg (id 1): label not in the Chair semantics" in result.stderr
    assert "against the Chair label set: has 3 problems for training" in result.stderr


def test_category_and_own_semantics_set_the_root(run, tmp_path):
    source = write_parts(tmp_path / "t", {"table.leg_1.obj": box([0, 0, 0], [0.1, 1, 0.1])})
    assert full_labels(read_partnet(import_parts(source, tmp_path / "out", "Table"))) == {"table/leg": 1}
    semantics = tmp_path / "Stool.txt"
    semantics.write_text("1 stool subcomponents\n2 stool/leg leaf\n")
    source = write_parts(tmp_path / "stool", {"leg_1.obj": box([0, 0, 0], [0.1, 1, 0.1])})
    result = run("import-parts", source, "-o", tmp_path / "out", "--semantics", semantics)
    assert result.exit_code == 0, result.output
    assert "against the Stool label set: passes" in result.stderr


@pytest.mark.parametrize("kind", ["json", "text"])
def test_mapping_gives_full_label_paths(tmp_path, kind):
    source = write_parts(tmp_path / "scan", {"part_a.obj": box([0, 0.2, 0], [0.05, 0.4, 0.05]),
                                             "part_b.ply": box([0, 0.4, 0], [0.4, 0.05, 0.4]),
                                             "part_c.obj": box([0, 1, 0], [0.1, 0.1, 0.1])})  # fmt: skip
    entries = {"part_a.obj": LEG, "part_b": SEAT.removeprefix("chair/")}
    if kind == "json":
        mapping = tmp_path / "labels.json"
        mapping.write_text(json.dumps(entries))
    else:
        mapping = tmp_path / "labels.txt"
        mapping.write_text("# file label\n\n" + "".join(f"{k}   {v}\n" for k, v in entries.items()))
    assert read_mapping(mapping) == entries
    warnings = []
    path = import_parts(source, tmp_path / "out", mapping=mapping, warn=warnings.append)
    assert full_labels(read_partnet(path)) == {LEG: 1, SEAT: 1}
    assert warnings == [f"{os.path.join(source, 'part_c.obj')}: not in the mapping, skipped"]


def test_mapping_inside_the_folder_is_not_a_skipped_part(tmp_path):
    source = write_parts(tmp_path / "scan", {"a.obj": box([0, 0, 0], [1, 1, 1])})
    (tmp_path / "scan" / "labels.txt").write_text(f"a.obj {LEG}\n")
    (tmp_path / "scan" / "a.mtl").write_text("newmtl x\n")
    (tmp_path / "scan" / "notes.md").write_text("hello\n")
    warnings = []
    import_parts(source, tmp_path / "out", mapping=tmp_path / "scan" / "labels.txt", warn=warnings.append)
    assert warnings == [f"{os.path.join(source, 'notes.md')}: not a part mesh (.obj, .ply, .stl, .off, .glb, .gltf), "
                        "skipped"]  # fmt: skip


def named_scene(path):
    """A GLB: ``chair_back`` (no mesh, moved up by 0.5) over ``back_single_surface`` under a
    ``back_surface`` node, two ``leg`` nodes and an unnamed group over ``seat_support``."""
    scene = trimesh.Scene()
    up = trimesh.transformations.translation_matrix([0, 0.5, 0])
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to="chair_back", matrix=up)
    scene.graph.update(frame_from="chair_back", frame_to="back_surface", matrix=np.eye(4))
    scene.graph.update(frame_from=scene.graph.base_frame, frame_to="chair_base", matrix=np.eye(4))
    scene.graph.update(frame_from="chair_base", frame_to="regular_leg_base", matrix=np.eye(4))
    meshes = {
        "back_single_surface": ("back_surface", box([0, 0.2, -0.2], [0.4, 0.4, 0.04], 1)),
        "leg_1": ("regular_leg_base", box([-0.2, 0.2, 0], [0.05, 0.4, 0.05])),
        "leg_2": ("regular_leg_base", box([0.2, 0.2, 0], [0.05, 0.4, 0.05])),
        "chair_seat.seat_support": (None, box([0, 0.42, 0], [0.4, 0.04, 0.4])),
    }
    for name, (parent, (vertices, faces)) in meshes.items():
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        scene.add_geometry(mesh, node_name=name, geom_name=f"mesh_{name}", parent_node_name=parent)
    path.write_bytes(scene.export(file_type="glb"))
    return str(path), meshes


def test_glb_scene_nodes_are_parts_under_their_named_parents(run, tmp_path):
    source, meshes = named_scene(tmp_path / "scene.glb")
    result = run("import-parts", source, "-o", tmp_path / "out")
    assert result.exit_code == 0, result.output
    tree = read_partnet(tmp_path / "out" / "scene")
    assert full_labels(tree) == {BACK: 1, LEG: 2, SEAT: 1}
    assert "against the Chair label set: passes" in result.stderr
    back = next(leaf for leaf in tree.leaves() if leaf.full_label == BACK)
    vertices, faces = meshes["back_single_surface"][1]
    assert np.allclose(back.mesh[0], vertices + [0, 0.5, 0])  # the parent's transform applied
    assert len(back.mesh[1]) == len(faces)
    mapping = tmp_path / "nodes.json"
    mapping.write_text(json.dumps({"leg_1": LEG, "leg_2": LEG}))
    warnings = []
    path = import_parts(source, tmp_path / "out", shape_id="legs", mapping=mapping, warn=warnings.append)
    assert full_labels(read_partnet(path)) == {LEG: 2}
    assert len(warnings) == 2 and all("not in the mapping, skipped" in w for w in warnings)


def write_text(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return str(path)


BAD_INPUTS = {
    "unreadable": ("garbage.ply", "not a mesh\x00\x01", "cannot read mesh"),
    "empty": ("empty.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no triangles in file"),
    "non-finite": ("nan.obj", "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "1 vertices have NaN or infinite coordinates"),
    "empty label": ("chair_back..seat.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
                    "name 'chair_back..seat' has an empty label"),
}  # fmt: skip


@pytest.mark.parametrize("case", BAD_INPUTS)
def test_bad_parts_are_one_line_naming_the_file(run, tmp_path, case):
    name, text, reason = BAD_INPUTS[case]
    write_parts(tmp_path / "in", {"leg_1.obj": box([0, 0, 0], [1, 1, 1])})
    bad = write_text(tmp_path / "in" / name, text)
    line = error_line(run("import-parts", tmp_path / "in", "-o", tmp_path / "out"))
    assert line.startswith(f"Error: {bad}: ") and reason in line, line
    assert not (tmp_path / "out").exists() or os.listdir(tmp_path / "out") == []


def test_bad_mappings_and_arguments(run, tmp_path):
    source = write_parts(tmp_path / "in", {"a.obj": box([0, 0, 0], [1, 1, 1])})
    mapping = write_text(tmp_path / "m.json", json.dumps({"a.obj": LEG, "gone.obj": LEG}))
    line = error_line(run("import-parts", source, "-o", tmp_path / "out", "--mapping", mapping))
    assert line == f"Error: {mapping}: entry 'gone.obj' names no part mesh in {source}"
    mapping = write_text(tmp_path / "m.txt", "a.obj chair//leg\n")
    line = error_line(run("import-parts", source, "-o", tmp_path / "out", "--mapping", mapping))
    assert line == f"Error: {mapping}: entry 'a.obj': label path 'chair//leg' has an empty label"
    mapping = write_text(tmp_path / "m2.txt", "a.obj\n")
    assert error_line(run("import-parts", source, "-o", tmp_path / "out", "--mapping", mapping)) == (
        f"Error: {mapping}:1: expected 'NAME full/label/path', got 'a.obj'"
    )
    missing = tmp_path / "missing"
    assert (
        error_line(run("import-parts", missing, "-o", tmp_path / "out")) == f"Error: {missing}: no such file or folder"
    )
    line = error_line(run("import-parts", source, "-o", tmp_path / "out", "--id", "../up"))
    assert line == "Error: --id: '../up' is not a folder name (no '/', not starting with '.')"
    empty = tmp_path / "nothing"
    empty.mkdir()
    assert error_line(run("import-parts", empty, "-o", tmp_path / "out")) == f"Error: {empty}: no parts to import"


def test_a_part_that_is_also_a_parent_is_refused(tmp_path):
    source = write_parts(tmp_path / "in", {"chair_back.obj": box([0, 0, 0], [1, 1, 1]),
                                           "chair_back.back_support.obj": box([0, 0, 0], [1, 1, 1])})  # fmt: skip
    with pytest.raises(InputError, match="puts a part under chair/chair_back, which .*chair_back.obj makes a part"):
        import_parts(source, tmp_path / "out")


def test_existing_folder_needs_force_and_only_a_shape_folder_is_replaced(run, tmp_path):
    source = write_parts(tmp_path / "s", {"leg_1.obj": box([0, 0, 0], [1, 1, 1])})
    path = import_parts(source, tmp_path / "out")
    line = error_line(run("import-parts", source, "-o", tmp_path / "out"))
    assert line == f"Error: {path}: already exists (--force replaces it)"
    write_parts(source, {"leg_2.obj": box([2, 0, 0], [1, 1, 1])})
    assert run("import-parts", source, "-o", tmp_path / "out", "--force", "-q").exit_code == 0
    assert full_labels(read_partnet(path)) == {"chair/leg": 2}
    assert sorted(os.listdir(tmp_path / "out")) == ["s"]
    other = tmp_path / "out2" / "s"
    write_text(other / "notes.txt", "mine")
    line = error_line(run("import-parts", source, "-o", tmp_path / "out2", "--force"))
    assert line == f"Error: {other}: holds files but no hierarchy file: not a shape folder, not replaced"


def test_a_failure_midway_leaves_no_folder(tmp_path, monkeypatch):
    source = write_parts(tmp_path / "s", chair_parts())
    real_save = importer.save_obj
    calls = []

    def save_then_fail(*args):
        calls.append(args[0])
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        real_save(*args)

    monkeypatch.setattr(importer, "save_obj", save_then_fail)
    with pytest.raises(OSError):
        import_parts(source, tmp_path / "out")
    assert len(calls) == 3 and os.listdir(tmp_path / "out") == []  # neither the folder nor its temporary
    monkeypatch.setattr(importer, "save_obj", real_save)
    path = import_parts(source, tmp_path / "out")
    before = full_labels(read_partnet(path))
    calls.clear()
    monkeypatch.setattr(importer, "save_obj", save_then_fail)
    with pytest.raises(OSError):
        import_parts(source, tmp_path / "out", force=True)
    assert os.listdir(tmp_path / "out") == ["s"] and full_labels(read_partnet(path)) == before  # the old one kept


def test_scene_errors_name_the_node(run, tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(), node_name="leg", geom_name="g_leg")
    scene.add_geometry(trimesh.creation.box(), node_name="seat", geom_name="g_seat")
    files = scene.export(file_type="gltf")
    gltf = json.loads(files["model.gltf"])
    for node in gltf["nodes"]:
        if node.get("name") == "seat":
            del node["name"]  # an unnamed node: trimesh names it by its index
    files["model.gltf"] = json.dumps(gltf).encode()
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    source = tmp_path / "model.gltf"
    line = error_line(run("import-parts", source, "-o", tmp_path / "out"))
    assert re.fullmatch(rf"Error: {re.escape(str(source))}: node '\d+': the node has no name \(its label\): name it, "
                        "or give a mapping", line), line  # fmt: skip
    not_a_scene = write_text(tmp_path / "part.obj", "v 0 0 0\n")
    line = error_line(run("import-parts", not_a_scene, "-o", tmp_path / "out"))
    assert line == f"Error: {not_a_scene}: expected a folder of part meshes or a .glb/.gltf scene"
