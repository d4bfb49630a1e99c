"""SynChair's part geometry: the parameters of a variation and the parts they give.

A geometry variation is a vector of global parameters (:data:`PARAMETERS`, drawn by
:func:`geometry_parameters`); :class:`ChairGeometry` turns it into every part any
structure uses, each a map of the unit cube (:class:`Bar`, :class:`Slab`, or an exact
mirror copy), evaluated on a :class:`Tessellation` of the cube (the template's, or another
for ``--remesh``). Frame and units are PartNet's: metres, y up, the floor at ``y = 0``,
the front towards ``+z``, "left" is ``+x``.
"""

import functools
import math
from dataclasses import dataclass

import numpy as np

from acapkit.datasets.synchair.structures import BACK_TYPES, back_surface_parts, structure_leaves
from acapkit.geometry.deformations import round_section, rounded_reach
from acapkit.geometry.template import box_mesh, get_template

# -- geometry parameters ------------------------------------------------------------------


@dataclass(frozen=True)
class Parameter:
    """A global geometry parameter, drawn uniformly from ``[low, high]``."""

    name: str
    low: float
    high: float
    unit: str
    description: str


PARAMETERS = (
    Parameter("seat_width", 0.42, 0.56, "m", "seat extent along x"),
    Parameter("seat_depth", 0.38, 0.52, "m", "seat extent along z"),
    Parameter("seat_height", 0.40, 0.50, "m", "floor to the seat's top face"),
    Parameter("seat_thickness", 0.03, 0.07, "m", "seat slab thickness"),
    Parameter("seat_corner_radius", 0.01, 0.06, "m", "plan-view corner radius of the seat"),
    Parameter("seat_edge_radius", 0.004, 0.015, "m", "rounding of the seat slab's edges"),
    Parameter("leg_width", 0.03, 0.06, "m", "leg section (square) at the top"),
    Parameter("leg_rounding", 0.0, 1.0, "", "leg section corner radius / half width (0 square, 1 round)"),
    Parameter("leg_taper", 0.55, 1.0, "", "leg section scale at the foot"),
    Parameter("leg_turning", 0.0, 0.25, "", "extra section scale at mid height (a turned bulge)"),
    Parameter("leg_splay", 0.0, 0.05, "m", "outward offset of each foot along x and along z"),
    Parameter("leg_inset", 0.02, 0.045, "m", "seat edge to the outer faces of legs, back posts and arm supports"),
    Parameter("stretcher_height", 0.08, 0.18, "m", "floor to the side stretchers' axis"),
    Parameter("stretcher_rise", 0.02, 0.06, "m", "gap from the side stretchers up to the front and back ones"),
    Parameter("stretcher_size", 0.45, 0.7, "", "stretcher section / the legs' foot section"),
    Parameter("back_height", 0.38, 0.55, "m", "seat top to the back's top"),
    Parameter("back_tilt", 0.0, 18.0, "deg", "backward lean of the back"),
    Parameter("back_curvature", 0.0, 0.05, "m", "plan-view bow: forward offset of the back's sides"),
    Parameter("post_width", 0.025, 0.045, "m", "back post extent along x"),
    Parameter("post_depth", 0.025, 0.045, "m", "back post extent along z (rails are 0.8 of it)"),
    Parameter("back_rounding", 0.0, 1.0, "", "corner radius / half section of every back part"),
    Parameter("rail_height", 0.03, 0.06, "m", "height of the back frame's horizontal bars"),
    Parameter("rail_gap", 0.03, 0.10, "m", "seat top to the bottom rail (full frames)"),
    Parameter("bar_width", 0.015, 0.025, "m", "width of vertical bars, height of horizontal bars"),
    Parameter("surface_depth", 0.4, 0.8, "", "back bar and panel thickness / the rails' depth"),
    Parameter("slat_span", 0.5, 0.8, "", "fraction of the open back height the horizontal bars take, from the top"),
    Parameter("arm_height", 0.17, 0.27, "m", "seat top to the armrests' top"),
    Parameter("armrest_width", 0.04, 0.08, "m", "armrest extent along x"),
    Parameter("armrest_thickness", 0.02, 0.04, "m", "armrest extent along y"),
    Parameter("armrest_length", 0.6, 0.95, "", "armrest length / the free depth in front of the back"),
    Parameter("armrest_overhang", 0.0, 0.04, "m", "armrest beyond the support's front face"),
    Parameter("armrest_taper", 0.7, 1.0, "", "armrest section scale at its rear end"),
    Parameter("armsupport_size", 0.35, 0.7, "", "arm support section (square) / the armrest width"),
    Parameter("arm_rounding", 0.0, 1.0, "", "corner radius / half section of armrests and supports"),
)

