import numpy as np

from acapkit.geometry import topology
from acapkit.geometry.template import N_FACES, N_VERTICES, box_mesh, get_template
from acapkit.io import meshes as meshio
from conftest import fixture_path


def test_template_matches_authors_cube():
    vertices, faces = box_mesh()
    ref_vertices, ref_faces = meshio.load_mesh(fixture_path("ref_cube.obj"))
    assert vertices.shape == (N_VERTICES, 3) and faces.shape == (N_FACES, 3)
    # the file prints 6 digits; our grid is exact
    assert np.abs(vertices - ref_vertices).max() < 1e-6
    assert np.array_equal(faces, ref_faces)


def test_template_is_a_closed_outward_cube():
    t = get_template()
    assert np.abs(t.vertices).max() == 0.25
    # every undirected edge borders exactly two faces; Euler characteristic 2
    e = np.sort(t.faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    assert t.n_vertices - len(t.edges) + len(t.faces) == 2
    # outward: each face normal points away from the centre
    tri = t.vertices[t.faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (np.einsum("ij,ij->i", normal, tri.mean(axis=1)) > 0).all()
    assert (np.einsum("ij,ij->i", t.normals, t.vertices) > 0).all()


def test_template_topology_caches():
    t = get_template()
    # grid edges weigh 1, quad diagonals (opposite two right angles) weigh 0
    assert set(np.round(t.cot_weights, 9)) == {0.0, 1.0}
    assert (np.abs(t.cot_weights - 1) < 1e-9).sum() == 10800
    ring = t.one_ring(0)  # a cube corner: 3 grid neighbours + diagonals of its 3 faces
    assert len(ring) >= 3 and 0 not in ring
    assert np.allclose(np.linalg.norm(t.normals, axis=1), 1.0)
    assert get_template() is t and t.acap is t.acap
    assert len(t.sha256) == 64 and t.sha256 == get_template().sha256


def test_small_box_mesh_counts():
    v, f = box_mesh(segments=2, half_extent=1.0)
    assert len(v) == 6 * 4 + 2 and len(f) == 12 * 4
    assert np.isclose(topology.face_areas(v, f).sum(), 24.0)


def test_template_shares_the_one_acap_factorisation():
    """acap.py builds the box's reference from acapkit.geometry.cube; the template's is that same object."""
    from acapkit.geometry import acap, cube

    t = get_template()
    assert t.acap is acap.as_reference(None) is acap.as_reference(t)
    assert acap.reference_for(*cube.box_mesh()) is t.acap
    assert box_mesh is cube.box_mesh
