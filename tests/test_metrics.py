import itertools

import numpy as np
import pytest

from acapkit import metrics
from acapkit.errors import InputError


def brute_chamfer(a, b, squared=True):
    """The definition, from the full distance matrix."""
    d = np.linalg.norm(a[:, None] - b[None], axis=2)
    if squared:
        d = d * d
    return (d.min(axis=1).mean() + d.min(axis=0).mean()) / 2.0


def blob(rng, n=150):
    """A perturbed ellipsoid surface at a random place: shapes that are near but distinct."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * rng.uniform(0.2, 0.5, 3) + rng.uniform(-0.3, 0.3, 3) + rng.normal(scale=0.01, size=(n, 3))


def square(z, side):
    """A square of the given side in the plane z, two triangles."""
    v = np.array([[0, 0, z], [side, 0, z], [side, side, z], [0, side, z]], dtype=float)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def test_sample_shape_is_deterministic_and_area_weighted():
    parts = [square(0.0, 1.0), square(5.0, np.sqrt(3.0))]  # areas 1 and 3
    p = metrics.sample_shape(parts, 4000, seed=3)
    assert p.shape == (4000, 3)
    np.testing.assert_array_equal(p, metrics.sample_shape(parts, 4000, seed=3))
    assert not np.array_equal(p, metrics.sample_shape(parts, 4000, seed=4))
    on_first = np.isclose(p[:, 2], 0.0)
    assert on_first.sum() + np.isclose(p[:, 2], 5.0).sum() == 4000  # every point on a part
    assert abs(on_first.mean() - 0.25) < 0.03
    assert (p[on_first, :2] >= 0).all() and (p[on_first, :2] <= 1).all()


def test_chamfer_of_a_set_with_itself_is_zero_and_symmetric(rng):
    a, b = rng.normal(size=(200, 3)), rng.normal(size=(150, 3))
    assert metrics.chamfer(a, a) == 0.0
    assert metrics.chamfer(a, a[::-1]) == 0.0
    assert metrics.chamfer(a, b) == metrics.chamfer(b, a)
    for squared in (True, False):
        assert metrics.chamfer(a, b, squared) == pytest.approx(brute_chamfer(a, b, squared), rel=1e-12)


def test_chamfer_of_a_shifted_grid_is_the_shift():
    grid = np.stack(np.meshgrid(*[np.arange(5.0)] * 3), axis=-1).reshape(-1, 3)
    t = np.array([0.1, -0.2, 0.15])  # shorter than half the spacing: each point's neighbour is its copy
    assert metrics.chamfer(grid, grid + t) == pytest.approx(t @ t, rel=1e-12)
    assert metrics.chamfer(grid, grid + t, squared=False) == pytest.approx(np.linalg.norm(t), rel=1e-12)


def test_chamfer_is_the_mean_of_the_two_directions_not_their_sum():
    a = np.zeros((1, 3))
    b = np.array([[0.0, 0, 0], [2.0, 0, 0]])
    # a -> b: 0; b -> a: (0 + 4) / 2 squared, (0 + 2) / 2 plain
    assert metrics.chamfer(a, b) == pytest.approx(1.0)
    assert metrics.chamfer(a, b, squared=False) == pytest.approx(0.5)


def test_emd_equals_the_best_permutation_on_tiny_sets(rng):
    for _ in range(5):
        a, b = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
        best = min(np.linalg.norm(a - b[list(p)], axis=1).mean() for p in itertools.permutations(range(6)))
        assert metrics.emd(a, b) == pytest.approx(best, rel=1e-12)


def test_emd_is_at_least_its_lower_bounds(rng):
    for _ in range(5):
        a, b = blob(rng, 80), blob(rng, 80)
        value = metrics.emd(a, b)
        assert value >= np.linalg.norm(a.mean(axis=0) - b.mean(axis=0)) - 1e-12  # |mean(a - pi(a))|
        one_way = np.linalg.norm(a[:, None] - b[None], axis=2)
        assert value >= one_way.min(axis=1).mean() - 1e-12  # each point's match is no nearer than its neighbour
        assert value >= one_way.min(axis=0).mean() - 1e-12


def test_emd_of_a_translated_set_is_the_translation(rng):
    a = rng.normal(size=(40, 3))
    t = np.array([0.3, 0.0, -0.4])
    assert metrics.emd(a, rng.permutation(a) + t) == pytest.approx(0.5, rel=1e-12)
    assert metrics.emd(a, rng.permutation(a)) == pytest.approx(0.0, abs=1e-15)


def test_chamfer_matrix_is_every_pair(rng):
    A, B = [blob(rng, 60) for _ in range(3)], [blob(rng, 70) for _ in range(4)]
    D = metrics.chamfer_matrix(A, B, workers=2)
    assert D.shape == (3, 4)
    for i, j in itertools.product(range(3), range(4)):
        assert D[i, j] == metrics.chamfer(A[i], B[j])


@pytest.mark.parametrize("squared", [True, False])
def test_voxel_bounds_never_exceed_the_distance(rng, squared):
    A = [blob(rng, 100) for _ in range(6)] + [rng.uniform(-0.5, 0.5, (50, 3))]
    B = [blob(rng, 120) for _ in range(5)] + [A[0].copy()]
    D = metrics.chamfer_matrix(A, B, squared)
    for resolution in (4, 16, 64):
        ab, ba = metrics.chamfer_lower_bounds(A, B, squared, resolution, block=2)
        assert ((ab + ba) / 2 <= D * (1 + 1e-9)).all()
        assert (ab + ba).max() > 0  # and they bound something


def assert_same(fast, brute):
    np.testing.assert_array_equal(fast.nearest_reference, brute.nearest_reference)
    np.testing.assert_array_equal(fast.nearest_generated, brute.nearest_generated)
    np.testing.assert_array_equal(fast.quality_distances, brute.quality_distances)
    np.testing.assert_array_equal(fast.coverage_distances, brute.coverage_distances)
    assert (fast.coverage, fast.quality, fast.coverage_fraction) == (brute.coverage, brute.quality,
                                                                     brute.coverage_fraction)  # fmt: skip


@pytest.mark.parametrize("squared", [True, False])
def test_coverage_quality_matches_brute_force(rng, squared):
    refs = [blob(rng, 150) for _ in range(14)]
    refs.append(refs[3].copy())  # a tie: both copies are as near to everything
    gens = [blob(rng, 130) for _ in range(10)] + [refs[7].copy(), refs[3] + 0.002]
    brute = metrics.coverage_quality_from_matrix(metrics.chamfer_matrix(gens, refs, squared))
    for workers in (1, 2):
        fast = metrics.coverage_quality(gens, refs, squared, workers=workers, chunk=7)
        assert_same(fast, brute)
        assert fast.pairs_computed < len(gens) * len(refs)
    assert brute.nearest_reference[-2] == 7 and brute.quality_distances[-2] == 0.0
    assert brute.nearest_reference[-1] == 3  # not its copy 14: ties go to the lower index


def test_coverage_quality_definitions_by_hand():
    at = [np.array([[x, 0.0, 0.0]]) for x in (0.0, 10.0, 20.0)]
    refs = at
    gens = [at[0] + 0.1, at[0] + 0.3, at[2] + 0.2]
    cq = metrics.coverage_quality(gens, refs)
    np.testing.assert_array_equal(cq.nearest_reference, [0, 0, 2])
    np.testing.assert_array_equal(cq.nearest_generated, [0, 1, 2])
    assert cq.coverage_fraction == pytest.approx(2 / 3)
    step = np.array([1.0, 1.0, 1.0])
    quality = (0.01 + 0.09 + 0.04) * (step @ step) / 3  # squared distances of each generated shape
    assert cq.quality == pytest.approx(quality)
    coverage = (0.01 * 3 + (10 - 0.3) ** 2 + 0.3**2 * 2 + 0.04 * 3) / 3  # reference 1's nearest is gens[1]
    assert cq.coverage == pytest.approx(coverage)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((0, 3)), "empty"),
        (np.array([[0.0, np.nan, 0.0]]), "NaN"),
        (np.zeros((4, 2)), r"\(n, 3\)"),
        ("points", "array of numbers"),
    ],
)
def test_bad_point_sets_are_refused(bad, match):
    good = np.zeros((4, 3))
    for fn in (metrics.chamfer, metrics.emd):
        with pytest.raises(InputError, match=match):
            fn(good, bad)
    with pytest.raises(InputError, match=match):
        metrics.coverage_quality([good], [good, bad])


def test_bad_inputs_are_refused():
    with pytest.raises(InputError, match="same size"):
        metrics.emd(np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError, match="no point sets"):
        metrics.coverage_quality([], [np.zeros((2, 3))])
    with pytest.raises(InputError, match="at least one part"):
        metrics.sample_shape([], 10)
    v, f = square(0.0, 1.0)
    with pytest.raises(InputError, match="out of range"):
        metrics.sample_shape([(v, f + 2)], 10)
    with pytest.raises(InputError, match="at least one point"):
        metrics.sample_shape([(v, f)], 0)
    with pytest.raises(ValueError):  # InputError is a ValueError
        metrics.chamfer(np.zeros((3, 3)), np.full((3, 3), np.inf))
