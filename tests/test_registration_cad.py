"""Registration on CAD-like low-poly parts and flat parts: folds, accuracy, ACAP round trip."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from acapkit import registration
from acapkit.cli import main
from acapkit.datasets import procedural
from acapkit.geometry import acap, rotations
from acapkit.geometry import boxes as obb
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from acapkit.registration import quality
from acapkit.registration.folds import _faces_near, _fold_free_step, _folded_faces
from acapkit.registration.levels import _level
from acapkit.registration.mesh import _face_normals
from acapkit.registration.quality import _inside_material
from acapkit.registration.start import (
    _has_reflex_edge,
    _profile_placement,
    _radial_placement,
    _relaxed,
    _sharp_edge_points,
)

T = get_template()
FAST = registration.RegistrationOptions(report_samples=4000)


@pytest.mark.parametrize("name", ["CAD seat slab", "CAD tapered leg", "CAD bent leg", "CAD slab soup", "CAD leg soup"])
def test_cad_parts_register_without_folds_and_round_trip(name):
    v, f = procedural.CAD_PARTS[name]()
    r = registration.register(v, f, FAST).report
    assert r["inverted_triangles"] == 0 and r["min_det"] > 0 and not r["folded"], r
    assert r["chamfer_mean"] < 3e-4 and r["hausdorff"] < 1e-2
    assert r["acap_roundtrip_mean"] < 5e-4 and r["acap_roundtrip_max"] < 5e-3


@pytest.mark.parametrize("name", ["CAD L-corner", "L-bracket"])
def test_sharp_l_parts_register_without_folds_into_their_corners(name):
    v, f = {**procedural.CAD_PARTS, **procedural.PARTS}[name]()
    result = registration.register(v, f, FAST)
    r = result.report
    assert r["inverted_triangles"] == 0 and r["min_det"] > 0 and not r["folded"], r
    # the authors' fits carry the sharp corner back only to about 1.3e-2 of the diagonal;
    # the bounded features (what preprocess writes) to the tolerance, the exact ones whole
    assert r["acap_fits_roundtrip_max"] > 5e-3, r
    # (the tolerance is over the registered template's diagonal, the report over the part's)
    assert r["acap_roundtrip_max"] < 1.02 * acap.ROUND_TRIP_TOLERANCE and r["acap_roundtrip_mean"] < 5e-4, r
    assert registration.acap_round_trip(result.vertices, encoding="exact").max() < 1e-9
    # from the profile start (it has the outer corner as a box corner and rows along the
    # inner one), fitted with fold-free steps alone; from the bent start, which rounds both
    # corners, the coarse-to-fine fit folded and the fold-free restart took Chamfer 2.8e-4
    # (L-bracket 3.8e-4), 6.4e-4 at seed 1, Hausdorff 2.3e-2; now 2.3e-4 and 2.0e-2 (2.3e-4, 2.4e-2)
    assert r["start"] == "profile" and r["fold_free_restart"] is None and r["fold_free_refit"] is None, r
    assert r["chamfer_mean"] < 3e-4 and r["hausdorff"] < 2.5e-2, r


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_l_corner_registers_into_its_corners_at_other_sampling_seeds(seed):
    # the bent start's restart: Chamfer 6.4e-4, 2.7e-4, 3.6e-4 at seeds 1-3 (now 2.5e-4 to 2.7e-4)
    v, f = procedural.CAD_PARTS["CAD L-corner"]()
    r = registration.register(v, f, registration.RegistrationOptions(seed=seed, report_samples=4000)).report
    assert r["start"] == "profile" and r["inverted_triangles"] == 0 and not r["folded"], r
    assert r["chamfer_mean"] < 3e-4 and r["hausdorff"] < 2.5e-2, r
    assert r["acap_roundtrip_max"] < 1.02 * acap.ROUND_TRIP_TOLERANCE, r


def test_reflex_edges_are_the_l_parts_inner_corners_only():
    parts = {**procedural.CAD_PARTS, **procedural.PARTS, "T soup": procedural.t_soup}
    found = {}
    for name, build in parts.items():
        v, f, _ = registration.clean_mesh(*build())
        box = obb.fit_obb(v)
        normals = registration.outward_normals(v - box.center, f, (box.rotation, box.size))
        found[name] = _has_reflex_edge(v, f, normals)
    assert {name for name, reflex in found.items() if reflex} == {"CAD L-corner", "L-bracket"}
    # the leg soup, one face in three wound the other way, has edges that read as folded
    # back where the outward vote got a face wrong; they are left out as inconsistent
    v, f = procedural.CAD_PARTS["CAD L-corner"]()
    v, f, _ = registration.clean_mesh(v, f)
    box = obb.fit_obb(v)
    normals = registration.outward_normals(v - box.center, f, (box.rotation, box.size))
    assert not _has_reflex_edge(v, f, normals, angle=95.0)  # the inner corner is 90 degrees


def test_eroded_profile_puts_the_l_arm_top_between_its_slabs():
    # the arm's top face (y = 0.04 of the 0.3 leg) lies on a slab boundary at 240 slabs
    # (4/30 of the height): all its samples fell into the leg's first slab, so the arm came
    # out a slab (1.25 mm) higher than it is; eroded, the leg above it is the leg's width
    from acapkit.geometry.sampling import sample_surface

    v, f = procedural.l_bracket()
    centre = np.array([0.125, 0.15, 0.025])
    samples = sample_surface(v - centre, f, 20000, 0)
    level = _level(30)
    size = np.array([0.25, 0.3, 0.05])
    widths = {}
    for erode in (0, 1):
        place = _profile_placement(samples, np.eye(3), size, 1, erode=erode)
        x = place(level.vertices) + centre
        above = (x[:, 1] > 0.0407) & (x[:, 1] < 0.05)  # above the slab centre over the arm
        widths[erode] = x[above, 0].max()
    assert widths[0] > 0.1 and widths[1] < 0.041, widths
    # the profile runs sideways along the arm's top: its arc is the height and the step
    assert place.arc == pytest.approx((0.3 + 0.21) / 0.3, rel=0.02)


def test_sharp_edge_points_lie_on_a_box_edges_only():
    import trimesh

    box = trimesh.creation.box([0.4, 0.2, 0.1])
    for _ in range(2):  # the subdivided faces' inner edges are flat: not sharp
        box = box.subdivide()
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    p = _sharp_edge_points(v, f, np.asarray(box.face_normals), 45.0, 0.0125)
    on_faces = (np.abs(np.abs(p) - [0.2, 0.1, 0.05]) < 1e-12).sum(axis=1)
    assert np.all(on_faces == 2)  # on two of the box's faces at once: on its 12 edges
    assert len(p) == 4 * (32 + 16 + 8)  # every 0.0125 along 4 x (0.4 + 0.2 + 0.1)
    assert len(np.unique(np.round(p, 9), axis=0)) == len(p)
    assert len(_sharp_edge_points(v, f, np.asarray(box.face_normals), 100.0, 0.0125)) == 0


def test_fused_fold_test_matches_the_general_one(rng):
    from acapkit.geometry import acap

    for segments in (15, 30):
        level = _level(segments)
        x = level.vertices * [1.0, 0.1, 0.5]
        for noise in (0.0, 1e-3, 1e-2):
            y = x + rng.normal(scale=noise, size=x.shape)
            T = level.acap.deformation_gradients(y)
            cof = acap.cofactors(T[level.faces].mean(axis=1))
            normals = _face_normals(y, level.faces)
            inverted = np.einsum("fij,fj,fi->f", cof, level.face_normals, normals) <= 0
            expected = inverted | (np.linalg.det(T)[level.faces] <= 0).any(axis=1)
            assert np.array_equal(_folded_faces(level, y), expected), (segments, noise)


def test_fold_test_of_the_faces_near_moved_vertices_matches_the_whole_test(rng):
    changed = 0
    for segments in (15, 30):
        level = _level(segments)
        x = level.vertices * [1.0, 0.1, 0.5]
        for noise in (1e-3, 1e-2, 3e-2):
            y = x + rng.normal(scale=noise, size=x.shape)
            moved = np.linalg.norm(level.vertices - level.vertices[rng.integers(len(x))], axis=1) < 0.05
            z = y.copy()
            z[moved] += rng.normal(scale=3 * noise, size=(moved.sum(), 3))
            whole, before = _folded_faces(level, z), _folded_faces(level, y)
            changed += not np.array_equal(whole, before)
            near = _faces_near(level, moved)
            assert len(near) < 0.2 * len(level.faces)
            assert np.array_equal(_folded_faces(level, z, near, before), whole), (segments, noise)
    assert changed >= 4  # the moves fold and unfold faces


def test_cad_builders_make_closed_low_poly_meshes():
    import trimesh

    for name, build in procedural.CAD_PARTS.items():
        v, f = build()
        m = trimesh.Trimesh(v, f)  # merges a soup's copies
        assert m.is_watertight and m.volume > 0, name
        assert len(f) <= 1000, name
    v, f = procedural.cad_leg()
    edge = np.linalg.norm(v[f[:, 1]] - v[f[:, 0]], axis=1)
    assert edge.max() / edge.min() > 10  # long thin triangles, as CAD exports


def test_fold_free_step_never_folds_more_than_it_starts_with(rng):
    level = _level(15)
    x = level.vertices * [1.0, 0.3, 0.6]
    proposal = 1.1 * x  # a step that folds nothing, except on a patch shaken hard
    patch = np.linalg.norm(level.vertices - level.vertices[0], axis=1) < 0.1
    proposal[patch] += rng.normal(scale=0.05, size=(patch.sum(), 3))
    assert _folded_faces(level, proposal).sum() > 10
    y = _fold_free_step(level, x, proposal)
    assert not _folded_faces(level, y).any()
    far = np.linalg.norm(level.vertices - level.vertices[0], axis=1) > 0.3
    assert np.array_equal(y[far], proposal[far])  # where nothing folds, the step is taken


def test_fold_free_step_shortens_a_step_that_folds_everywhere():
    level = _level(15)
    x = level.vertices * [1.0, 0.3, 0.6]
    proposal = -0.6 * x  # a point reflection: a quarter of the faces fold, spread so that
    assert _folded_faces(level, proposal).mean() > 0.2  # holding them holds all
    y = _fold_free_step(level, x, proposal)
    assert not _folded_faces(level, y).any()
    assert np.allclose(y, 0.2 * x)  # the step halved: x + (proposal - x) / 2


def test_flat_square_box_is_the_minimum_rectangle_at_any_orientation(rng):
    flat = T.vertices.copy()
    flat[:, 2] = 0.0  # the template squashed to a 0.5 x 0.5 square
    for k in range(24):
        w = 0.25 + 0.05 * k
        R = rotations.exp_so3(rng.normal(size=3))
        box = obb.fit_obb(flat * [1.0, w, 1.0] @ R.T)
        assert np.allclose(np.sort(box.size)[1:], np.sort([0.5, 0.5 * w]), atol=1e-9), k
        assert np.isclose(box.size.min(), obb.MIN_RELATIVE_SIZE * box.size.max())
        assert np.isclose(abs(box.rotation[:, np.argmin(box.size)] @ R[:, 2]), 1.0)


@pytest.mark.parametrize("shape, start", [("squashed template", "box"), ("rectangle", "box"), ("disc", "radial")])
def test_flat_parts_register_onto_their_box_without_folds(shape, start):
    if shape == "rectangle":
        v, f = np.array([[0, 0, 0], [0.5, 0, 0], [0.5, 0.3, 0], [0, 0.3, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]])
    elif shape == "disc":  # the square box's corners must retract onto the circle (115 folds from the box)
        v, f = _disc()
    else:
        v, f = T.vertices * [1.0, 1.0, 0.0], T.faces
    result = registration.register(v, f, FAST)
    r = result.report
    assert r["flat"] and r["start"] == start
    assert r["inverted_triangles"] == 0 and r["min_det"] > 0 and r["acap_roundtrip_max"] < 5e-3
    # the template lies on both sides of the sheet, half the registration box's thickness away
    half = 0.5 * result.box.size.min() / r["diagonal"]
    assert abs(r["chamfer_mean"] - half) < 0.2 * half and r["hausdorff"] < 2 * half


def _disc(sections=64, radius=0.2):
    a = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    v = np.vstack([[0.0, 0.0, 0.0], np.column_stack([radius * np.cos(a), radius * np.sin(a), np.zeros(sections)])])
    return v, np.array([[0, i + 1, (i + 1) % sections + 1] for i in range(sections)])


def test_radial_placement_is_fold_free_on_a_disc_spans_holes_and_needs_a_star_shaped_outline():
    v, f = _disc()
    size, B = np.array([0.4, 0.4, 1.6e-3]), np.diag([0.8, 0.8, 3.2e-3])  # the disc's box, and the template in it
    place = _radial_placement(v, f, np.eye(3), size, B)
    level = _level(30)
    x = place(level.vertices)
    assert not _folded_faces(level, x).any()
    rim = (np.abs(level.vertices[:, :2]) >= 0.25 - 1e-9).any(axis=1)  # the box's sides
    r = np.linalg.norm(x[:, :2], axis=1)
    assert np.all(r[rim] > 0.2 * np.cos(np.pi / 64) - 1e-12) and np.all(r[rim] < 0.2 * 1.006)  # on the 64-gon
    assert np.abs(x[:, 2] - level.vertices[:, 2] * 3.2e-3).max() < 1e-15  # nothing moves across the plane
    # a ring: its outline is two loops; the box goes onto the outer one and spans the hole
    v, f = procedural.flat_ring(64, 0.1, 0.2)
    x = _radial_placement(v, f, np.eye(3), size, B)(level.vertices)
    assert not _folded_faces(level, x).any()
    assert np.all(np.linalg.norm(x[rim, :2], axis=1) > 0.2 * np.cos(np.pi / 64) - 1e-12)
    # two discs side by side: rays from the centre meet the outlines twice, or not at all
    d, df = _disc(16, 0.1)
    two = np.vstack([d - [0.1, 0.0, 0.0], d + [0.1, 0.0, 0.0]]), np.vstack([df, df + len(d)])
    assert _radial_placement(*two, np.eye(3), size, B) is None


def test_round_trip_is_exact_for_a_similarity_and_large_for_a_fold():
    R = rotations.exp_so3(np.array([0.3, -0.2, 0.5]))
    similar = 2.0 * T.vertices @ R.T + 1.0
    assert registration.acap_round_trip(similar).max() < 1e-9
    folded = T.vertices.copy()
    top = T.vertices[:, 1] > 0.2499
    folded[top, 1] -= 0.45
    assert registration.acap_round_trip(folded, encoding="reference").max() > 1e-2
    # the bounded features close it to the tolerance: the fold's gradients are reflections
    # in the fits already, so the correction turns none
    assert registration.acap_round_trip(folded).max() < 1.0001 * acap.ROUND_TRIP_TOLERANCE


def test_t_soup_registers_without_folds_from_its_profile():
    v, f = procedural.t_soup()
    r = registration.register(v, f, FAST).report
    # the centre curve runs through two of the three arms: that bent start left the third
    # uncovered (Chamfer 2.2e-2, Hausdorff 0.33, min det -0.10); the box following the
    # part's cross-sections covers all three, and the fold-free fit alone goes from it
    assert r["start"] == "profile" and r["fold_free_restart"] is None
    assert r["inverted_triangles"] == 0 and r["min_det"] > 0 and not r["folded"], r
    # the reflex corners under the bar: with rows by height (and the coarse-to-fine fit,
    # then the restart) the template chamfered them by 3 cm (Chamfer 3.0e-3, Hausdorff 7e-2)
    assert r["chamfer_mean"] < 4e-4 and r["hausdorff"] < 3e-2, r
    # the stem's top face and the bar's bottom face where they touch lie inside the union
    assert 0 < r["inside_samples"] < 0.1 * r["samples"], r


def test_quality_report_measures_a_soup_against_the_union_boundary():
    v, f = procedural.t_soup()
    inside = _inside_material  # the report leaves out what this finds
    from acapkit.geometry.sampling import sample_surface

    b, faces = sample_surface(v, f, 4000, 1, return_faces=True)
    normals = _face_normals(v, f)  # trimesh's boxes face outward
    flags = inside(b, normals[faces], v, f, normals, 1e-4)
    touching = np.isclose(b[:, 1], -0.02) & (np.abs(b[:, 0]) < 0.02)  # stem top, bar bottom there
    assert (flags == touching).mean() > 0.995 and flags.sum() > 0
    # the same faces wound the other way round (normals turned out by the report) keep it
    assert (inside(b, normals[faces], v, f[:, ::-1], normals, 1e-4) == flags).all()
    # one piece: every sample counts, so the report is the plain one
    box_v, box_f = procedural.CAD_PARTS["CAD straight leg"]()
    r = registration.quality_report(T.vertices * 0.1, box_v, box_f, samples=2000)
    assert r["inside_samples"] == 0
    # the T's own template fit: the report without the inner faces is lower
    x = registration.register(v, f, FAST).vertices
    plain = registration.quality_report(x, v, f, samples=4000)
    assert plain["inside_samples"] > 0
    monkey = quality._pieces
    try:
        quality._pieces = lambda faces, count: 1  # as if one piece: inner faces count
        soup = registration.quality_report(x, v, f, samples=4000)
    finally:
        quality._pieces = monkey
    assert soup["inside_samples"] == 0 and soup["chamfer_mean"] > 1.5 * plain["chamfer_mean"]


def test_profile_placement_follows_the_cross_sections_without_folds():
    v, f = procedural.t_soup()
    from acapkit.geometry.sampling import sample_surface

    samples = sample_surface(v - [0.0, -0.125, 0.0], f, 20000, 0)  # centred on its box
    place = _profile_placement(samples, np.eye(3), np.array([0.3, 0.29, 0.05]), 1)
    level = _level(30)
    raw = place(level.vertices)
    assert _folded_faces(level, raw).any()  # the box's edges at the reflex corners
    x = _relaxed(place)(level.vertices)
    assert not _folded_faces(level, x).any()
    assert np.abs(x - raw).max() < 0.01  # a few vertices smoothed, by less than a row
    # rows by arc length: ordered along the axis, and some of them under the bar
    edge = np.isclose(level.vertices[:, 0], 0.25) & np.isclose(level.vertices[:, 2], 0.25)  # a box edge
    rows = x[edge, 1][np.argsort(level.vertices[edge, 1])]
    assert (np.diff(rows) >= 0).all()
    assert (np.abs(rows - (-0.02 + 0.125)) < 2e-3).sum() >= 5  # the bar's underside, y = -0.02
    stem = x[:, 1] < -0.06  # well below the bar: as narrow as the stem, as deep as the part
    assert np.abs(x[stem, 0]).max() < 0.025 and np.isclose(np.abs(x[stem, 2]).max(), 0.025, atol=1e-3)
    assert np.isclose(np.abs(x[:, 0]).max(), 0.15, atol=1e-3)  # the bar's ends


def test_flat_ring_registers_without_folds_over_its_outer_outline():
    v, f = procedural.flat_ring()
    r = registration.register(v, f, FAST).report
    # it folded 97 triangles from its box (its outline is two loops, so it got no radial start)
    assert r["start"] == "radial" and r["flat"] and r["inverted_triangles"] == 0 and not r["folded"], r
    assert r["acap_roundtrip_max"] < 5e-3 and r["acap_roundtrip_mean"] < 5e-4, r
    assert r["hausdorff"] < 0.18, r  # the spanned hole: its radius over the diagonal is 0.177
    assert not r["fits"] and "2 opening(s)" in r["fit_problem"]  # named, not written as if fine


def test_cli_register_warns_about_a_fold_and_reports_the_round_trip(tmp_path, monkeypatch):
    # a flat ring without the fold-free starts registers from its box and folds
    plain = registration.RegistrationOptions
    monkeypatch.setattr(registration, "RegistrationOptions", lambda **kw: plain(**kw, fold_free_restart=None))
    v, f = procedural.flat_ring()
    part, out, report = tmp_path / "ring.obj", tmp_path / "reg.obj", tmp_path / "r.json"
    meshio.save_obj(part, v, f)
    result = CliRunner().invoke(main, ["register", str(part), "-o", str(out), "--report", str(report)])
    assert result.exit_code == 0, result.output
    assert "ACAP round trip" in result.output and "warning: the registration folds" in result.output
    data = json.loads(report.read_text())
    assert data["folded"] is True and data["acap_roundtrip_max"] > data["acap_roundtrip_mean"] > 0
    assert data["acap_fits_roundtrip_max"] >= data["acap_roundtrip_max"]


def test_preprocess_summary_flags_folded_parts_and_the_round_trip():
    from pipelines.preprocess import _summary

    good = {"method": "registration", "chamfer_mean": 1e-4, "inverted_triangles": 0, "folded": False,
            "acap_roundtrip_mean": 1e-4, "acap_roundtrip_max": 1e-3}  # fmt: skip
    bad = dict(good, inverted_triangles=7, min_det=-0.2, folded=True, acap_roundtrip_max=8e-3)
    outcomes = [{"shape_id": "a", "status": "ok", "registration": [good, bad], "parts": 2, "timings": {}},
                {"shape_id": "b", "status": "ok", "registration": [good], "parts": 1, "timings": {}}]  # fmt: skip
    s = _summary(outcomes, [], 1.0, 0.1)
    assert s["parts_folded"] == [{"shape_id": "a", "part": 1, "inverted_triangles": 7, "min_det": -0.2}]
    assert s["acap_roundtrip"] == {"mean": pytest.approx(1e-4), "max": 8e-3}
    assert s["parts_over_round_trip_limit"] == [{"shape_id": "a", "part": 1, "acap_roundtrip_max": 8e-3}]


def test_preprocess_summary_names_the_parts_one_box_cannot_fit():
    from pipelines.preprocess import _summary

    good = {"method": "registration", "chamfer_mean": 1e-4, "inverted_triangles": 0, "folded": False, "fits": True,
            "fit_problem": None, "hausdorff": 0.01}  # fmt: skip
    open_box = dict(good, fits=False, hausdorff=0.1, fit_problem="the template spans an opening (1 opening(s))")
    legacy = {k: v for k, v in good.items() if k not in ("fits", "fit_problem")}  # a report from before the check
    outcomes = [{"shape_id": "a", "status": "ok", "registration": [good, open_box, legacy], "parts": 3, "timings": {}}]
    s = _summary(outcomes, [], 1.0, 0.1)
    assert s["parts_not_fitted"] == [{"shape_id": "a", "part": 1, "hausdorff": 0.1,
                                      "reason": "the template spans an opening (1 opening(s))"}]  # fmt: skip


def test_a_bent_part_registers_the_same_twice_in_one_process():
    # the bent start's Fiedler vector came from ARPACK's random start vector, which advances
    # from call to call: the second registration differed from the first by 1e-6
    v, f = procedural.cad_leg(bend=0.3)
    first, second = (registration.register(v, f, FAST) for _ in range(2))
    assert first.report["start"] == "bent"
    assert np.array_equal(first.vertices, second.vertices)


# -- real PartNet-Mobility parts (issue 31), as procedural fixtures -----------------------


def _two_sided(v, f):
    """Every face twice, once each way: PartNet-Mobility's meshes are two-sided."""
    return np.asarray(v, dtype=np.float64), np.vstack([f, np.asarray(f)[:, ::-1]])


