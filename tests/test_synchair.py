import json
import math
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

from acapkit.cli import main
from acapkit.datasets import synchair as sc
from acapkit.datasets.synchair.geometry import _tessellation
from acapkit.errors import InputError
from acapkit.geometry import acap
from acapkit.geometry import deformations as deform
from acapkit.geometry.proximity import points_to_mesh_distance
from acapkit.geometry.template import box_mesh, get_template
from acapkit.io.meshes import load_mesh
from acapkit.parts.partnet import read_partnet
from acapkit.parts.relations import detect_relations
from acapkit.parts.semantics import load_semantics
from acapkit.parts.tree import MAX_CHILDREN, validate_tree, walk
from acapkit.parts.tree_distance import tree_distance

SEMANTICS = load_semantics("SynChair")


def sid(back, legs, arms):
    """Structure id from a back type name, a leg style and arms."""
    return next(s.id for s in sc.STRUCTURES if (s.back.name, s.legs, s.arms) == (back, legs, arms))


def signed_volume(vertices, faces):
    v = vertices[faces]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)


@pytest.fixture(scope="module")
def small_set(tmp_path_factory):
    """Two runs of the same small selection (one in-process, one with 2 workers)."""
    out = tmp_path_factory.mktemp("synchair")
    args = dict(structures=[0, sid("hbars3_top", "h_stretcher", False), 53], variations=3)
    first = sc.generate(str(out / "a"), workers=1, **args)
    sc.generate(str(out / "b"), workers=2, **args)
    return out, first


# -- structures -----------------------------------------------------------------------------


def test_54_structures_with_stable_ids_names_and_parsing():
    assert len(sc.STRUCTURES) == 54 and [s.id for s in sc.STRUCTURES] == list(range(54))
    assert len({s.name for s in sc.STRUCTURES}) == 54
    assert sc.STRUCTURES[0].name == "vbars3_posts-plain-noarms"
    assert sc.STRUCTURES[17].name == "vbars5_full-box_stretcher-arms"
    assert sc.STRUCTURES[53].name == "panel_full-box_stretcher-arms"
    assert sc.parse_structures("5-7, 0,panel_full-box_stretcher-arms,6") == [0, 5, 6, 7, 53]
    for bad in ("54", "3-1", "x", "", "1-99"):
        with pytest.raises(ValueError, match="--structures"):
            sc.parse_structures(bad)


def test_trees_are_pairwise_different_and_valid():
    trees = [sc.structure_tree(s) for s in sc.STRUCTURES]
    canonical = {json.dumps(t, sort_keys=True) for t in trees}
    assert len(canonical) == 54
    # different as hierarchies of labels, not only by their edges
    for a in range(54):
        for b in range(a + 1, 54):
            assert tree_distance(trees[a], trees[b]) > 0, (a, b)
    for s, tree in zip(sc.STRUCTURES, trees):
        leaves = sc.tree_leaves(tree)
        assert all(full in SEMANTICS and SEMANTICS.is_leaf(full) for full, _ in leaves)
        assert len({role for _, role in leaves}) == len(leaves)  # one obj name per leaf

        def check(node):
            assert len(node.get("children", [])) <= MAX_CHILDREN
            for e in node.get("edges", []):
                assert 0 <= e["part_a"] < e["part_b"] < len(node["children"])
            for child in node.get("children", []):
                check(child)

        check(tree)
        counts = sc.structure_counts(s)
        assert counts["leg"] == 4 and counts["chair_seat"] == 1
        assert counts.get("armrest", 0) == (2 if s.arms else 0)
        assert counts.get("bar_stretcher", 0) == {"plain": 0, "h_stretcher": 3, "box_stretcher": 4}[s.legs]
        assert counts[sc.SURFACES[s.back.surface]] == s.back.count


# -- parameters and split -------------------------------------------------------------------


def test_parameters_are_deterministic_in_range_and_prefix_stable():
    a = sc.geometry_parameters(42, seed=0)
    assert a == sc.geometry_parameters(42, seed=0)
    assert list(a) == list(sc.PARAMETER_NAMES)
    assert a != sc.geometry_parameters(43, seed=0) and a != sc.geometry_parameters(42, seed=1)
    for g in range(200):
        values = sc.geometry_parameters(g)
        for p in sc.PARAMETERS:
            assert p.low <= values[p.name] <= p.high
            assert values[p.name] == round(values[p.name], 6)


