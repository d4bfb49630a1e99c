import json

import numpy as np
import pytest
from click.testing import CliRunner

from acapkit import registration
from acapkit.cli import main
from acapkit.datasets import procedural
from acapkit.errors import InputError
from acapkit.geometry import boxes as obb
from acapkit.geometry.sampling import sample_surface
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from acapkit.registration.start import _bent_placement

T = get_template()
FAST = registration.RegistrationOptions(report_samples=4000)


@pytest.fixture(scope="module")
def capsule_result():
    v, f = procedural.capsule()
    return v, f, registration.register(v, f, FAST)


def test_clean_mesh_welds_and_drops_without_changing_the_shape():
    v, f = procedural.cylinder()
    soup_v = v[f].reshape(-1, 3)  # every face with its own three vertices
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    soup_f = np.vstack([soup_f, [[0, 0, 1]], [[0, 1, 1]]])  # two degenerate faces
    cv, cf, notes = registration.clean_mesh(soup_v, soup_f)
    assert len(cv) == len(v) and len(cf) == len(f)
    assert notes["welded_vertices"] == len(soup_v) - len(v) and notes["dropped_degenerate_faces"] == 2
    assert np.isclose(np.abs(cv).max(), np.abs(v).max())
    bad = v.copy()
    bad[0] = np.nan
    cv, cf, notes = registration.clean_mesh(bad, f)
    assert np.isfinite(cv).all() and notes["dropped_non_finite_or_bad_faces"] == (f == 0).any(axis=1).sum()
    for verts, faces, reason in [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "empty"),
        (np.full((3, 3), np.nan), [[0, 1, 2]], "finite"),
        (np.zeros((3, 3)), [[0, 1, 2]], "zero-size"),
    ]:
        with pytest.raises(InputError, match=reason):
            registration.clean_mesh(verts, faces)


def test_registers_a_capsule_closely_without_folds(capsule_result):
    _, _, result = capsule_result
    assert result.vertices.shape == (5402, 3)
    r = result.report
    assert r["chamfer_mean"] < 2e-3 and r["hausdorff"] < 2e-2
    assert r["inverted_triangles"] == 0 and r["min_det"] > 0
    assert r["samples"] >= 4000 and r["seconds"] > 0


def test_registration_is_deterministic(capsule_result):
    v, f, result = capsule_result
    again = registration.register(v, f, FAST)
    assert np.array_equal(again.vertices, result.vertices)


def test_thin_panel_keeps_its_two_sides_apart():
    v, f = procedural.thin_panel()
    r = registration.register(v, f, FAST).report
    assert r["chamfer_mean"] < 1e-4 and r["inverted_triangles"] == 0 and r["min_det"] > 0


def test_inconsistent_winding_still_registers():
    v, f = procedural.bevelled_bar()
    flipped = f.copy()
    flipped[::3] = flipped[::3, ::-1]  # a third of the faces wound the wrong way
    normals = registration.outward_normals(v - v.mean(0), flipped, (np.eye(3), np.ptp(v, axis=0)))
    tri = v[f]
    centroid_dir = tri.mean(axis=1) - v.mean(axis=0)
    assert (np.einsum("ij,ij->i", normals, centroid_dir) > 0).mean() > 0.99
    r = registration.register(v, flipped, FAST).report
    assert r["chamfer_mean"] < 2e-3


def test_quality_report_of_an_exact_fit_is_zero():
    box_part = T.vertices * np.array([0.2, 1.0, 0.4])
    r = registration.quality_report(box_part, box_part, T.faces, samples=2000)
    assert r["chamfer_mean"] < 1e-12 and r["inverted_triangles"] == 0
    folded = box_part.copy()
    top = T.vertices[:, 1] > 0.2499
    folded[top, 1] -= 0.5  # push the top face through the bottom
    assert registration.count_inverted(folded) > 0


