import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acapkit.errors import InputError
from acapkit.geometry import acap, rotations
from acapkit.geometry import deformations as deform
from acapkit.geometry.template import box_mesh, get_template
from acapkit.io import meshes as meshio
from conftest import fixture_path

T = get_template()


def bar(length=4.0, width=0.4):
    """The template stretched into a bar along y: (5402, 3)."""
    return T.vertices * np.array([width, length, width])


def decode_error(deformed, features):
    """Max vertex error of decode(encode) over the bbox diagonal (translation removed)."""
    decoded = acap.decode(features, center=deformed.mean(axis=0))
    return np.linalg.norm(decoded - deformed, axis=1).max() / np.linalg.norm(np.ptp(deformed, axis=0))


def test_reproduces_the_authors_cpp_output():
    ref, faces = meshio.load_mesh(fixture_path("acap_golden", "reference.obj"))
    deformed, _ = meshio.load_mesh(fixture_path("acap_golden", "deformed.obj"))
    S_gold = np.loadtxt(fixture_path("acap_golden", "deformed.S.txt")).reshape(-1, 3, 3)
    K_gold = np.loadtxt(fixture_path("acap_golden", "deformed.LOGR.txt")).reshape(-1, 3, 3)
    omega, S = acap.unpack_features(acap.encode(deformed, (ref, faces), encoding="reference"))
    assert np.abs(S - S_gold).max() < 5e-5
    assert np.abs(rotations.skew(omega) - K_gold).max() < 2e-4
    assert np.abs(K_gold).max() > np.pi  # rotations beyond pi: consistency mattered


def test_identity_and_channel_layout():
    f = acap.encode(T.vertices, T, encoding="reference")
    assert np.abs(f - acap.IDENTITY_FEATURE).max() < 1e-12
    R = Rotation.from_rotvec([0.0, 0.0, 0.5]).as_matrix()
    f = acap.encode(T.vertices @ R.T, T, encoding="reference")
    # K01 = -theta a_z, K02 = theta a_y, K12 = -theta a_x
    assert np.allclose(f[:, :3], [-0.5, 0.0, 0.0], atol=1e-12)
    assert np.allclose(acap.pack_features(*acap.unpack_features(f)), f)


@pytest.mark.parametrize("rotvec", [[0.3, -1.2, 2.0], [0.0, 0.0, 3.1], [2.5, 1.0, -1.5]])
def test_similarity_round_trip(rotvec):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    deformed = 1.7 * T.vertices @ R.T + np.array([1.0, -2.0, 0.5])
    f = acap.encode(deformed, T, encoding="reference")
    decoded = acap.decode(f, center=deformed.mean(axis=0))
    assert np.abs(decoded - deformed).max() < 1e-9
    assert np.allclose(f[:, 3:], 1.7 * acap.IDENTITY_FEATURE[3:], atol=1e-9)


@pytest.mark.parametrize(
    "name,make",
    [
        ("bend", lambda p: deform.bend(p, 1.2, axis=1, toward=0)),
        ("twist 3 rad", lambda p: deform.twist(p, 3.0, axis=1)),
        ("anisotropic", lambda p: p * np.array([0.5, 1.3, 2.0])),
        ("taper + bend", lambda p: deform.bend(deform.taper(p, 0.5), 0.8, toward=2)),
    ],
)
def test_smooth_deformations_decode_within_2e3(name, make):
    deformed = make(bar())
    assert decode_error(deformed, acap.encode(deformed, T, encoding="reference")) < 2e-3, name


def test_large_twist_decodes_within_5e3():
    deformed = deform.twist(bar(), 10.0, axis=1)
    assert decode_error(deformed, acap.encode(deformed, T, encoding="reference")) < 5e-3


def kinked_sheet(angle=np.pi / 2):
    """A thin sheet (the template squashed to 2 x 2 x 0.02) with its y > 0 half turned by
    ``angle`` about the x axis: a sharp crease along a vertex row. ``(5402, 3)``."""
    p = T.vertices * np.array([2.0, 2.0, 0.02])
    top = p[:, 1] > 0
    p[top] = p[top] @ Rotation.from_rotvec([angle, 0.0, 0.0]).as_matrix().T
    return p


def test_exact_encoding_decodes_a_sharp_crease_back():
    sheet = kinked_sheet()
    assert decode_error(sheet, acap.encode(sheet, T, encoding="reference")) > 5e-3  # the one-ring fits: 1.0e-2
    exact = acap.encode(sheet, T, encoding="exact")
    assert decode_error(sheet, exact) < 1e-10
    # no gradient is turned inside out by the correction (two were, before the reweighting)
    fitted = T.acap.deformation_gradients(sheet)
    closed = T.acap.closed_gradients(sheet, fitted)
    assert (np.sign(np.linalg.det(closed)) == np.sign(np.linalg.det(fitted))).all()
    assert (np.sign(np.linalg.det(T.acap.closed_gradients(sheet, fitted, reweights=0)))
            != np.sign(np.linalg.det(fitted))).sum() == 2  # fmt: skip