PARAMETER_NAMES = tuple(p.name for p in PARAMETERS)


def geometry_parameters(geometry_id, seed=0):
    """The parameter vector of one geometry variation.

    Each parameter is drawn uniformly from its range by a generator seeded with
    ``(seed, geometry_id)`` alone, so variation ``g`` is the same whatever the number of
    variations asked for; values are rounded to 6 decimals (the generator uses the
    rounded values, which ``synchair.json`` records).

    Returns
    -------
    dict of str -> float   in the order of :data:`PARAMETERS`
    """
    rng = np.random.default_rng([int(seed), 0, int(geometry_id)])
    draws = rng.random(len(PARAMETERS))
    return {p.name: round(p.low + (p.high - p.low) * float(x), 6) for p, x in zip(PARAMETERS, draws)}


# -- tessellations of the unit cube -------------------------------------------------------


@dataclass(eq=False)
class Tessellation:
    """A closed, outward triangulation of the unit cube ``[-0.5, 0.5]^3`` that parts are
    built on.

    Attributes
    ----------
    name : str
    unit : (n, 3) float           vertices
    faces : (m, 3) int
    mirrors : dict                ``axes -> (n,) int``: ``unit[perm[i]] == M unit[i]`` for
                                  the mirror ``M`` negating those axes (``(0,)``, ``(2,)``, ``(0, 2)``)
    """

    name: str
    unit: np.ndarray
    faces: np.ndarray
    mirrors: dict

    @functools.cached_property
    def faces_block(self):
        """The OBJ face lines, bytes (the same for every part on this tessellation)."""
        return (("f %d %d %d\n" * len(self.faces)) % tuple((self.faces + 1).ravel().tolist())).encode()

    @functools.cached_property
    def vertex_format(self):
        return "v %.6f %.6f %.6f\n" * len(self.unit)

    def mirror(self, vertices, axes):
        """The mirror copy of a part: vertex ``i`` is ``M vertices[perm[i]]``, ``(n, 3)``."""
        signs = np.ones(3)
        signs[list(axes)] = -1.0
        return vertices[self.mirrors[tuple(axes)]] * signs

    def obj_bytes(self, vertices):
        """An OBJ file of a part on this tessellation: 6 decimals, no ``-0.000000``."""
        v = np.round(vertices, 6) + 0.0
        return (self.vertex_format % tuple(v.ravel().tolist())).encode() + self.faces_block


def _tessellation(name, unit, faces):
    unit = np.asarray(unit, dtype=np.float64)
    index = {tuple(row): i for i, row in enumerate(np.round(unit, 9).tolist())}
    mirrors = {}
    for axes in ((0,), (2,), (0, 2)):
        signs = np.ones(3)
        signs[list(axes)] = -1.0
        mirrored = np.round(unit * signs, 9) + 0.0
        mirrors[axes] = np.array([index[tuple(row)] for row in mirrored.tolist()], dtype=np.int64)
    return Tessellation(name, unit, np.asarray(faces, dtype=np.int64), mirrors)


@functools.cache
def template_tessellation():
    """The template box (5402 vertices) as the unit cube: SynChair's parts."""
    template = get_template()
    return _tessellation("template", template.vertices * 2.0, template.faces)


