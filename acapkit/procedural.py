"""Procedural part meshes with known geometry, for testing and benchmarking registration.

Each function returns ``(vertices (n, 3) float, faces (m, 3) int)`` of a closed,
outward-oriented surface unless said otherwise, with its own tessellation (not the
template's). Sizes are in metres-like units of furniture parts; parts are y-up.
"""

import numpy as np
import trimesh

from acapkit import deform


def cylinder(radius=0.03, height=0.6, sections=48):
    """A round leg along y."""
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return _y_up(m)


def capsule(radius=0.04, height=0.5):
    """A rounded bar along y (hemispherical ends)."""
    m = trimesh.creation.capsule(height=height, radius=radius, count=[24, 24])
    return _y_up(m)


def bent_plank(size=(0.4, 0.03, 0.12), angle=0.9, subdivisions=4):
    """A plank along x bent upward by ``angle`` radians (a curved back slat)."""
    m = _subdivided_box(size, subdivisions)
    v = deform.bend(m.vertices, angle, axis=0, toward=1)
    return v, np.asarray(m.faces)


def l_bracket(leg=0.3, arm=0.25, thickness=0.04, depth=0.05):
    """An L-shaped arm: a vertical leg and a horizontal arm, one closed surface."""
    profile = np.array(
        [[0, 0], [arm, 0], [arm, thickness], [thickness, thickness], [thickness, leg], [0, leg]], dtype=float
    )
    return _prism(profile, depth)


def thin_panel(size=(0.45, 0.002, 0.4), subdivisions=3):
    """A flat seat panel 2 mm thick."""
    m = _subdivided_box(size, subdivisions)
    return np.asarray(m.vertices), np.asarray(m.faces)


def torus_segment(major=0.25, minor=0.03, sweep=np.pi, sections=(64, 20)):
    """A tube swept along an arc of ``sweep`` radians, capped at both ends."""
    nu, nv = sections
    u = np.linspace(0.0, sweep, nu)
    v = np.linspace(0.0, 2 * np.pi, nv, endpoint=False)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    ring = major + minor * np.cos(vv)
    points = np.stack([ring * np.cos(uu), minor * np.sin(vv), ring * np.sin(uu)], axis=-1).reshape(-1, 3)
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b = idx[:-1], idx[1:]
    a1, b1 = np.roll(a, -1, axis=1), np.roll(b, -1, axis=1)
    faces = np.concatenate([np.stack([a, a1, b], -1).reshape(-1, 3), np.stack([b, a1, b1], -1).reshape(-1, 3)])
    # caps: a centre vertex at each end
    ends = [(0, np.array([major, 0.0, 0.0])), (nu - 1, np.array([major * np.cos(sweep), 0.0, major * np.sin(sweep)]))]
    caps = []
    for k, (row, _) in enumerate(ends):
        c = len(points) + k
        ring_ids = idx[row]
        fan = np.stack([np.full(nv, c), np.roll(ring_ids, -1), ring_ids], -1)
        caps.append(fan if k == 0 else fan[:, [0, 2, 1]])
    points = np.vstack([points, ends[0][1], ends[1][1]])
    faces = np.concatenate([faces] + caps)
    return _outward(points, faces)


def bevelled_bar(size=(0.05, 0.6, 0.05), bevel=0.012):
    """A square bar along y with chamfered long edges (an octagonal cross-section)."""
    w, h, d = np.asarray(size) / 2.0
    b = bevel
    octagon = np.array(
        [[w - b, d], [w, d - b], [w, -d + b], [w - b, -d], [-w + b, -d], [-w, -d + b], [-w, d - b], [-w + b, d]]
    )
    points = np.array([[x, y, z] for x, z in octagon for y in (-h, h)])
    m = trimesh.convex.convex_hull(points)
    m = m.subdivide().subdivide()
    return np.asarray(m.vertices), np.asarray(m.faces)


#: The benchmark and test set: name -> builder.
PARTS = {
    "cylinder": cylinder,
    "capsule": capsule,
    "bent plank": bent_plank,
    "L-bracket": l_bracket,
    "thin panel": thin_panel,
    "torus segment": torus_segment,
    "bevelled bar": bevelled_bar,
}

#: Smooth genus-0 parts (the accuracy target applies to them).
SMOOTH = ("cylinder", "capsule", "bent plank", "torus segment", "bevelled bar")


def _subdivided_box(size, subdivisions):
    m = trimesh.creation.box(extents=size)
    for _ in range(subdivisions):
        m = m.subdivide()
    return m


def _prism(profile, depth):
    """Extrude a counter-clockwise polygon, star-shaped from its first vertex, along z."""
    k = len(profile)
    bottom = np.column_stack([profile, np.zeros(k)])
    top = np.column_stack([profile, np.full(k, depth)])
    fan = np.array([[0, i, i + 1] for i in range(1, k - 1)])
    ring = np.arange(k)
    nxt = np.roll(ring, -1)
    sides = np.concatenate([np.stack([ring, nxt, nxt + k], 1), np.stack([ring, nxt + k, ring + k], 1)])
    faces = np.concatenate([fan[:, ::-1], fan + k, sides])
    m = trimesh.Trimesh(np.vstack([bottom, top]), faces, process=False)
    for _ in range(3):  # a finer tessellation, as a scanned or modelled part would have
        m = m.subdivide()
    return _outward(np.asarray(m.vertices), np.asarray(m.faces))


def _y_up(m):
    v = np.asarray(m.vertices, dtype=np.float64)[:, [0, 2, 1]] * np.array([1.0, 1.0, -1.0])
    return v, np.asarray(m.faces, dtype=np.int64)


def _outward(points, faces):
    tri = points[faces]
    signed = np.einsum("ij,ij->", tri[:, 0], np.cross(tri[:, 1], tri[:, 2]))
    return points, (faces if signed > 0 else faces[:, ::-1].copy())