def _long_quad(length=1.34, width=0.2):
    """A rectangle of two triangles 6.7 times longer than wide (a cabinet's base side panel)."""
    return np.array([[0, 0, 0], [length, 0, 0], [length, width, 0], [0, width, 0.0]]), np.array([[0, 1, 2], [0, 2, 3]])


def _u_strip(width=0.4, height=0.25, depth=0.08, segments=8):
    """An open U-shaped strip of zero thickness (a seat support): three rectangles, ``segments`` quads each."""
    corners = np.array([[-width / 2, height], [-width / 2, 0], [width / 2, 0], [width / 2, height]])
    t = np.linspace(0.0, 1.0, segments, endpoint=False)[:, None]
    path = np.vstack([a + t * (b - a) for a, b in zip(corners[:-1], corners[1:])] + [corners[-1:]])
    n = len(path)
    v = np.vstack([np.column_stack([path, np.zeros(n)]), np.column_stack([path, np.full(n, depth)])])
    i = np.arange(n - 1)
    return v, np.vstack([np.column_stack([i, i + 1, n + i + 1]), np.column_stack([i, n + i + 1, n + i])])


def _open_box(size=(0.08, 0.3, 0.08)):
    """A box without its top face (a table leg modelled without the face against the top)."""
    import trimesh

    b = trimesh.creation.box(size)
    return np.asarray(b.vertices), np.asarray(b.faces)[b.face_normals[:, 1] < 0.5]