def test_exact_encoding_keeps_the_fits_where_they_are_a_gradient_field():
    R = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    similar = 1.7 * T.vertices @ R.T
    exact = acap.encode(similar, T, encoding="exact")
    assert np.abs(exact - acap.encode(similar, T, encoding="reference")).max() < 1e-9
    assert np.array_equal(acap.encode(similar, T, encoding="bounded"),
                          acap.encode(similar, T, encoding="reference"))  # fmt: skip
    bent = deform.bend(bar(), 1.2, axis=1, toward=0)  # decoded within 1e-3 from the fits
    exact = acap.encode(bent, T, encoding="exact")
    assert decode_error(bent, exact) < 1e-10
    assert np.abs(exact - acap.encode(bent, T, encoding="reference")).mean() < 5e-3  # 2.8e-3


def test_bounded_encoding_corrects_a_crease_just_to_the_tolerance():
    sheet = kinked_sheet()
    fits = T.acap.deformation_gradients(sheet)
    trip = acap.round_trip(acap.encode(sheet, T, encoding="bounded"), sheet)
    # the decode is linear in the gradients: the fraction of the exact correction that is
    # needed lands the worst vertex on the tolerance (the fits: 1.0e-2)
    assert trip.max() == pytest.approx(acap.ROUND_TRIP_TOLERANCE, rel=1e-6)
    assert trip.mean() < 0.1 * acap.ROUND_TRIP_TOLERANCE
    bounded = T.acap.bounded_gradients(sheet, fits)
    assert not ((np.linalg.det(bounded) <= 0) & (np.linalg.det(fits) > 0)).any()  # none turned
    # a looser tolerance changes less; one the fits meet changes nothing
    looser = T.acap.bounded_gradients(sheet, fits, 4 * acap.ROUND_TRIP_TOLERANCE)
    assert 0 < np.abs(looser - fits).max() < np.abs(bounded - fits).max()
    assert T.acap.bounded_gradients(sheet, fits, 2e-2) is fits


def test_bounded_encoding_takes_the_share_of_a_correction_that_reflects_no_gradient():
    # without reweighting, the sheet's correction to the tolerance turns gradients inside
    # out; the largest share that turns none is taken
    sheet = kinked_sheet()
    fits = T.acap.deformation_gradients(sheet)
    bounded = T.acap.bounded_gradients(sheet, fits, reweights=0)
    assert not ((np.linalg.det(bounded) <= 0) & (np.linalg.det(fits) > 0)).any()
    before, after = (T.acap.round_trip_of_gradients(sheet, g) for g in (fits, bounded))
    assert acap.ROUND_TRIP_TOLERANCE < after.max() < 0.7 * before.max()  # 5.8e-3 of 1.0e-2
    # a share of the correction scales the decode's error field as a whole
    ratio = after / before
    assert np.allclose(ratio[before > 1e-4], ratio.max(), rtol=1e-6)


def test_encode_names_an_unknown_encoding():
    with pytest.raises(ValueError, match="bounded"):
        acap.encode(T.vertices, T, encoding="smooth")


def test_reflection_keeps_a_rotation_and_decodes():
    # a mirror image: det T < 0 everywhere (its normals flip with the winding, so the
    # normal row makes T only close to the mirror matrix)
    mirrored = T.vertices * np.array([-1.0, 1.0, 1.0])
    grads = T.acap.deformation_gradients(mirrored)
    R, S = acap.polar(grads)
    assert np.allclose(np.linalg.det(R), 1.0)
    flipped = np.linalg.det(grads) < 0
    assert flipped.sum() > 100
    # the smallest singular direction takes the sign: S = V diag(s1, s2, -s3) V^T
    eig = np.linalg.eigvalsh(S[flipped])
    sigma = np.linalg.svd(grads[flipped], compute_uv=False)
    assert np.allclose(eig[:, 0], -sigma[:, 2]) and (eig[:, 1] > 0).all()
    assert decode_error(mirrored, acap.encode(mirrored, T, encoding="reference")) < 2e-3


def test_polar_matches_svd(rng):
    M = rng.normal(size=(500, 3, 3))
    M[:250] += 2 * np.eye(3)  # mostly det > 0 (Newton) ...
    M[-5:] = np.diag([1.0, 1.0, 0.0])  # ... and singular ones (SVD)
    R, S = acap.polar(M)
    assert np.abs(R @ S - M).max() < 1e-12
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.allclose(S, np.swapaxes(S, 1, 2))


