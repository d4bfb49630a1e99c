import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acapkit.errors import InputError
from acapkit.geometry.boxes import UNIT_CORNERS, Box, canonical_frame, fit_obb, hull_points, pca_obb, sorted_unique
from acapkit.geometry.template import get_template


def random_box(rng):
    rot = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return Box(rng.normal(size=3), rng.uniform(0.1, 2.0, size=3), rot)


def box_surface_points(box, n, rng):
    """Uniform-ish samples on the surface of a box."""
    u = rng.uniform(-0.5, 0.5, size=(n, 3))
    face_axis = rng.integers(0, 3, size=n)
    u[np.arange(n), face_axis] = rng.choice([-0.5, 0.5], size=n)
    return box.from_unit_cube(u)


def test_conversions_round_trip_exactly(rng):
    for _ in range(50):
        box = random_box(rng)
        for other in (
            Box.from_structurenet(box.to_structurenet()),
            Box.from_quaternion_form(box.to_quaternion_form()),
            Box.from_matrix(box.to_matrix()),
            Box.from_corners(box.corners()),
        ):
            assert np.abs(other.center - box.center).max() < 1e-12
            assert np.abs(other.size - box.size).max() < 1e-12
            assert np.abs(other.rotation - box.rotation).max() < 1e-12
        q = box.to_quaternion_form()[6:]
        assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)


def test_unit_cube_mapping_and_template_placement(rng):
    box = random_box(rng)
    u = rng.uniform(-0.5, 0.5, size=(100, 3))
    assert np.allclose(box.to_unit_cube(box.from_unit_cube(u)), u, atol=1e-12)
    assert np.allclose(box.to_matrix() @ np.r_[u[0], 1.0], np.r_[box.from_unit_cube(u[:1])[0], 1.0])
    t = get_template()
    placed = box.place_template(t.vertices)
    corners = np.abs(t.vertices).min(axis=1) == 0.25  # the 8 cube corners
    assert corners.sum() == 8
    assert box.contains(placed).all()
    d = np.linalg.norm(placed[corners][:, None] - box.corners()[None], axis=2)
    assert np.allclose(d.min(axis=1), 0.0, atol=1e-12)


def test_fit_recovers_a_rotated_box(rng):
    box = random_box(rng)
    points = box_surface_points(box, 3000, rng)
    fit = fit_obb(points)
    assert np.isclose(fit.volume, box.volume, rtol=1e-3)
    assert np.allclose(np.sort(fit.size), np.sort(box.size), rtol=1e-3)
    assert np.allclose(fit.center, box.center, atol=1e-3 * box.size.max())
    assert np.isclose(np.linalg.det(fit.rotation), 1.0)
    assert fit.contains(points, tol=1e-6).all()


def test_canonical_frame_follows_the_world_axes():
    tilt = Rotation.from_euler("y", 10, degrees=True).as_matrix()
    # axes given out of order and with flipped signs
    scrambled = tilt[:, [2, 0, 1]] * np.array([-1.0, 1.0, -1.0])
    r, s = canonical_frame(scrambled, np.array([3.0, 1.0, 2.0]))
    assert np.allclose(r, tilt) and np.allclose(s, [1.0, 2.0, 3.0])
    # an axis-aligned part mesh: exact identity frame, sizes along x, y, z
    points = get_template().vertices * [0.6, 2.0, 0.2]
    fit = fit_obb(points)
    assert np.array_equal(fit.rotation, np.eye(3))
    assert np.allclose(fit.size, [0.3, 1.0, 0.1])


def test_fit_is_deterministic_under_permutation_and_resampling(rng):
    box = random_box(rng)
    points = box_surface_points(box, 2000, rng)
    a = fit_obb(points)
    b = fit_obb(points[rng.permutation(len(points))])
    assert np.array_equal(a.to_structurenet(), b.to_structurenet())
    c = fit_obb(box_surface_points(box, 4000, rng))
    assert np.abs(c.to_structurenet() - a.to_structurenet()).max() < 2e-2