def _fork(post=0.3, arm=0.25, angle=0.6, width=0.03):
    """A caster stem: a top plate with a vertical post and a slanted arm below it, three boxes."""
    import trimesh

    plate = trimesh.creation.box([0.16, 0.02, 0.06])
    plate.apply_translation([0.03, 0.01, 0.0])
    stem = trimesh.creation.box([width, post, width])
    stem.apply_translation([-0.03, -post / 2, 0.0])
    slant = trimesh.creation.box([width, arm, width])
    slant.apply_transform(trimesh.transformations.rotation_matrix(angle, [0, 0, 1]))
    slant.apply_translation([0.03 + np.sin(angle) * arm / 2, -np.cos(angle) * arm / 2, 0.0])
    m = trimesh.util.concatenate([plate, stem, slant])
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_clean_mesh_drops_faces_repeated_either_way():
    v, f = _two_sided(*_long_quad())
    cv, cf, notes = registration.clean_mesh(v, np.vstack([f, f[:1]]))
    assert len(cf) == 2 and notes["dropped_repeated_faces"] == 3
    assert np.array_equal(cv[cf], v[f[:2]])  # the first of each, as wound


def test_a_long_two_sided_quad_registers_from_its_box_without_folds():
    # from the radial start (the box mapped onto its own rectangle) it folded 21 faces, round trip 1.6e-2
    v, f = _two_sided(*_long_quad())
    size, B = np.array([1.34, 0.2, 5.4e-3]), np.diag([2.68, 0.4, 1.08e-2])
    assert _radial_placement(v - [0.67, 0.1, 0.0], f, np.eye(3), size, B) is None
    result = registration.register(v, f, FAST)
    r = result.report
    assert r["flat"] and r["start"] == "box" and not r["folded"] and r["acap_roundtrip_max"] < 1e-3, r
    half = 0.5 * result.box.size.min() / r["diagonal"]
    assert abs(r["chamfer_mean"] - half) < 0.2 * half and r["fits"] and r["fit_problem"] is None


