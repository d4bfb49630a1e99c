import json
import os

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from acapkit.geometry.proximity import closest_points_on_triangles, points_to_mesh_distance
from acapkit.geometry.sampling import sample_surface, surface_centroid
from acapkit.parts.relations import (
    apply_symmetry,
    detect_relations,
    invert_symmetry,
    min_surface_distance,
    sibling_relations,
    symmetry_candidates,
    symmetry_chamfer,
)
from acapkit.parts.tree import read_structurenet, tree_from_structurenet

EXAMPLE = os.path.join(os.path.dirname(__file__), "fixtures", "structurenet_chair.json")
SQUARE = [(0.4, 0.4), (-0.4, 0.4), (-0.4, -0.4), (0.4, -0.4)]


def box(size, center=(0, 0, 0), rotation=None):
    mesh = trimesh.creation.box(extents=size)
    rotation = np.eye(3) if rotation is None else rotation
    return np.asarray(mesh.vertices) @ rotation.T + np.asarray(center, dtype=float), np.asarray(mesh.faces)


def moved(mesh, rotation, translation=(0, 0, 0)):
    return mesh[0] @ rotation.T + translation, mesh[1]


def union(*meshes):
    offsets = np.cumsum([0] + [len(v) for v, _ in meshes[:-1]])
    return np.concatenate([v for v, _ in meshes]), np.concatenate([f + o for (_, f), o in zip(meshes, offsets)])


def rot_y(angle):
    return Rotation.from_rotvec([0, angle, 0]).as_matrix()


def relation_set(edges):
    return {(e.part_a, e.part_b, e.type) for e in edges}


def pairs(edges, kind):
    return sorted((e.part_a, e.part_b) for e in edges if e.type == kind)


ALL_PAIRS = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]


# -- sampling and distances ---------------------------------------------------------------


def test_sampling_is_deterministic_uniform_and_on_the_surface():
    vertices, faces = box((1.0, 2.0, 4.0))
    a = sample_surface(vertices, faces, 5000, seed=3)
    np.testing.assert_array_equal(a, sample_surface(vertices, faces, 5000, seed=3))
    assert not np.array_equal(a, sample_surface(vertices, faces, 5000, seed=4))
    assert points_to_mesh_distance(a, vertices, faces).max() < 1e-12
    # area-weighted: the two 2x4 faces hold 16/28 of the area
    on_x_faces = np.isclose(np.abs(a[:, 0]), 0.5).mean()
    assert on_x_faces == pytest.approx(16 / 28, abs=0.03)


def test_copies_get_moved_copies_of_the_samples():
    mesh = box((0.1, 0.5, 0.2))
    rotation = Rotation.from_rotvec([0.3, -1.0, 0.4]).as_matrix()
    copy = moved(mesh, rotation, (1, 2, 3))
    np.testing.assert_allclose(sample_surface(*copy, 100), sample_surface(*mesh, 100) @ rotation.T + (1, 2, 3))
    np.testing.assert_allclose(surface_centroid(*copy), [1, 2, 3], atol=1e-12)


def test_closest_points_match_a_dense_search(rng):
    points = rng.normal(size=(200, 3))
    triangles = rng.normal(size=(200, 3, 3))
    triangles[:5, 2] = triangles[:5, 1]  # degenerate: a segment
    closest = closest_points_on_triangles(points, triangles)
    g = np.linspace(0, 1, 201)
    u, v = np.meshgrid(g, g)
    keep = u + v <= 1
    u, v = u[keep], v[keep]
    for p, t, q in zip(points, triangles, closest):
        grid = t[0] + np.outer(u, t[1] - t[0]) + np.outer(v, t[2] - t[0])
        dense = np.linalg.norm(grid - p, axis=1).min()
        assert np.linalg.norm(q - p) <= dense + 1e-12
        assert np.linalg.norm(q - p) >= dense - 0.02 * np.linalg.norm(t[1] - t[0]) - 0.02 * np.linalg.norm(t[2] - t[0])


def test_points_to_mesh_distance_matches_brute_force(rng):
    sphere = trimesh.creation.icosphere(3)
    panel = box((3.0, 0.01, 3.0), center=(0, -1.5, 0))  # two big triangles among small ones
    vertices, faces = union((np.asarray(sphere.vertices), np.asarray(sphere.faces)), panel)
    points = rng.normal(scale=1.5, size=(300, 3))
    fast = points_to_mesh_distance(points, vertices, faces)
    tri = vertices[faces]
    brute = [
        np.linalg.norm(closest_points_on_triangles(np.repeat(p[None], len(tri), 0), tri) - p, axis=1).min()
        for p in points
    ]
    np.testing.assert_allclose(fast, brute, atol=1e-12)