def test_degenerate_inputs_give_a_result_or_one_clear_error():
    one = registration.register([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]], FAST)
    assert one.vertices.shape == (5402, 3) and np.isfinite(one.vertices).all()
    rng = np.random.default_rng(0)
    soup_v = rng.uniform(-1, 1, size=(300, 3))
    soup_f = rng.integers(0, 300, size=(100, 3))  # a non-manifold triangle soup
    soup = registration.register(soup_v, soup_f, FAST)
    assert np.isfinite(soup.vertices).all() and "chamfer_mean" in soup.report


def test_cli_register(tmp_path):
    v, f = procedural.capsule()
    part, out, report = tmp_path / "part.obj", tmp_path / "reg.obj", tmp_path / "r.json"
    meshio.save_obj(part, v, f)
    result = CliRunner().invoke(main, ["register", str(part), "-o", str(out), "--report", str(report)])
    assert result.exit_code == 0, result.output
    rv, rf = meshio.load_mesh(out)
    assert rv.shape == (5402, 3) and np.array_equal(rf, T.faces)
    data = json.loads(report.read_text())
    assert len(data["box"]) == 12 and data["inverted_triangles"] == 0
    (tmp_path / "empty.obj").write_text("")
    result = CliRunner().invoke(main, ["register", str(tmp_path / "empty.obj"), "-o", str(out)])
    assert result.exit_code == 1 and "empty.obj" in result.output and "Traceback" not in result.output


@pytest.mark.parametrize("name", ["cylinder", "bevelled bar"])
def test_smooth_parts_register_without_folds(name):
    # capsule and thin panel: above; bent parts: below
    v, f = procedural.PARTS[name]()
    r = registration.register(v, f, FAST).report
    assert r["chamfer_mean"] < 2e-4 and r["inverted_triangles"] == 0 and r["min_det"] > 0
    assert r["start"] == "box"  # a straight part keeps the box start


@pytest.mark.parametrize("name", ["bent plank", "torus segment"])
def test_bent_parts_register_without_folds_from_the_bent_start(name):
    v, f = procedural.PARTS[name]()
    r = registration.register(v, f, FAST).report
    assert r["start"] == "bent"
    assert r["chamfer_mean"] < 5e-4 and r["inverted_triangles"] == 0


def test_bent_placement_follows_the_centre_curve():
    v, f = procedural.torus_segment()  # major radius 0.25, tube radius 0.03, a half turn
    box = obb.fit_obb(v)
    scale = float(np.linalg.norm(np.ptp(v, axis=0)))
    samples = sample_surface((v - box.center) / scale, f, 30000, 0)
    place = _bent_placement(samples, box.rotation, box.size / scale)
    x = place(T.vertices) * scale + box.center
    assert registration.count_inverted(x) == 0
    # the placed box's centre line (its long-axis edge midpoints) runs round the arc
    a = int(np.argmax(box.size))
    others = [k for k in range(3) if k != a]
    axis_line = np.all(np.isclose(T.vertices[:, others], 0.0), axis=1)
    radius = np.linalg.norm(x[axis_line][:, [0, 2]], axis=1)
    assert axis_line.sum() >= 2 and np.abs(radius - 0.25).max() < 0.02
    # and a straight part's placement is its box
    v, f = procedural.cylinder()
    box = obb.fit_obb(v)
    scale = float(np.linalg.norm(np.ptp(v, axis=0)))
    samples = sample_surface((v - box.center) / scale, f, 30000, 0)
    place = _bent_placement(samples, box.rotation, box.size / scale)
    boxed = box.place_template(T.vertices)
    assert np.abs(place(T.vertices) * scale + box.center - boxed).max() < 0.05 * np.ptp(v, axis=0).max()


def test_box_start_only_when_asked():
    v, f = procedural.torus_segment()
    r = registration.register(v, f, registration.RegistrationOptions(report_samples=2000, bent_start=0.0)).report
    assert r["start"] == "box" and r["chamfer_mean"] < 2e-3


def test_rigid_local_model_still_available():
    v, f = procedural.capsule()
    r = registration.register(v, f, registration.RegistrationOptions(report_samples=2000, local_model="rigid")).report
    assert r["chamfer_mean"] < 2e-3
    with pytest.raises(ValueError, match="local_model"):
        registration.register(v, f, registration.RegistrationOptions(local_model="elastic"))