def test_split_is_3_to_1_balanced_and_seeded():
    shapes = sc.plan_shapes()
    assert len(shapes) == 10800
    for seed in (0, 5):
        test = np.array([[sc.split_of(s, g, seed) == "test" for g in range(200)] for s in range(54)])
        assert test.sum() == 2700 and (~test).sum() == 8100
        assert (test.sum(axis=1) == 50).all()  # every structure: 150 train, 50 test
        assert set(test.sum(axis=0)) <= {13, 14}  # every geometry: 40 or 41 train structures
    assert any(sc.split_of(s, g, 0) != sc.split_of(s, g, 5) for s, g in shapes[:100])


def test_geometry_split_holds_out_whole_geometries_70_10_20():
    for seed in (0, 5):
        split = np.array([[sc.split_of(s, g, seed, "geometry") for g in range(200)] for s in range(54)])
        assert (split == split[0]).all()  # every structure: the same geometry ids in each split
        for name, fraction in (("train", 0.7), ("val", 0.1), ("test", 0.2)):
            assert ((split == name).sum(axis=1) == fraction * 200).all(), name
            for block in range(20):  # and in every block of ten geometry ids
                assert (split[0, 10 * block : 10 * block + 10] == name).sum() == fraction * 10
        test = split == "test"
        a_rows, b_cols = np.nonzero(test)
        # every test pair (A, B): the shape (structure of A, geometry of B) is a test shape
        assert test[np.ix_(np.unique(a_rows), np.unique(b_cols))].all()
        assert not ((split == "val")[:, test[0]]).any()  # a held-out geometry is in one split
    assert sc.split_of(3, 7, 0) == sc.split_of(3, 7, 0, "shape")  # the default is today's split
    assert [sc.split_of(0, g, 0, "geometry") for g in range(200)] != [sc.split_of(0, g, 5, "geometry")
                                                                     for g in range(200)]  # fmt: skip
    with pytest.raises(InputError, match="--split"):
        sc.split_of(0, 0, 0, "structure")


def test_cli_split_geometry_is_written_into_the_index_and_carried_into_the_shards(tmp_path):
    from acapkit.shards import open_shards
    from pipelines.preprocess import preprocess
    from pipelines.stages import Params

    out = tmp_path / "geometry"
    result = CliRunner().invoke(main, ["synchair", "--out", str(out), "--structures", "0,21", "--variations", "10",
                                       "--split", "geometry"])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "train/val/test  14 / 2 / 4" in result.stdout
    index = json.loads((out / sc.INDEX_FILE).read_text())
    assert index["split_rule"].startswith("geometry: per block of 10 geometry ids 7 train / 1 val / 2 test")
    assert all(e["split"] == sc.geometry_split(e["geometry"]) for e in index["shapes"])
    shape = CliRunner().invoke(main, ["synchair", "--out", str(tmp_path / "shape"), "--structures", "0,21",
                                      "--variations", "10", "-q", "--split", "shape"])  # fmt: skip
    default = CliRunner().invoke(main, ["synchair", "--out", str(tmp_path / "default"), "--structures", "0,21",
                                        "--variations", "10", "-q"])  # fmt: skip
    assert shape.exit_code == default.exit_code == 0
    assert (tmp_path / "shape" / sc.INDEX_FILE).read_bytes() == (tmp_path / "default" / sc.INDEX_FILE).read_bytes()
    # one shape of each split through the preprocess: the shards keep SynChair's own split, val included
    keep = {next(e["id"] for e in index["shapes"] if e["split"] == name and e["structure"] == 0): name
            for name in ("train", "val", "test")}  # fmt: skip
    for entry in index["shapes"]:
        if entry["id"] not in keep:
            shutil.rmtree(out / entry["id"])
    params = Params(registration={"report_samples": 2000, "samples": 8000}, relation_samples=512)
    preprocess(str(out), str(tmp_path / "shards"), params, workers=2, log=lambda *_: None)
    shards = open_shards(str(tmp_path / "shards"))
    assert {name: shards.split(name) for name in ("train", "val", "test")} == {n: [i] for i, n in keep.items()}