def test_sheet_faces_are_one_layer_pieces_only():
    from acapkit.registration.sheets import sheet_faces

    def sheets(v, f):
        v, f, _ = registration.clean_mesh(v, f)
        v = (v - v.mean(axis=0)) / np.linalg.norm(np.ptp(v, axis=0))
        box = obb.fit_obb(v)
        return sheet_faces(v, f, registration.outward_normals(v - box.center, f, (box.rotation, box.size)))

    assert sheets(*_u_strip()).all() and sheets(*_two_sided(*_u_strip())).all()
    two_layers = (
        np.vstack([_long_quad()[0], _long_quad()[0] + [0.0, 0.0, 0.03]]),
        np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]]),
    )  # a panel's top and bottom, no rim (PartNet's drawer bottoms)
    for v, f in (procedural.cad_slab(), _open_box(), two_layers, _fork()):
        assert not sheets(v, f).any()


def test_an_open_u_strip_is_wrapped_from_its_bent_start_and_flagged():
    # from the box (no two-sided target) the template filled the U as a slab: Chamfer 6.3e-2,
    # Hausdorff 0.42; wrapped from the box bent along the strip it closes onto both sides,
    # but rounds the strip's two sharp corners, so one box still does not fit it
    r = registration.register(*_u_strip(), FAST).report
    assert r["sheet_faces"] == 48 and r["sheets_wrapped"] and r["start"] == "bent", r
    assert r["chamfer_mean"] < 2e-2 and r["hausdorff"] < 0.16, r
    assert not r["fits"] and "1 opening(s)" in r["fit_problem"]