def _logs(deformed):
    R, _ = acap.polar(T.acap.deformation_gradients(deformed))
    return R, *rotations.matrix_to_axis_angle(R)


@pytest.mark.parametrize("angle", [0.0, 2.0, 4.0, 6.5, 10.0])
def test_consistency_is_never_rougher_than_greedy(angle):
    R, axis, theta = _logs(deform.twist(bar(), angle, axis=1))
    greedy = acap.greedy_log(axis, theta, T.edges)
    best = acap.consistent_log(axis, theta, T.edges)
    for omega in (greedy, best):  # every choice is a log of the same rotations
        assert np.abs(rotations.exp_so3(omega) - R).max() < 1e-9
    principal = axis * theta[:, None]
    rough = {k: acap.roughness(w, T.edges) for k, w in [("greedy", greedy), ("best", best), ("principal", principal)]}
    assert rough["best"] <= min(rough["greedy"], rough["principal"]) + 1e-9
    if np.pi < angle < 2 * np.pi:  # past pi the principal logs flip; consistent ones do not
        assert rough["best"] < 0.1 * rough["principal"]
        assert np.linalg.norm(best, axis=1).max() > np.pi


def test_root_far_from_identity_breaks_vertex_zero_greedy():
    # vertex 0 sits at the twisted end (8 rad), far from the identity
    deformed = deform.twist(bar()[:, [0, 1, 2]] * [1, -1, 1], 8.0, axis=1) * [1, -1, 1]
    R, axis, theta = _logs(deformed)
    assert theta[0] > 0.5  # the root rotation is large
    from_zero = acap.greedy_log(axis, theta, T.edges, root=0)
    best = acap.consistent_log(axis, theta, T.edges)
    assert acap.roughness(best, T.edges) <= acap.roughness(from_zero, T.edges)
    # the smallest-rotation root starts near the identity, so logs near it stay small
    assert np.linalg.norm(best[np.argmin(theta)]) < 0.5


def test_batch_decode_equals_single():
    parts = np.stack([
        acap.encode(deform.bend(bar(), a, toward=2), T, encoding="reference") for a in (0.2, 0.9, 1.5)
    ])
    centers = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [-1.0, 0.5, 0.0]])
    batch = acap.decode(parts, center=centers)
    for k in range(3):
        single = acap.decode(parts[k], center=centers[k])
        assert np.abs(batch[k] - single).max() < 1e-12
        assert np.allclose(single.mean(axis=0), centers[k])
    assert np.allclose(acap.decode(parts, chunk=2), acap.decode(parts, chunk=64))


def test_float32_features_decode_in_float32_within_their_precision():
    f = np.stack([acap.encode(deform.twist(bar(), a), T, encoding="reference") for a in (0.5, 3.0, 6.0)])
    assert acap.work_dtype(np.float16) == acap.work_dtype(np.float32) == np.float32
    assert acap.work_dtype(np.float64) == np.float64
    for dtype in (np.float32, np.float16):
        low = f.astype(dtype)
        exact = acap.decode(low.astype(np.float64))  # the same numbers, float64 work
        got = acap.decode(low)
        assert got.dtype == np.float64
        assert np.abs(got - exact).max() < 1e-6 * np.linalg.norm(np.ptp(exact[0], axis=0)), dtype


def test_pinned_solve_in_column_chunks_equals_one_solve(rng):
    ref = T.acap
    b = rng.normal(size=(len(T.vertices) - 1, 2 * acap.SOLVE_COLUMNS + 1))
    x = ref.solve_pinned(b, backend="superlu")
    assert np.abs(x - ref.solver.solve(b)).max() < 1e-9 * np.abs(x).max()
    assert np.abs(ref.laplacian[1:, 1:] @ x - b).max() < 1e-8 * np.abs(b).max()


def test_cholesky_solve_equals_superlu_for_many_columns(rng):
    ref = T.acap
    b = rng.normal(size=(len(T.vertices) - 1, 3 * 40))
    x = ref.solve_pinned(b, backend="cholesky")
    assert np.abs(x - ref.solve_pinned(b, backend="superlu")).max() < 1e-10 * np.abs(x).max()
    assert np.abs(ref.laplacian[1:, 1:] @ x - b).max() < 1e-8 * np.abs(b).max()