def test_subset_index_agrees_with_the_full_set(small_set):
    out, _ = small_set
    full = {e["id"]: e for e in sc.index_data(sc.plan_shapes())["shapes"]}
    with open(out / "a" / sc.INDEX_FILE) as fh:
        index = json.load(fh)
    assert index["format_version"] == sc.FORMAT_VERSION and len(index["structures"]) == 54
    assert len(index["shapes"]) == 9
    for entry in index["shapes"]:
        assert entry == full[entry["id"]]
        assert entry["parameters"] == sc.geometry_parameters(entry["geometry"])


# -- geometry -------------------------------------------------------------------------------


def test_round_section_keeps_flat_faces_and_puts_corners_on_the_arc():
    unit = get_template().vertices * 2.0
    bar = deform.round_section(unit * [0.04, 1.0, 0.02], 0.006, axis=1, half_extents=(0.02, 0.01))
    x, z = bar[:, 0], bar[:, 2]
    sides = np.isclose(np.abs(unit[:, 0]), 0.5) | np.isclose(np.abs(unit[:, 2]), 0.5)
    flat = sides & ((np.abs(unit[:, 0] * 0.04) <= 0.014) | (np.abs(unit[:, 2] * 0.02) <= 0.004))
    assert np.allclose(bar[flat], (unit * [0.04, 1.0, 0.02])[flat], rtol=0.0, atol=1e-16)
    corner = sides & ~flat
    assert corner.any()
    arc = np.hypot(np.abs(x[corner]) - 0.014, np.abs(z[corner]) - 0.004)
    assert np.allclose(arc, 0.006)
    # the reach at an offset is where the outline is
    reach = deform.rounded_reach(0.02, 0.01, 0.006, np.abs(z[corner]))
    assert np.allclose(reach, np.abs(x[corner]))


def test_round_section_maps_the_caps_smoothly_enough_for_acap():
    # the caps followed concentric copies of the outline, which kink along the diagonals:
    # a seat's one-ring fits decoded back only to 1.0e-2 of its diagonal (now 3.4e-3)
    seat = sc.Slab((0.0, 0.45, 0.0), (0.5, 0.03, 0.42), 0.01, 0.05).map(2.0 * get_template().vertices)
    T = get_template()
    assert acap.round_trip(acap.encode(seat, T, encoding="reference"), seat).max() < 5e-3


def test_contacts_and_clearances_hold_for_every_geometry():
    for g in range(200):
        geo = sc.ChairGeometry(sc.geometry_parameters(g))
        p = geo.params
        seat_bottom = p["seat_height"] - p["seat_thickness"]
        for role, shape in geo.shapes.items():
            assert min(shape.size) > 0.005, (g, role)
        leg = geo.shapes["leg_fl"]
        assert math.isclose(leg.center[1] + leg.size[1] / 2.0, seat_bottom, abs_tol=1e-12)
        # the leg's top section and the posts' feet lie on the flat part of the seat
        for shape in (leg, geo.shapes["back_post_l"], geo.shapes["armsupport_l"]):
            inset = p["seat_width"] / 2.0 - (shape.center[0] + shape.size[0] / 2.0)
            assert inset >= p["seat_edge_radius"] and inset >= (1 - 1 / math.sqrt(2)) * p["seat_corner_radius"]
        front = geo.shapes["stretcher_front"]
        assert front.center[1] + front.size[1] / 2.0 < seat_bottom
        side = geo.shapes["stretcher_side_l"]
        assert front.center[1] - side.center[1] - side.size[1] >= p["stretcher_rise"] - 1e-12
        armrest, support = geo.shapes["armrest_l"], geo.shapes["armsupport_l"]
        assert armrest.center[2] - armrest.size[2] / 2.0 < support.center[2] - support.size[2] / 2.0
        for back in sc.BACK_TYPES:  # siblings that must not touch keep clear gaps
            bars = [geo.shapes[r] for r in sc.back_surface_parts(back) if r in geo.shapes]
            if back.surface == "vbars":
                xs = sorted(b.center[0] for b in bars)
                assert xs[-1] + bars[0].size[0] / 2.0 < geo.half_width - p["post_width"] - 0.012
            if back.surface == "hbars":
                ys = sorted(b.center[1] for b in bars)
                assert min(np.diff(ys)) - p["bar_width"] > 0.012