def test_a_fit_that_leaves_a_branch_bare_is_tried_from_the_box_too():
    # the centre curve of a caster stem runs from the plate down the slanted arm, and the fit
    # from the box bent along it leaves the post bare (more than 0.05 of the diagonal from the
    # template), so the box's fit is tried too and the lower Hausdorff distance kept: on
    # PartNet's caster stems the box's (0.18 -> 0.05-0.06), on this fork of three boxes the
    # bent one (0.08; from the box the template spans the notch between post and arm, 0.14)
    r = registration.register(*_fork(), FAST).report
    assert r["box_refit"] is False and r["start"] == "bent" and r["uncovered"] > 0.05, r
    assert r["hausdorff"] < 0.09 and not r["fits"], r


def test_a_box_without_a_face_is_named_as_not_fitting():
    r = registration.register(*_open_box(), FAST).report
    assert not r["folded"] and r["hausdorff"] > quality.FIT_HAUSDORFF  # the template closes the opening
    assert not r["fits"] and "spans an opening" in r["fit_problem"] and "1 opening(s)" in r["fit_problem"]


def test_openings_and_holes_count_boundary_loops_and_genus():
    import trimesh

    torus = trimesh.creation.torus(0.2, 0.05)
    assert quality._openings_and_holes(np.asarray(torus.faces), len(torus.vertices)) == (0, 1)
    v, f = procedural.flat_ring()
    assert quality._openings_and_holes(f, len(v)) == (2, 0)
    v, f = _open_box()
    assert quality._openings_and_holes(f, len(v)) == (1, 0)
    assert quality._openings_and_holes(_two_sided(*_long_quad())[1], 4) == (1, 0)
