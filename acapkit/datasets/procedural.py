"""Procedural part meshes with known geometry, for testing and benchmarking registration.

Each function returns ``(vertices (n, 3) float, faces (m, 3) int)`` of a closed,
outward-oriented surface unless said otherwise, with its own tessellation (not the
template's). Sizes are in metres-like units of furniture parts; parts are y-up.
"""

import numpy as np
import trimesh

from acapkit.geometry import deformations as deform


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


# -- CAD-like low-poly parts ------------------------------------------------------------
# Exported CAD models triangulate each planar face with as few triangles as its outline
# allows: fans and strips of long, thin triangles, sharp edges, tessellated curves only
# where the part is round. These builders make such meshes.


def cad_slab(size=(0.55, 0.021, 0.28), corner=0.03, corner_segments=24, edge_segments=(40, 24)):
    """A seat or back slab: a rounded rectangle (in x-z) extruded ``size[1]`` thick.

    Top and bottom are fans from their centre to the outline (long thin triangles), the
    rim one quad per outline edge: 896 faces for the defaults.
    """
    w, t, d = np.asarray(size, dtype=np.float64) / 2.0
    profile = _rounded_rectangle(w, d, corner, corner_segments, edge_segments)
    return _sweep(profile, np.array([-t, t]))


def cad_leg(size=(0.04, 0.78, 0.08), taper=0.6, bend=0.0, chamfer=0.006, stations=5):
    """A long leg along y with a chamfered rectangular section, tapering to ``taper`` of
    its section at the top and bent sideways (along x) by ``bend`` of its length.

    Coarse: an octagon section and ``stations`` rings along the length, so the sides are
    strips of triangles 8-14 times longer than wide (240 faces for the defaults).
    """
    w, h, d = np.asarray(size, dtype=np.float64) / 2.0
    c = chamfer
    profile = np.array([[w - c, -d], [w, -d + c], [w, d - c], [w - c, d], [-w + c, d], [-w, d - c], [-w, -d + c], [-w + c, -d]])
    y = np.linspace(-h, h, stations)
    u = (y + h) / (2.0 * h)
    scale = 1.0 + (taper - 1.0) * u
    offset = np.zeros((stations, 2))
    offset[:, 0] = bend * 2.0 * h * u**2
    return _sweep(profile, y, scale, offset, subdivide_profile=3)


def cad_l_corner(leg=0.3, arm=0.25, thickness=0.04, depth=0.05):
    """An L-shaped bracket with sharp edges and the fewest triangles: each planar face in
    as few long triangles as it allows (28 faces), the inner corner a sharp crease."""
    profile = np.array(
        [[0, 0], [arm, 0], [arm, thickness], [thickness, thickness], [thickness, leg], [0, leg]], dtype=float
    )
    k = len(profile)
    bottom = np.column_stack([profile, np.zeros(k)])
    top = np.column_stack([profile, np.full(k, depth)])
    cap = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    ring = np.arange(k)
    nxt = np.roll(ring, -1)
    sides = np.concatenate([np.stack([ring, nxt, nxt + k], 1), np.stack([ring, nxt + k, ring + k], 1)])
    faces = np.concatenate([cap[:, ::-1], cap + k, sides])
    return _outward(np.vstack([bottom, top]), faces)


def t_soup():
    """A T of two boxes given as one soup, 24 faces: the stem's top face lies on the bar's
    bottom face inside it (a branching part, as modelling tools export unions)."""
    bar, stem = trimesh.creation.box([0.3, 0.04, 0.05]), trimesh.creation.box([0.04, 0.25, 0.05])
    stem.apply_translation([0.0, -0.145, 0.0])
    t = trimesh.util.concatenate([bar, stem])
    return np.asarray(t.vertices), np.asarray(t.faces)


def flat_ring(sections=16, inner=0.125, outer=0.25):
    """A zero-thickness annulus in the plane z = 0, ``2 sections`` vertices and faces: a
    flat part with a hole (a washer, a chair's ring), whose outline is two loops."""
    a = np.linspace(0.0, 2.0 * np.pi, sections, endpoint=False)
    ring = np.column_stack([np.cos(a), np.sin(a), np.zeros(sections)])
    i = np.arange(sections)
    j = (i + 1) % sections
    faces = np.concatenate([np.column_stack([i, j, sections + j]), np.column_stack([i, sections + j, sections + i])])
    return np.vstack([outer * ring, inner * ring]), faces