def test_symmetric_copies_are_exact_and_faces_stay_outward():
    geo = sc.ChairGeometry(sc.geometry_parameters(3))
    for tess in (sc.template_tessellation(), sc.remesh_tessellation()):
        for role in geo.roles:
            assert signed_volume(geo.vertices(role, tess), tess.faces) > 0, (tess.name, role)
        fl = geo.vertices("leg_fl", tess)
        for role, signs in (("leg_fr", [-1, 1, 1]), ("leg_rl", [1, 1, -1]), ("leg_rr", [-1, 1, -1])):
            copy = geo.vertices(role, tess)
            assert np.array_equal(np.sort(copy, axis=0), np.sort(fl * signs, axis=0))
        t = sc.template_tessellation()
        # vertex i of the copy is the mirror of the original's mirrored template vertex
        assert np.array_equal(geo.vertices("armrest_r", t), geo.vertices("armrest_l", t)[t.mirrors[(0,)]] * [-1, 1, 1])


def test_remesh_gives_the_same_surfaces_on_another_tessellation():
    """Both tessellations sample one surface: their vertices lie on a fine (90-segment)
    build of each part, within the fine mesh's own chord error."""
    geo = sc.ChairGeometry(sc.geometry_parameters(11))
    template, other = sc.template_tessellation(), sc.remesh_tessellation()
    assert len(other.unit) == 3458 and len(other.faces) == 6912
    fine = _tessellation("fine", *box_mesh(90, 0.5))
    for role in ("seat", "leg_rr", "back_post_r", "back_hbars_top_1", "back_panel_full", "armrest_l"):
        reference = geo.vertices(role, fine)
        extent = np.ptp(reference, axis=0).max()
        on_template = points_to_mesh_distance(geo.vertices(role, template)[::9], reference, fine.faces)
        on_other = points_to_mesh_distance(geo.vertices(role, other)[::5], reference, fine.faces)
        assert on_template.max() < 1e-12 and on_other.max() < 5e-4 * extent, (role, on_other.max() / extent)


# -- written output -------------------------------------------------------------------------


def test_output_is_byte_identical_and_hard_linked(small_set):
    out, summary = small_set
    assert summary["shapes"] == 9 and summary["copied"] == 0
    files = {}
    for run in ("a", "b"):
        for root, _, names in os.walk(out / run):
            for name in names:
                path = os.path.join(root, name)
                with open(path, "rb") as fh:
                    files.setdefault(os.path.relpath(path, out / run), []).append(fh.read())
    assert all(len(v) == 2 and v[0] == v[1] for v in files.values())
    shapes = sorted(n for n in os.listdir(out / "a") if (out / "a" / n).is_dir() and n != sc.POOL_DIR)
    assert shapes[0] == "s00_g0000" and len(shapes) == 9
    seat = out / "a" / "s53_g0002" / "objs" / "seat.obj"
    pooled = out / "a" / sc.POOL_DIR / "g0002" / "seat.obj"
    assert os.stat(seat).st_ino == os.stat(pooled).st_ino and os.stat(seat).st_nlink == 4


def test_leaves_have_the_template_topology_and_read_as_partnet(small_set):
    out, _ = small_set
    template = get_template()
    tree = read_partnet(out / "a" / "s53_g0001", "SynChair")
    assert validate_tree(tree) == []
    assert tree.semantics.category == "SynChair"
    for leaf in tree.leaves():
        vertices, faces = leaf.mesh
        assert vertices.shape == (5402, 3) and np.array_equal(faces, template.faces)
        assert signed_volume(vertices, faces) > 0


def test_same_geometry_gives_the_same_part_sizes_across_structures(small_set):
    out, _ = small_set
    boxes = {}
    for name in ("s00_g0001", "s26_g0001", "s53_g0001", "s53_g0002"):
        tree = read_partnet(out / "a" / name, "SynChair")
        boxes[name] = {}
        for node, _ in walk(tree.root):
            if node.is_leaf:
                boxes[name].setdefault(node.full_label, []).append(node.box)
    for label in ("chair/chair_seat", "chair/chair_base/leg", "chair/chair_back/back_frame/back_frame_vertical_bar"):
        reference = np.array(boxes["s00_g0001"][label])
        for name in ("s26_g0001", "s53_g0001"):
            assert np.array_equal(np.array(boxes[name][label]), reference)
        assert not np.allclose(np.array(boxes["s53_g0002"][label]), reference)
    top = "chair/chair_back/back_frame/back_frame_horizontal_bar"
    assert np.array_equal(boxes["s26_g0001"][top][0], boxes["s53_g0001"][top][0])