def test_batched_rhs_equals_the_per_edge_operator(rng):
    ref = T.acap
    feats = acap.IDENTITY_FEATURE + rng.normal(scale=0.3, size=(5, len(T.vertices), 9))
    grads = acap.deformation_from_features(feats)  # (part, vertex, x, y)
    expected = ref.rhs(grads)  # columns (part, coordinate)
    b = ref.rhs_blocks @ grads.transpose(3, 1, 0, 2).reshape(-1, 15)  # rows (y, vertex), columns (part, x)
    assert np.abs(b - expected).max() < 1e-13
    assert ref.rhs_blocks.nnz < ref.rhs_operator.nnz / 10
    # the batched decode's layout: entries (x, y, vertex, part), rows (vertex, x), columns part
    entries = acap.gradient_entries(np.ascontiguousarray(feats.transpose(2, 1, 0)))
    assert np.abs(entries - grads.transpose(2, 3, 1, 0)).max() < 1e-15
    by_vertex = ref.rhs_by_vertex @ entries.reshape(-1, 5)
    assert np.abs(by_vertex.reshape(-1, 3, 5).transpose(0, 2, 1).reshape(-1, 15) - expected).max() < 1e-13
    assert ref.rhs_by_vertex.nnz == 3 * ref.rhs_blocks.nnz


def test_rotations_at_zero_and_near_pi_match_rodrigues(rng):
    omega = np.vstack([np.zeros(3), [1e-9, 0, 0], rng.normal(size=(50, 3)), [np.pi - 1e-7, 0, 0]])
    f = acap.pack_features(omega, np.broadcast_to(np.eye(3), (len(omega), 3, 3)))
    got = acap.deformation_from_features(f)
    assert np.abs(got - Rotation.from_rotvec(omega).as_matrix()).max() < 1e-14


@pytest.mark.parametrize("largest", [3.16, 7.0, np.nan])
def test_taylor_and_trig_rotations_match_rodrigues(rng, largest):
    """float64 angles up to 3.16 take the Taylor polynomials, a batch with a larger angle
    (or a NaN) takes sin and cos: both give Rodrigues' rotations to float64 rounding."""
    axes = rng.normal(size=(2000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([[0.0, 1e-12, 1e-5, np.pi / 2, np.pi, 3.16], rng.uniform(0, 3.16, 1993), [largest]])
    omega = axes * angles[:, None]
    f = acap.pack_features(omega, np.broadcast_to(np.eye(3), (len(omega), 3, 3)))
    got = acap.deformation_from_features(f)
    finite = np.isfinite(angles)
    assert np.abs(got[finite] - Rotation.from_rotvec(omega[finite]).as_matrix()).max() < 4e-15
    assert np.isnan(got[~finite]).all()


def test_any_reference_mesh_round_trips(rng):
    v, f = box_mesh(segments=4, half_extent=1.0)
    v = v + rng.normal(scale=0.02, size=v.shape)  # irregular triangles, negative cotangents
    R = Rotation.from_rotvec([0.4, 0.1, -0.7]).as_matrix()
    feats = acap.encode(0.5 * v @ R.T, (v, f), encoding="reference")
    assert np.abs(acap.decode(feats, reference=(v, f)) - (0.5 * (v - v.mean(0)) @ R.T + v.mean(0))).max() < 1e-9


def test_bad_inputs_name_the_reason():
    with pytest.raises(InputError, match="has 10 vertices"):
        acap.encode(np.zeros((10, 3)), T, encoding="reference")
    bad = T.vertices.copy()
    bad[5] = np.nan
    with pytest.raises(InputError, match="NaN"):
        acap.encode(bad, T, encoding="reference")
    collapsed = T.vertices.copy()
    collapsed[T.faces[0]] = collapsed[T.faces[0, 0]]
    with pytest.raises(InputError, match="degenerate"):
        acap.encode(T.vertices, (collapsed, T.faces), encoding="reference")
    with pytest.raises(InputError, match=r"expected \(k, 5402, 9\)"):
        acap.decode(np.zeros((5402, 8)))
    with pytest.raises(InputError, match="NaN"):
        acap.decode(np.full((5402, 9), np.nan))
    batch = np.tile(acap.IDENTITY_FEATURE, (6, 5402, 1))
    batch[5, 17, 8] = np.inf  # in the last chunk, in a channel the right-hand side may drop
    with pytest.raises(InputError, match="NaN or infinite"):
        acap.decode(batch, chunk=4)
    unchecked = acap.decode(batch, chunk=4, check_finite=False)  # NaN vertices for that part only
    assert not np.isfinite(unchecked[5]).all() and np.isfinite(unchecked[:5]).all()
    v, f = box_mesh(segments=1)
    two = (np.vstack([v, v + 3.0]), np.vstack([f, f + len(v)]))
    with pytest.raises(InputError, match="2 pieces"):
        acap.decode(np.tile(acap.IDENTITY_FEATURE, (len(two[0]), 1)), reference=two)


def test_sexp_rule():
    x = np.array([-1.0, 0.0, 2.0, np.nan, 1e6])
    assert np.allclose(acap.sexp(x), [np.exp(-1.0), 1.0, 3.0, 1.0, 1.0])