@functools.cache
def remesh_tessellation(segments=24):
    """Another triangulation of the cube for ``--remesh``: ``segments`` per edge
    (``6 s^2 + 2`` vertices, 3458 for 24), graded towards the edges (where parts are
    rounded) and with each quad split along the other diagonal."""
    vertices, faces = box_mesh(segments, 0.5)
    graded = 0.5 * vertices + 0.25 * np.sin(np.pi * vertices)  # odd, keeps the faces at +-0.5
    first, second = faces[0::2], faces[1::2]  # (q01, q10, q00), (q01, q11, q10)
    q01, q10, q00, q11 = first[:, 0], first[:, 1], first[:, 2], second[:, 1]
    flipped = np.stack([np.stack([q00, q01, q11], 1), np.stack([q00, q11, q10], 1)], 1).reshape(-1, 3)
    return _tessellation(f"graded{segments}", graded, flipped)


@functools.cache
def preview_tessellation(segments=6):
    """A coarse cube (6 segments per edge, 218 vertices) for quick pictures."""
    vertices, faces = box_mesh(segments, 0.5)
    return _tessellation(f"grid{segments}", vertices, faces)


# -- part shapes --------------------------------------------------------------------------


@dataclass(frozen=True)
class Bar:
    """A straight bar built from the unit cube.

    The cube is scaled to ``size`` (full extents along world x, y, z; ``size[axis]`` is
    the length), its long edges rounded to ``radius``, each section scaled by
    ``(scale_start + (1 - scale_start) t) (1 + bulge sin^2(pi t))`` with ``t`` in
    ``[0, 1]`` from the ``-axis`` end, and its axis line displaced by
    ``offset_start (1 - t)`` (perpendicular to the axis: a splay), around ``center``.
    """

    center: tuple
    size: tuple
    axis: int
    radius: float = 0.0
    scale_start: float = 1.0
    bulge: float = 0.0
    offset_start: tuple = (0.0, 0.0, 0.0)

    @property
    def section_axes(self):
        return [k for k in range(3) if k != self.axis]

    def section_scale(self, t):
        """``(n,) float`` section scale at axial parameters ``t``."""
        t = np.asarray(t, dtype=np.float64)
        return (self.scale_start + (1.0 - self.scale_start) * t) * (1.0 + self.bulge * np.sin(np.pi * t) ** 2)

    def axis_points(self, t):
        """``(n, 3) float`` points of the (displaced) axis line."""
        t = np.asarray(t, dtype=np.float64)
        return np.asarray(self.center) + np.outer(1.0 - t, self.offset_start)

    def map(self, unit):
        """Map unit-cube points ``(n, 3)`` onto the bar, ``(n, 3) float``."""
        size = np.asarray(self.size, dtype=np.float64)
        u, v = self.section_axes
        local = round_section(unit * size, self.radius, self.axis, (size[u] / 2.0, size[v] / 2.0))
        t = unit[:, self.axis] + 0.5
        scale = self.section_scale(t)
        local[:, u] *= scale
        local[:, v] *= scale
        return local + self.axis_points(t)

    def surface_coordinate(self, axis, side, points):
        """Where the bar's surface lies along world ``axis`` (a section axis), on its
        ``side`` (+1 or -1), level with each of ``points`` (their own ``axis`` coordinate
        is ignored), ``(m,) float``."""
        size = np.asarray(self.size, dtype=np.float64)
        p = np.asarray(points, dtype=np.float64)
        t = np.clip((p[:, self.axis] - self.center[self.axis]) / size[self.axis] + 0.5, 0.0, 1.0)
        scale = self.section_scale(t)
        line = self.axis_points(t)
        other = next(k for k in self.section_axes if k != axis)
        lateral = (p[:, other] - line[:, other]) / scale
        reach = rounded_reach(size[axis] / 2.0, size[other] / 2.0, self.radius, lateral)
        return line[:, axis] + side * scale * reach


def section_points(center, size, axis, radius, n=9):
    """``(n*n, 3)`` points covering a rounded section (a flat end of a bar along ``axis``)
    at ``center``; the ``axis`` coordinate is ``center[axis]``."""
    grid = np.linspace(-0.5, 0.5, n)
    a, b = np.meshgrid(grid, grid, indexing="ij")
    unit = np.zeros((n * n, 3))
    u, v = [k for k in range(3) if k != axis]
    unit[:, u], unit[:, v] = a.ravel(), b.ravel()
    size = np.asarray(size, dtype=np.float64)
    local = round_section(unit * size, radius, axis, (size[u] / 2.0, size[v] / 2.0))
    return local + np.asarray(center, dtype=np.float64)