def test_remesh_writes_other_tessellations(tmp_path):
    sc.generate(str(tmp_path), structures=[53], variations=1, remesh=True)
    with open(tmp_path / sc.INDEX_FILE) as fh:
        assert json.load(fh)["tessellation"] == {"name": "graded24", "vertices": 3458, "faces": 6912}
    for name in os.listdir(tmp_path / "s53_g0000" / "objs"):
        vertices, faces = load_mesh(tmp_path / "s53_g0000" / "objs" / name)
        assert vertices.shape == (3458, 3) and signed_volume(vertices, faces) > 0


def intended(tree):
    """``{full label: [set of (a, b, type)]}`` of a symbolic tree's parents, in pre-order."""
    out = {}

    def visit(node, path):
        full = f"{path}/{node['label']}" if path else node["label"]
        if "children" in node:
            out.setdefault(full, []).append({(e["part_a"], e["part_b"], e["type"]) for e in node["edges"]})
            for child in node["children"]:
                visit(child, full)

    visit(tree, "")
    return out


@pytest.mark.parametrize(
    "structure,geometry",
    [(sid("vbars5_full", "box_stretcher", True), 4), (sid("hbars3_top", "h_stretcher", False), 1)],
)
def test_intended_adjacency_and_symmetry_are_detected(tmp_path, structure, geometry):
    """Every relation the generator builds is found; no ADJ it does not build is."""
    sc.generate(str(tmp_path), structures=[structure], variations=geometry + 1, limit=geometry + 1, workers=1)
    tree = detect_relations(read_partnet(tmp_path / sc.shape_id(structure, geometry), "SynChair"))
    want = intended(sc.structure_tree(sc.STRUCTURES[structure]))
    for node, _ in walk(tree.root):
        if node.is_leaf:
            continue
        got = {(e.part_a, e.part_b, e.type) for e in node.edges}
        expected = want[node.full_label].pop(0)
        assert expected <= got, (node.full_label, sorted(expected - got))
        assert {e for e in got if e[2] == "ADJ"} == {e for e in expected if e[2] == "ADJ"}, node.full_label


# -- command line ---------------------------------------------------------------------------


def test_cli_writes_shapes_preview_and_summary(tmp_path):
    out, grid = tmp_path / "out", tmp_path / "grid.png"
    result = CliRunner().invoke(main, ["synchair", "--out", str(out), "--structures", "1,52", "--variations",
                                       "2", "--preview", str(grid)])  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "wrote 4 shapes (2 structures, 2 geometries)" in result.stdout
    assert "train / test" in result.stdout and "preview" in result.stdout
    image = np.asarray(Image.open(grid).convert("RGB"))
    assert image.shape == (400, 400, 3) and (image != 255).any(axis=2).mean() > 0.05
    quiet = CliRunner().invoke(main, ["synchair", "--out", str(out), "--limit", "1", "-q"])
    assert quiet.exit_code == 0 and quiet.output == ""
    assert sorted(os.listdir(out))[0] == ".meshes" and (out / "s00_g0000" / sc.RESULT_FILE).is_file()
    validated = CliRunner().invoke(main, ["tree", "validate", "--category", "SynChair", "-q", str(out / "s52_g0001")])
    assert validated.exit_code == 0, validated.output


@pytest.mark.parametrize(
    "args,message",
    [
        (["--structures", "0,77"], "--structures: unknown structure '77'"),
        (["--variations", "0"], "--variations: must be at least 1, got 0"),
        (["--limit", "0"], "--limit: must be at least 1"),
    ],
)
def test_cli_bad_arguments_fail_with_one_line(tmp_path, args, message):
    result = CliRunner().invoke(main, ["synchair", "--out", str(tmp_path)] + args)
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"Error: {message}"), result.output
    assert os.listdir(tmp_path) == []


def test_cli_unwritable_output_fails_with_one_line(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = CliRunner().invoke(main, ["synchair", "--out", str(blocker / "out"), "--limit", "1"])
    assert result.exit_code == 1
    assert result.output.strip() == f"Error: {blocker / 'out'}: cannot write (Not a directory)"