# -- transforms ---------------------------------------------------------------------------


def test_transforms_and_inverses(rng):
    points = rng.normal(size=(10, 3))
    rot = np.array([1.0, 2.0, 3.0, 0.0, 1.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(apply_symmetry("ROT_SYM", rot, [[2.0, 2.0, 3.0]]), [[1.0, 2.0, 2.0]], atol=1e-12)
    ref = np.array([0.0, 0.0, 1.0, 0.0, 0.0, 2.0])
    np.testing.assert_allclose(apply_symmetry("REF_SYM", ref, [[5.0, 6.0, 3.0]]), [[5.0, 6.0, -1.0]])
    for kind, params in [("TRANS_SYM", np.array([1.0, -2.0, 0.5])), ("REF_SYM", ref), ("ROT_SYM", rot)]:
        back = apply_symmetry(kind, invert_symmetry(kind, params), apply_symmetry(kind, params, points))
        np.testing.assert_allclose(back, points, atol=1e-12)
    with pytest.raises(ValueError):
        apply_symmetry("ADJ", [], points)


def test_rotation_candidates_centre_on_the_ring():
    candidates = symmetry_candidates([1, 5, 0], [0, 5, 1], [0, 5, 0], np.eye(3), tol=1e-6)
    kinds = [k for k, _ in candidates]
    assert kinds == ["TRANS_SYM", "REF_SYM", "ROT_SYM"]  # only y keeps both at one height
    pivot_axis_angle = candidates[2][1]
    np.testing.assert_allclose(pivot_axis_angle, [0, 5, 0, 0, -1, 0, np.pi / 2], atol=1e-12)
    assert symmetry_candidates([1, 0, 0], [1, 0, 0], [0, 0, 0], np.eye(3), tol=1e-6) == []


# -- ADJ ----------------------------------------------------------------------------------


def test_touching_parts_are_adjacent_separated_ones_not():
    seat = box((1.0, 0.1, 1.0), center=(0, 0.55, 0))
    leg = box((0.1, 1.0, 0.1), center=(0.45, 0.0, 0.45))  # top face inside the seat's bottom
    assert min_surface_distance(seat, leg) == pytest.approx(0.0, abs=1e-12)
    assert pairs(sibling_relations([seat, leg], ["chair_seat", "leg"]), "ADJ") == [(0, 1)]
    radius = 0.5 * (0.5 * np.linalg.norm([1, 0.1, 1]) + 0.5 * np.linalg.norm([0.1, 1, 0.1]))
    for gap, adjacent in [(0.02, True), (0.045, True), (0.055, False), (0.1, False)]:
        lowered = box((0.1, 1.0, 0.1), center=(0.45, -gap * radius, 0.45))
        assert min_surface_distance(seat, lowered) == pytest.approx(gap * radius, rel=1e-9)
        found = pairs(sibling_relations([seat, lowered], ["chair_seat", "leg"]), "ADJ")
        assert found == ([(0, 1)] if adjacent else [])


def test_edge_and_corner_contacts_are_adjacent():
    a = box((1, 1, 1))
    beside = box((1, 1, 1), center=(1, 1, 0))  # shares the edge x = y = 0.5
    assert min_surface_distance(a, beside) == pytest.approx(0.0, abs=1e-12)
    tilted = box((1, 1, 1), rotation=Rotation.from_rotvec([0.4, 0.3, 0.2]).as_matrix())
    lowest = tilted[0][np.argmin(tilted[0][:, 1])]
    on_top = moved(tilted, np.eye(3), np.array([0.2, 0.5, 0.1]) - lowest)  # a corner on a's top face
    assert min_surface_distance(a, on_top) == pytest.approx(0.0, abs=1e-12)
    assert pairs(sibling_relations([a, on_top], ["x", "y"]), "ADJ") == [(0, 1)]
    far = box((1, 1, 1), center=(3, 0, 0))
    assert min_surface_distance(a, far) == pytest.approx(2.0, rel=1e-9)
    assert pairs(sibling_relations([a, far], ["x", "x"]), "ADJ") == []


# -- symmetries ---------------------------------------------------------------------------


def test_four_square_legs_are_reflective_rotational_and_translational():
    legs = [box((0.05, 0.6, 0.05), center=(x, 0, z)) for x, z in SQUARE]
    edges = sibling_relations(legs, ["leg"] * 4)
    for kind in ("ROT_SYM", "TRANS_SYM", "REF_SYM"):
        assert pairs(edges, kind) == ALL_PAIRS
    assert pairs(edges, "ADJ") == []
    by = {(e.part_a, e.part_b, e.type): np.array(e.params) for e in edges}
    # neighbours: a quarter turn about the vertical axis through the centre, not a flip
    for a, b in [(0, 1), (0, 3), (1, 2), (2, 3)]:
        pivot, axis, angle = by[a, b, "ROT_SYM"][:3], by[a, b, "ROT_SYM"][3:6], by[a, b, "ROT_SYM"][6]
        np.testing.assert_allclose(pivot, [0, 0, 0], atol=1e-9)
        np.testing.assert_allclose(np.abs(axis), [0, 1, 0], atol=1e-9)
        assert angle == pytest.approx(np.pi / 2)
        moved_center = apply_symmetry("ROT_SYM", by[a, b, "ROT_SYM"], [[*SQUARE[a][:1], 0, SQUARE[a][1]]])
        np.testing.assert_allclose(moved_center, [[SQUARE[b][0], 0, SQUARE[b][1]]], atol=1e-9)
    assert by[0, 2, "ROT_SYM"][6] == pytest.approx(np.pi)
    np.testing.assert_allclose(by[0, 2, "TRANS_SYM"], [-0.8, 0, -0.8], atol=1e-9)
    np.testing.assert_allclose(by[0, 1, "REF_SYM"], [0, 0, 0.4, -1, 0, 0], atol=1e-9)
    np.testing.assert_allclose(by[0, 2, "REF_SYM"][3:], [-(0.5**0.5), 0, -(0.5**0.5)], atol=1e-9)


def test_pinwheel_is_rotational_only():
    blade = box((0.1, 0.05, 0.6), center=(1.0, 0.0, 0.5))
    blades = [moved(blade, rot_y(k * np.pi / 2)) for k in range(4)]
    edges = sibling_relations(blades, ["blade"] * 4)
    assert pairs(edges, "ROT_SYM") == ALL_PAIRS
    assert pairs(edges, "REF_SYM") == []  # no mirror maps a blade onto another
    assert pairs(edges, "TRANS_SYM") == [(0, 2), (1, 3)]  # half a turn keeps a box's orientation


def test_row_of_l_shaped_bars_is_translational_only():
    # a foot sticking out to +x: no mirror or turn maps one bar onto another
    bar = union(box((0.1, 1.0, 0.1)), box((0.4, 0.1, 0.1), center=(0.25, -0.45, 0)))
    bars = [moved(bar, np.eye(3), (0.7 * k, 0, 0)) for k in range(4)]
    edges = sibling_relations(bars, ["back_surface_vertical_bar"] * 4)
    assert relation_set(edges) == {(a, b, "TRANS_SYM") for a, b in ALL_PAIRS}
    for e in edges:
        np.testing.assert_allclose(e.params, [0.7 * (e.part_b - e.part_a), 0, 0], atol=1e-9)


def test_row_of_plain_bars_also_mirrors_and_flips():
    bars = [box((0.05, 1.0, 0.05), center=(0.3 * k, 0, 0)) for k in range(4)]
    edges = sibling_relations(bars, ["bar"] * 4)
    for kind in ("ROT_SYM", "TRANS_SYM", "REF_SYM"):
        assert pairs(edges, kind) == ALL_PAIRS
    for e in (e for e in edges if e.type == "ROT_SYM"):
        assert e.params[6] == pytest.approx(np.pi)  # half a turn about the pair's midpoint


def test_symmetry_needs_equal_labels_and_matching_shapes():
    a, b = box((0.05, 0.6, 0.05), center=(-0.4, 0, 0)), box((0.05, 0.6, 0.05), center=(0.4, 0, 0))
    assert relation_set(sibling_relations([a, b], ["leg", "foot"])) == set()
    thicker = box((0.1, 0.6, 0.1), center=(0.4, 0, 0))
    assert relation_set(sibling_relations([a, thicker], ["leg", "leg"])) == set()
    chamfer = symmetry_chamfer(a, thicker, "TRANS_SYM", [0.8, 0, 0])
    assert chamfer / (0.5 * (0.5 * np.linalg.norm([0.05, 0.6, 0.05]) + 0.5 * np.linalg.norm([0.1, 0.6, 0.1]))) > 0.05


def test_symmetry_survives_another_triangulation():
    leg = box((0.05, 0.6, 0.05), center=(0.4, 0, 0.4))
    fine = trimesh.Trimesh(*box((0.05, 0.6, 0.05), center=(-0.4, 0, 0.4)), process=False).subdivide().subdivide()
    edges = sibling_relations([leg, (np.asarray(fine.vertices), np.asarray(fine.faces))], ["leg", "leg"])
    assert {e.type for e in edges} == {"ROT_SYM", "TRANS_SYM", "REF_SYM"}


def test_rotated_and_moved_arrangement_finds_the_tilted_axis():
    rotation = Rotation.from_rotvec([0.5, 0.2, -0.7]).as_matrix()
    shift = np.array([3.0, -1.0, 2.0])
    blade = box((0.1, 0.05, 0.6), center=(1.0, 0.0, 0.5))
    blades = [moved(moved(blade, rot_y(k * np.pi / 2)), rotation, shift) for k in range(4)]
    edges = sibling_relations(blades, ["blade"] * 4)
    assert pairs(edges, "ROT_SYM") == ALL_PAIRS
    rot = next(np.array(e.params) for e in edges if (e.part_a, e.part_b, e.type) == (0, 1, "ROT_SYM"))
    assert abs(rot[3:6] @ rotation[:, 1]) == pytest.approx(1.0)
    np.testing.assert_allclose(rot[:3], shift, atol=1e-9)
    assert rot[6] == pytest.approx(np.pi / 2)


def test_sibling_relations_skips_parts_without_geometry():
    legs = [box((0.05, 0.6, 0.05), center=(x, 0, z)) for x, z in SQUARE]
    edges = sibling_relations([legs[0], None, legs[2]], ["leg"] * 3)
    assert {(e.part_a, e.part_b) for e in edges} == {(0, 2)}
    with pytest.raises(ValueError):
        sibling_relations(legs, ["leg"])


# -- trees --------------------------------------------------------------------------------


def test_box_only_tree_reproduces_the_example_relations():
    tree = read_structurenet(EXAMPLE)
    stored = {
        id(n): {(min(e.part_a, e.part_b), max(e.part_a, e.part_b), e.type) for e in n.edges} for n in tree.nodes()
    }
    detect_relations(tree)
    for node in tree.nodes():
        assert relation_set(node.edges) == stored[id(node)]
        assert all(e.part_a < e.part_b for e in node.edges)
        for e in node.edges:
            if e.type != "ADJ":
                assert len(e.params) == {"ROT_SYM": 7, "TRANS_SYM": 3, "REF_SYM": 6}[e.type]


def test_detection_is_deterministic_and_round_trips():
    with open(EXAMPLE) as fh:
        data = json.load(fh)
    first = detect_relations(tree_from_structurenet(data))
    second = detect_relations(tree_from_structurenet(data))
    from acapkit.parts.tree import tree_to_structurenet

    written = tree_to_structurenet(first)
    assert written == tree_to_structurenet(second)
    assert tree_to_structurenet(tree_from_structurenet(json.loads(json.dumps(written)))) == written


@pytest.mark.parametrize("gap_factor", [0.5, 0.95, 1.05, 1.5, 2.5])
def test_fast_adjacency_gives_the_refinement_answer(rng, gap_factor):
    # two remeshed, unevenly triangulated plates a near-threshold gap apart, off-axis
    from acapkit.parts import relations

    turn = Rotation.from_rotvec(rng.normal(size=3) * 0.3).as_matrix()
    plate = trimesh.creation.box(extents=(0.4, 0.05, 0.3)).subdivide().subdivide()
    v = np.asarray(plate.vertices) + rng.normal(scale=0.004, size=plate.vertices.shape)
    a = relations._make_part((v @ turn.T, np.asarray(plate.faces)), None, 512, 0)
    limit = 0.05 * a.radius
    top = (v @ turn.T) @ turn[:, 1]
    shift = turn[:, 1] * (top.max() - top.min() + gap_factor * limit)
    b = relations._make_part((v @ turn.T + shift, np.asarray(plate.faces)), None, 512, 0)
    expected = relations._surface_distance(a, b) < limit  # the reference: exact on the closest points
    assert relations._adjacent(a, b, limit) == expected
    assert relations._nearer_than(a, b, limit) or relations._nearer_than(b, a, limit) or not expected


def test_chamfer_with_a_limit_is_exact_below_it_and_a_bound_above(rng):
    from acapkit.parts import relations

    leg = box((0.05, 0.4, 0.05))
    a = relations._make_part(leg, 0.2, 512, 0)
    b = relations._make_part(moved(leg, np.eye(3), (0.4, 0, 0)), 0.2, 512, 0)
    for kind, params in [("TRANS_SYM", [0.4, 0, 0]), ("TRANS_SYM", [0.4, 0.1, 0]), ("REF_SYM", [0.2, 0, 0, 0, 1, 0])]:
        exact = relations._chamfer(a, b, kind, params)
        for limit in (1e-3, 0.01, 0.05, 1.0):
            fast = relations._chamfer(a, b, kind, params, limit)
            assert fast == exact if exact < limit else limit <= fast <= exact