def end_on(host, axis, side, points):
    """Coordinate along ``axis`` for a flat end that comes to ``host`` from its ``side``:
    every point of the end (``points``, as :func:`section_points`) is on or inside the
    host's surface, and at least one is on it (the parts touch)."""
    surface = host.surface_coordinate(axis, side, points)
    return float(surface.min() if side > 0 else surface.max())


@dataclass(frozen=True)
class Slab:
    """The seat: a box with its edges rounded (``edge_radius``) and its plan-view corners
    rounded (``corner_radius``)."""

    center: tuple
    size: tuple
    edge_radius: float
    corner_radius: float

    def map(self, unit):
        w, t, d = self.size
        local = unit * np.asarray(self.size, dtype=np.float64)
        local = round_section(local, self.edge_radius, 0, (t / 2.0, d / 2.0))  # front and rear edges
        local = round_section(local, self.edge_radius, 2, (w / 2.0, t / 2.0))  # side edges
        local = round_section(local, self.corner_radius, 1, (w / 2.0, d / 2.0))  # plan corners
        return local + np.asarray(self.center, dtype=np.float64)


class ChairGeometry:
    """Every part of one geometry variation, as maps of the unit cube.

    Parameters
    ----------
    params : dict   a :func:`geometry_parameters` vector

    Attributes
    ----------
    shapes : dict   role key -> :class:`Bar` or :class:`Slab` of the parts built directly
    mirrors : dict  role key -> (source role, mirrored axes) of the exact mirror copies
    warped : set    role keys the back's tilt and bow apply to
    """

    def __init__(self, params):
        self.params = dict(params)
        self.shapes, self.mirrors, self.warped = {}, {}, set()
        p = self.params
        self.y_top = p["seat_height"]
        self.half_width = p["seat_width"] / 2.0 - p["leg_inset"]  # back and arms reach out to here
        self.tilt = math.radians(p["back_tilt"])
        self._seat()
        self._legs()
        self._stretchers()
        self._back_frame()
        for back in BACK_TYPES:
            self._back_surface(back)
        self._arms()

    @property
    def roles(self):
        return sorted(set(self.shapes) | set(self.mirrors))

    def vertices(self, role, tessellation):
        """``(n, 3) float``: the part ``role`` built on ``tessellation``."""
        if role in self.mirrors:
            source, axes = self.mirrors[role]
            return tessellation.mirror(self.vertices(source, tessellation), axes)
        v = self.shapes[role].map(tessellation.unit)
        return self._warp(v) if role in self.warped else v

    def _warp(self, v):
        """The back's lean (a shear of z by the height above the seat) and plan-view bow
        (z grows with (x / half width)^2); both even in x, so mirror copies stay exact."""
        p = self.params
        q = v.copy()
        lean = (v[:, 1] - self.y_top) * math.tan(self.tilt)
        q[:, 2] += p["back_curvature"] * (v[:, 0] / self.half_width) ** 2 - lean
        return q

    def _add(self, role, shape, warped=False):
        self.shapes[role] = shape
        if warped:
            self.warped.add(role)

    def _seat(self):
        p = self.params
        t = p["seat_thickness"]
        center = (0.0, self.y_top - t / 2.0, 0.0)
        size = (p["seat_width"], t, p["seat_depth"])
        self._add("seat", Slab(center, size, p["seat_edge_radius"], p["seat_corner_radius"]))

    def _legs(self):
        p = self.params
        lw, length = p["leg_width"], self.y_top - p["seat_thickness"]
        x = p["seat_width"] / 2.0 - p["leg_inset"] - lw / 2.0
        z = p["seat_depth"] / 2.0 - p["leg_inset"] - lw / 2.0
        splay = p["leg_splay"]
        self.leg = Bar(
            (x, length / 2.0, z), (lw, length, lw), 1, p["leg_rounding"] * lw / 2.0,
            p["leg_taper"], p["leg_turning"], (splay, 0.0, splay),
        )  # fmt: skip
        self._add("leg_fl", self.leg)
        self.mirrors.update({"leg_fr": ("leg_fl", (0,)), "leg_rl": ("leg_fl", (2,)), "leg_rr": ("leg_fl", (0, 2))})

    def _stretchers(self):
        p = self.params
        leg = self.leg
        s = p["stretcher_size"] * p["leg_width"] * p["leg_taper"]  # fits the thinnest leg section
        radius = p["leg_rounding"] * s / 2.0
        low = p["stretcher_height"]
        line = leg.axis_points([low / leg.size[1]])[0]
        # side (left): along z, on the front and rear left legs' facing sides
        pts = section_points((line[0], low, 0.0), (s, s, s), 2, radius)
        z_end = end_on(leg, 2, -1, pts)
        side = Bar((line[0], low, 0.0), (s, s, 2.0 * z_end), 2, radius)
        self._add("stretcher_side_l", side)
        self.mirrors["stretcher_side_r"] = ("stretcher_side_l", (0,))
        # middle of the H: along x, between the side stretchers
        x_end = end_on(side, 0, -1, section_points((0.0, low, 0.0), (s, s, s), 0, radius))
        self._add("stretcher_middle", Bar((0.0, low, 0.0), (2.0 * x_end, s, s), 0, radius))
        # front of the box: along x, higher, on the front legs' inner sides
        high = low + s + p["stretcher_rise"]
        z_front = leg.axis_points([high / leg.size[1]])[0][2]
        x_end = end_on(leg, 0, -1, section_points((0.0, high, z_front), (s, s, s), 0, radius))
        self._add("stretcher_front", Bar((0.0, high, z_front), (2.0 * x_end, s, s), 0, radius))
        self.mirrors["stretcher_back"] = ("stretcher_front", (2,))

    def _back_frame(self):
        p = self.params
        height, pw, pd = p["back_height"], p["post_width"], p["post_depth"]
        rounding = p["back_rounding"]
        self.back_z = -(p["seat_depth"] / 2.0 - p["leg_inset"] - pd / 2.0)
        self.rail_depth = 0.8 * pd
        post = Bar((self.half_width - pw / 2.0, self.y_top + height / 2.0, self.back_z), (pw, height, pd), 1,
                   rounding * min(pw, pd) / 2.0)  # fmt: skip
        self.post = post
        self._add("back_post_l", post, warped=True)
        self.mirrors["back_post_r"] = ("back_post_l", (0,))
        rh, rd = p["rail_height"], self.rail_depth
        radius = rounding * min(rh, rd) / 2.0
        rails = {
            "back_rail_top": self.y_top + height - rh / 2.0,
            "back_rail_bottom": self.y_top + p["rail_gap"] + rh / 2.0,
        }
        self.rails = {}
        for role, y in rails.items():
            x_end = end_on(post, 0, -1, section_points((0.0, y, self.back_z), (rh, rh, rd), 0, radius))
            self.rails[role] = Bar((0.0, y, self.back_z), (2.0 * x_end, rh, rd), 0, radius)
            self._add(role, self.rails[role], warped=True)

    def _back_surface(self, back):
        """The surface parts of one back type (their extents depend on its frame)."""
        p = self.params
        bw, depth = p["bar_width"], p["surface_depth"] * self.rail_depth
        rounding = p["back_rounding"]
        roles = back_surface_parts(back)
        top_rail, bottom_rail = self.rails["back_rail_top"], self.rails["back_rail_bottom"]

        def span(points):
            """Bottom and top of a vertical part whose ends have these section points."""
            low = end_on(bottom_rail, 1, 1, points) if back.frame == "full" else self.y_top
            high = self.y_top + p["back_height"] if back.frame == "posts" else end_on(top_rail, 1, -1, points)
            return low, high

        if back.surface == "vbars":
            n, inner = back.count, self.half_width - p["post_width"]
            gap = (2.0 * inner - n * bw) / (n + 1)
            radius = rounding * min(bw, depth) / 2.0
            for k, role in enumerate(roles):  # k = 0 on the left (+x)
                x = inner - gap * (k + 1) - bw * (k + 0.5)
                if x < -1e-9:
                    self.mirrors[role] = (roles[n - 1 - k], (0,))
                    continue
                low, high = span(section_points((x, 0.0, self.back_z), (bw, bw, depth), 1, radius))
                self._add(role, Bar((x, (low + high) / 2.0, self.back_z), (bw, high - low, depth), 1, radius), True)
        elif back.surface == "hbars":
            radius = rounding * min(bw, depth) / 2.0
            x_end = end_on(self.post, 0, -1, section_points((0.0, self.y_top, self.back_z), (bw, bw, depth), 0, radius))
            low = bottom_rail.center[1] + bottom_rail.size[1] / 2.0 if back.frame == "full" else self.y_top
            high = self.y_top + p["back_height"]
            if back.frame != "posts":
                high = top_rail.center[1] - top_rail.size[1] / 2.0
            if back.frame != "full":
                low = high - p["slat_span"] * (high - low)
            n = back.count
            gap = (high - low - n * bw) / (n + 1)
            for k, role in enumerate(roles):  # k = 0 at the top
                y = high - gap * (k + 1) - bw * (k + 0.5)
                self._add(role, Bar((0.0, y, self.back_z), (2.0 * x_end, bw, depth), 0, radius), True)
        else:
            radius = rounding * depth / 2.0
            height = p["back_height"]
            x_end = end_on(self.post, 0, -1, section_points((0.0, self.y_top + height / 2.0, self.back_z),
                                                           (height, height, depth), 0, radius))  # fmt: skip
            low, high = span(section_points((0.0, 0.0, self.back_z), (2.0 * x_end, 1.0, depth), 1, radius))
            shape = Bar((0.0, (low + high) / 2.0, self.back_z), (2.0 * x_end, high - low, depth), 1, radius)
            self._add(roles[0], shape, True)

    def _arms(self):
        p = self.params
        aw, at = p["armrest_width"], p["armrest_thickness"]
        sw = p["armsupport_size"] * aw
        x = self.half_width - sw / 2.0
        z_support = p["seat_depth"] / 2.0 - p["leg_inset"] - sw / 2.0
        z_front = z_support + sw / 2.0 + p["armrest_overhang"]
        # the back posts' front face, at its most forward next to the armrest
        z_back = self.back_z + p["post_depth"] / 2.0 + p["back_curvature"]
        z_back -= (p["arm_height"] - at) * math.tan(self.tilt)
        length = p["armrest_length"] * (z_front - z_back)
        rounding = p["arm_rounding"]
        armrest = Bar((x, self.y_top + p["arm_height"] - at / 2.0, z_front - length / 2.0), (aw, at, length), 2,
                      rounding * min(aw, at) / 2.0, p["armrest_taper"])  # fmt: skip
        self._add("armrest_l", armrest)
        radius = rounding * sw / 2.0
        top = end_on(armrest, 1, -1, section_points((x, 0.0, z_support), (sw, sw, sw), 1, radius))
        support = Bar((x, (self.y_top + top) / 2.0, z_support), (sw, top - self.y_top, sw), 1, radius)
        self._add("armsupport_l", support)
        self.mirrors.update({"armrest_r": ("armrest_l", (0,)), "armsupport_r": ("armsupport_l", (0,))})


def shape_meshes(structure_id, geometry_id, seed=0, tessellation=None):
    """The leaves of shape ``(s, g)`` as meshes, without writing anything.

    Returns
    -------
    list of (full label, role key, vertices (n, 3) float, faces (m, 3) int)
      In the tree's pre-order; on the template unless ``tessellation`` is given.
    """
    tessellation = tessellation or template_tessellation()
    geometry = ChairGeometry(geometry_parameters(geometry_id, seed))
    leaves = structure_leaves(structure_id)
    return [(full, role, geometry.vertices(role, tessellation), tessellation.faces) for full, role in leaves]