def face_soup(vertices, faces, seed=0):
    """The same surface as a face soup: every face with its own three vertex copies,
    faces shuffled and one in three wound the other way (as many exporters write)."""
    rng = np.random.default_rng(seed)
    f = np.asarray(faces)[rng.permutation(len(faces))]
    f[::3] = f[::3, ::-1]
    v = np.asarray(vertices, dtype=np.float64)[f].reshape(-1, 3)
    return v, np.arange(len(v)).reshape(-1, 3)


def _rounded_rectangle(w, d, r, corner_segments, edge_segments):
    """Counter-clockwise outline ``(k, 2)`` of a ``2w x 2d`` rectangle with corner radius ``r``,
    straight edges split in ``edge_segments`` (along x, along the other axis)."""
    points = []
    corners = [(w - r, d - r, 0.0), (-w + r, d - r, 0.5 * np.pi), (-w + r, -d + r, np.pi), (w - r, -d + r, 1.5 * np.pi)]
    for k, (cx, cz, a0) in enumerate(corners):
        a = a0 + np.linspace(0.0, 0.5 * np.pi, corner_segments + 1)
        points.extend(np.column_stack([cx + r * np.cos(a), cz + r * np.sin(a)]))
        nxt = corners[(k + 1) % 4]
        end = points[-1]
        start = np.array([nxt[0] + r * np.cos(nxt[2]), nxt[1] + r * np.sin(nxt[2])])
        m = edge_segments[k % 2]
        points.extend(end + (start - end) * (np.arange(1, m) / m)[:, None])
    return np.array(points)


def _sweep(profile, y, scale=None, offset=None, subdivide_profile=1):
    """Close a counter-clockwise profile ``(k, 2)`` in x-z swept through stations ``y``:
    rings of the profile (scaled, offset), quads split into two triangles, fan caps."""
    if subdivide_profile > 1:
        nxt = np.roll(profile, -1, axis=0)
        t = np.arange(subdivide_profile) / subdivide_profile
        profile = (profile[:, None] + (nxt - profile)[:, None] * t[None, :, None]).reshape(-1, 2)
    k, s = len(profile), len(y)
    scale = np.ones(s) if scale is None else scale
    offset = np.zeros((s, 2)) if offset is None else offset
    rings = [np.column_stack([p[:, 0], np.full(k, yy), p[:, 1]]) for yy, p in zip(y, profile[None] * scale[:, None, None] + offset[:, None])]
    centres = [r.mean(axis=0) for r in (rings[0], rings[-1])]
    v = np.vstack(rings + centres)
    ring = np.arange(k)
    nxt = np.roll(ring, -1)
    faces = []
    for i in range(s - 1):
        a, b = i * k + ring, (i + 1) * k + ring
        an, bn = i * k + nxt, (i + 1) * k + nxt
        faces += [np.stack([a, b, an], 1), np.stack([an, b, bn], 1)]
    c0, c1 = s * k, s * k + 1
    faces += [np.stack([np.full(k, c0), ring, nxt], 1), np.stack([np.full(k, c1), (s - 1) * k + nxt, (s - 1) * k + ring], 1)]
    return _outward(v, np.concatenate(faces))


#: CAD-like low-poly parts (:func:`cad_slab`, :func:`cad_leg`, ...): name -> builder.
CAD_PARTS = {
    "CAD seat slab": cad_slab,
    "CAD back slab": lambda: cad_slab((0.5, 0.025, 0.45), corner=0.05, corner_segments=8, edge_segments=(16, 14)),
    "CAD tapered leg": cad_leg,
    "CAD bent leg": lambda: cad_leg(bend=0.08),
    "CAD straight leg": lambda: cad_leg(taper=1.0, stations=2),
    "CAD L-corner": cad_l_corner,
    "CAD slab soup": lambda: face_soup(*cad_slab()),
    "CAD leg soup": lambda: face_soup(*cad_leg(bend=0.05)),
}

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