def test_hull_fit_beats_pca_on_uneven_sampling(rng):
    # a flat slab with many samples crowded on one diagonal band skews the covariance
    box = Box(np.zeros(3), np.array([2.0, 1.0, 0.2]), np.eye(3))
    points = box_surface_points(box, 400, rng)
    band = rng.uniform(-0.5, 0.5, size=(3000, 1)) * np.array([[1.0, 0.5, 0.0]]) * 1.8
    points = np.vstack([points, box.from_unit_cube(np.clip(band, -0.5, 0.5))])
    fit, pca = fit_obb(points), pca_obb(points)
    assert np.isclose(fit.volume, box.volume, rtol=1e-3)
    assert pca.volume > 1.2 * fit.volume


def test_degenerate_point_sets():
    flat = np.random.default_rng(0).uniform(-1, 1, size=(200, 3)) * [1.0, 0.5, 0.0]
    fit = fit_obb(flat)
    assert np.isclose(fit.size.min(), 1e-3 * fit.size.max())
    line = np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 2.0])
    fit = fit_obb(line)
    assert np.isclose(fit.size.max(), 3.0) and np.allclose(np.sort(fit.size)[:2], 3e-3)
    point = fit_obb(np.array([[1.0, 2.0, 3.0]] * 4))
    assert np.allclose(point.center, [1, 2, 3]) and (point.size > 0).all()
    with_nan = np.vstack([flat, [[np.nan, 0, 0]]])
    assert np.allclose(fit_obb(with_nan).to_structurenet(), fit_obb(flat).to_structurenet())
    with pytest.raises(InputError, match="no finite points"):
        fit_obb(np.full((3, 3), np.nan))
    with pytest.raises(InputError, match=r"\(n, 3\)"):
        fit_obb(np.zeros((4, 2)))


def test_bad_box_parameters():
    with pytest.raises(InputError, match="12 finite"):
        Box.from_structurenet([0.0] * 11)
    with pytest.raises(InputError, match="zero-length"):
        Box.from_structurenet([0, 0, 0, 1, 1, 1, 0, 0, 0, 0, 1, 0])
    with pytest.raises(InputError, match="rotation"):
        Box.from_matrix(np.diag([1.0, 1.0, -1.0, 1.0]))
    assert UNIT_CORNERS.shape == (8, 3)


def test_sorted_unique_is_numpy_unique(rng):
    p = np.round(rng.normal(size=(500, 3)), 1)  # many repeated rows
    p = np.concatenate([p, p[:50], [[0.0, 0.0, 0.0], [-0.0, 0.0, 0.0]]])
    np.testing.assert_array_equal(sorted_unique(p), np.unique(p, axis=0))
    assert sorted_unique(np.zeros((0, 3))).shape == (0, 3)


def test_boxes_from_hull_points_are_the_boxes_of_all_points(rng):
    parts = [box_surface_points(random_box(rng), 400, rng) for _ in range(3)]
    for p in parts:
        hull = hull_points(p)
        assert len(hull) < len(p)
        np.testing.assert_allclose(fit_obb(hull).to_structurenet(), fit_obb(p).to_structurenet(), atol=1e-12)
    # a parent's box: the hull of its children's hulls is the hull of all their points
    union = hull_points(np.concatenate([hull_points(p) for p in parts]))
    np.testing.assert_array_equal(union, hull_points(np.concatenate(parts)))
    flat = np.c_[rng.random((200, 2)), np.zeros(200)]
    np.testing.assert_allclose(fit_obb(hull_points(flat)).to_structurenet(), fit_obb(flat).to_structurenet(),
                               atol=1e-12)  # fmt: skip
    line = np.c_[rng.random(30), np.zeros((30, 2))]
    np.testing.assert_array_equal(hull_points(line), sorted_unique(line))
