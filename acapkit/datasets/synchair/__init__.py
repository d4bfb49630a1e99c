"""SynChair: the synthetic chair benchmark with ground truth for disentanglement.

54 structures (9 back types x 3 leg styles x arms or not) times any number of geometric
variations (200 in the paper): shape ``(s, g)`` is a deterministic function of the
structure id ``s`` and the geometry id ``g`` (and the seed), so "the structure of A with
the geometry of B" has a ground truth. Counts of parts belong to the structure, sizes
to the geometry: every part that two structures share (the seat, the legs, the back
posts, the arms, ...) is the same mesh in both.

Frame and units (PartNet's): metres, y up, the floor at ``y = 0``, the chair's front
towards ``+z``, the seat centred on ``x = z = 0``. "Left" is ``+x`` (the left hand of a
person sitting on the chair).

Every part is the template box (:func:`acapkit.geometry.template.get_template`) deformed: scaled
into the part's extent, its long edges rounded (:func:`acapkit.geometry.deformations.round_section`),
its sections tapered or turned, sheared (splayed legs), and for the back a tilt and a
plan-view bow. A part is therefore a map of the unit cube; evaluated on the template's
vertices it keeps the template's vertex order and faces (an exact ground-truth
registration), evaluated on another tessellation of the cube it gives the same surface
with other triangles (``remesh``). Mirrored parts are exact mirror copies: vertex ``i``
of the copy is the mirror image of the vertex of the original at the mirrored template
position, so the template's faces stay outward.

Output (:func:`generate`): PartNet shape folders ``s{sid:02d}_g{gid:04d}/`` with
``result_after_merging.json`` and ``objs/``, a mesh pool ``.meshes/g{gid:04d}/`` that the
shapes' OBJ files are hard links to (every unique part mesh is written once), and
``synchair.json``. See ``docs/synchair.md``.
"""

import errno
import functools
import json
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry.deformations import round_section, rounded_reach
from acapkit.geometry.template import box_mesh, get_template
from acapkit.io.atomic import write_atomic
from acapkit.version import __version__

FORMAT_VERSION = 1

#: Variations in the paper's set; shapes = 54 x 200 = 10,800, split 8100 / 2700.
N_VARIATIONS = 200

#: One shape in this many is in the test split (3:1).
TEST_EVERY = 4

INDEX_FILE = "synchair.json"
POOL_DIR = ".meshes"
RESULT_FILE = "result_after_merging.json"

# -- structures ---------------------------------------------------------------------------

#: Back frames: which back_frame bars there are.
FRAMES = ("posts", "top", "full")  # 2 posts; + a top rail; + a top and a bottom rail

#: Back surfaces and their leaf labels.
SURFACES = {
    "vbars": "back_surface_vertical_bar",
    "hbars": "back_surface_horizontal_bar",
    "panel": "back_single_surface",
}

#: Back-surface part counts per surface and frame.
SURFACE_COUNTS = {
    "vbars": {"posts": 3, "top": 4, "full": 5},
    "hbars": {"posts": 2, "top": 3, "full": 3},
    "panel": {"posts": 1, "top": 1, "full": 1},
}

#: Leg styles: four legs with no stretchers, an H of three, or a box of four.
LEG_STYLES = ("plain", "h_stretcher", "box_stretcher")

_STRETCHERS = {
    "plain": (),
    "h_stretcher": ("stretcher_side_l", "stretcher_side_r", "stretcher_middle"),
    "box_stretcher": ("stretcher_side_l", "stretcher_side_r", "stretcher_front", "stretcher_back"),
}

_LEGS = ("leg_fl", "leg_fr", "leg_rl", "leg_rr")  # front/rear, left (+x) / right (-x)


@dataclass(frozen=True)
class BackType:
    """A back: its surface kind, its frame and how many surface parts it has."""

    surface: str
    frame: str

    @property
    def count(self):
        return SURFACE_COUNTS[self.surface][self.frame]

    @property
    def name(self):
        count = "" if self.surface == "panel" else str(self.count)
        return f"{self.surface}{count}_{self.frame}"


BACK_TYPES = tuple(BackType(surface, frame) for surface in SURFACES for frame in FRAMES)


@dataclass(frozen=True)
class Structure:
    """One of the 54 structures: ``id = (back * 3 + legs) * 2 + arms``."""

    id: int
    back: BackType
    legs: str
    arms: bool

    @property
    def name(self):
        return f"{self.back.name}-{self.legs}-{'arms' if self.arms else 'noarms'}"


STRUCTURES = tuple(
    Structure((b * len(LEG_STYLES) + k) * 2 + a, back, legs, bool(a))
    for b, back in enumerate(BACK_TYPES)
    for k, legs in enumerate(LEG_STYLES)
    for a in (0, 1)
)

_BY_NAME = {s.name: s for s in STRUCTURES}


def parse_structures(text):
    """Structure ids from a list like ``"0,3,10-12"`` or structure names.

    Returns
    -------
    list of int   sorted, without repeats

    Raises
    ------
    InputError    an unknown id or name, or an empty list
    """
    ids = set()
    for item in (t.strip() for t in str(text).split(",")):
        if not item:
            continue
        if item in _BY_NAME:
            ids.add(_BY_NAME[item].id)
            continue
        lo, _, hi = item.partition("-")
        if lo.isdigit() and (hi.isdigit() or not hi):
            lo_id, hi_id = int(lo), int(hi or lo)
            if lo_id <= hi_id < len(STRUCTURES):
                ids.update(range(lo_id, hi_id + 1))
                continue
        raise InputError(
            "--structures", f"unknown structure {item!r} (ids 0-{len(STRUCTURES) - 1}, ranges like 3-8, or names)"
        )
    if not ids:
        raise InputError("--structures", "no structure given")
    return sorted(ids)


# -- symbolic trees -----------------------------------------------------------------------


def _leaf(label, part):
    return {"label": label, "part": part}


def _node(label, children, edges=()):
    edges = sorted(edges)
    return {
        "label": label,
        "children": children,
        "edges": [{"part_a": a, "part_b": b, "type": t} for a, b, t in edges],
    }


def back_surface_parts(back):
    """Role keys of a back type's surface parts, in child order."""
    if back.surface == "panel":
        return [f"back_panel_{back.frame}"]
    return [f"back_{back.surface}_{back.frame}_{k}" for k in range(back.count)]


def back_frame_parts(frame):
    """Role keys of a frame's bars, in child order: posts (left, right), then rails."""
    rails = {"posts": [], "top": ["back_rail_top"], "full": ["back_rail_top", "back_rail_bottom"]}[frame]
    return ["back_post_l", "back_post_r"] + rails


def structure_tree(structure):
    """The symbolic tree of a structure: labels, counts, hierarchy and intended edges.

    Returns
    -------
    dict
      Nodes ``{"label", "children", "edges"}``, leaves ``{"label", "part"}`` where
      ``part`` is the leaf's role key (its mesh in the pool); ``edges`` lists the
      relations the generator builds among a node's children, ``{part_a, part_b, type}``
      with ``part_a < part_b`` (ADJ where parts touch, REF_SYM / ROT_SYM / TRANS_SYM
      where one is an exact copy of the other).
    """
    back = structure.back
    surface = back_surface_parts(back)
    n = len(surface)
    if back.surface == "vbars":
        surface_edges = [(k, n - 1 - k, "REF_SYM") for k in range(n // 2)]
    elif back.surface == "hbars":
        surface_edges = [(a, b, "TRANS_SYM") for a in range(n) for b in range(a + 1, n)]
    else:
        surface_edges = []
    frame = back_frame_parts(back.frame)
    frame_edges = [(0, 1, "REF_SYM")] + [(post, rail, "ADJ") for rail in range(2, len(frame)) for post in (0, 1)]
    if back.frame == "full":
        frame_edges.append((2, 3, "TRANS_SYM"))
    touching = not (back.surface == "vbars" and back.frame == "posts")  # free-standing spindles
    chair_back = _node(
        "chair_back",
        [
            _node("back_surface", [_leaf(SURFACES[back.surface], part) for part in surface], surface_edges),
            _node("back_frame", [_leaf(_frame_label(part), part) for part in frame], frame_edges),
        ],
        [(0, 1, "ADJ")] if touching else [],
    )
    stretchers = _STRETCHERS[structure.legs]
    base_edges = [(0, 1, "REF_SYM"), (2, 3, "REF_SYM"), (0, 2, "REF_SYM"), (1, 3, "REF_SYM")]
    base_edges += [(0, 3, "ROT_SYM"), (1, 2, "ROT_SYM")]
    index = {part: 4 + k for k, part in enumerate(stretchers)}
    for part, legs in _STRETCHER_LEGS.items():
        if part in index:
            base_edges += [(leg, index[part], "ADJ") for leg in legs]
    if "stretcher_middle" in index:
        base_edges += [(index["stretcher_side_l"], index["stretcher_middle"], "ADJ")]
        base_edges += [(index["stretcher_side_r"], index["stretcher_middle"], "ADJ")]
    if stretchers:
        base_edges.append((index["stretcher_side_l"], index["stretcher_side_r"], "REF_SYM"))
    if "stretcher_front" in index:
        base_edges.append((index["stretcher_front"], index["stretcher_back"], "REF_SYM"))
    chair_base = _node(
        "chair_base",
        [_leaf("leg", part) for part in _LEGS] + [_leaf("bar_stretcher", part) for part in stretchers],
        base_edges,
    )
    children = [chair_back, _leaf("chair_seat", "seat"), chair_base]
    root_edges = [(0, 1, "ADJ"), (1, 2, "ADJ")]
    if structure.arms:
        for side in ("l", "r"):
            parts = [_leaf("armrest", f"armrest_{side}"), _leaf("armsupport", f"armsupport_{side}")]
            children.append(_node("chair_arm", parts, [(0, 1, "ADJ")]))
        root_edges += [(1, 3, "ADJ"), (1, 4, "ADJ"), (3, 4, "REF_SYM")]
    return _node("chair", children, root_edges)


# Which legs (child indices) each stretcher ends on.
_STRETCHER_LEGS = {
    "stretcher_side_l": (0, 2),
    "stretcher_side_r": (1, 3),
    "stretcher_front": (0, 1),
    "stretcher_back": (2, 3),
}


def _frame_label(part):
    return "back_frame_vertical_bar" if "post" in part else "back_frame_horizontal_bar"


@functools.cache
def structure_leaves(structure_id):
    """``((full label, role key), ...)`` of a structure's leaves, in pre-order."""
    return tuple(tree_leaves(structure_tree(STRUCTURES[structure_id])))


def tree_leaves(tree):
    """``[(full label, role key)]`` of a symbolic tree's leaves, in pre-order."""
    out = []

    def visit(node, path):
        full = f"{path}/{node['label']}" if path else node["label"]
        if "part" in node:
            out.append((full, node["part"]))
        for child in node.get("children", []):
            visit(child, full)

    visit(tree, "")
    return out


def structure_counts(structure):
    """``{leaf label: count}`` of a structure, labels sorted."""
    counts = {}
    for full, _ in tree_leaves(structure_tree(structure)):
        label = full.rsplit("/", 1)[-1]
        counts[label] = counts.get(label, 0) + 1
    return dict(sorted(counts.items()))


def partnet_hierarchy(structure):
    """The PartNet ``result_after_merging.json`` data of a structure (the same for every
    geometry): a list holding the root; ids in pre-order from 0; each leaf's ``objs``
    names its role key (``objs/<role>.obj``)."""
    counter = iter(range(1 << 30))

    def convert(node):
        out = {"id": next(counter), "name": node["label"], "text": node["label"].replace("_", " ").title()}
        if "part" in node:
            out["objs"] = [node["part"]]
        else:
            out["children"] = [convert(child) for child in node["children"]]
        return out

    return [convert(structure_tree(structure))]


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


# -- split --------------------------------------------------------------------------------


@functools.lru_cache(maxsize=8)
def _structure_keys(seed):
    return np.random.default_rng([int(seed), 1]).permutation(len(STRUCTURES)) % TEST_EVERY


@functools.lru_cache(maxsize=4096)
def _block_keys(seed, block):
    return np.random.default_rng([int(seed), 2, int(block)]).permutation(TEST_EVERY)


def split_of(structure_id, geometry_id, seed=0):
    """``"train"`` or ``"test"`` for shape ``(s, g)``.

    Test iff ``(a_s + b_g) % 4 == 0``, with ``a`` a seeded permutation of the structures
    and ``b`` a seeded permutation of ``0..3`` in every block of four consecutive
    geometry ids. Every structure has exactly one test shape per block (50 of 200), every
    geometry 13 or 14 test structures of 54, and each shape's split does not depend on
    which others are generated.
    """
    g = int(geometry_id)
    key = _structure_keys(seed)[int(structure_id)] + _block_keys(seed, g // TEST_EVERY)[g % TEST_EVERY]
    return "test" if key % TEST_EVERY == 0 else "train"


def shape_id(structure_id, geometry_id):
    """The shape's folder name, ``s03_g0042``."""
    return f"s{int(structure_id):02d}_g{int(geometry_id):04d}"


def plan_shapes(structures=None, variations=N_VARIATIONS, limit=None):
    """The shapes to generate: ``[(s, g)]`` sorted by structure, then geometry.

    Parameters
    ----------
    structures : list of int, optional   default all 54
    variations : int                     geometry ids ``0..variations-1``
    limit : int, optional                keep the first ``limit`` shapes
    """
    if structures is None:
        structures = range(len(STRUCTURES))
    variations = int(variations)
    if variations < 1:
        raise InputError("--variations", f"must be at least 1, got {variations}")
    if variations > 10000:
        raise InputError("--variations", f"at most 10000 (geometry ids have 4 digits), got {variations}")
    if limit is not None and int(limit) < 1:
        raise InputError("--limit", f"must be at least 1, got {limit}")
    shapes = [(int(s), g) for s in sorted(set(structures)) for g in range(variations)]
    return shapes if limit is None else shapes[: int(limit)]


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


# -- writing ------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Job:
    """What a worker needs to write its geometry ids."""

    out: str
    seed: int
    remesh: bool


def _write_geometry(job, geometry_id, structure_ids):
    """Write one geometry's pool meshes and the folders of its shapes.

    Returns
    -------
    (shapes, meshes, objs, bytes, copied) : ints
      ``objs`` OBJ files in shape folders, of which ``copied`` are copies (the file
      system refused hard links); ``bytes`` written in all, copies included
    """
    tessellation = remesh_tessellation() if job.remesh else template_tessellation()
    geometry = ChairGeometry(geometry_parameters(geometry_id, job.seed))
    roles = sorted({role for s in structure_ids for _, role in structure_leaves(s)})
    pool = os.path.join(job.out, POOL_DIR, f"g{geometry_id:04d}")
    os.makedirs(pool, exist_ok=True)
    written = 0
    for role in roles:
        data = tessellation.obj_bytes(geometry.vertices(role, tessellation))
        write_atomic(os.path.join(pool, f"{role}.obj"), lambda fh, data=data: fh.write(data), mode="wb")
        written += len(data)
    objs = copied = 0
    for s in structure_ids:
        folder = os.path.join(job.out, shape_id(s, geometry_id))
        os.makedirs(os.path.join(folder, "objs"), exist_ok=True)
        for _, role in structure_leaves(s):
            size = _link(os.path.join(pool, f"{role}.obj"), os.path.join(folder, "objs", f"{role}.obj"))
            objs, copied, written = objs + 1, copied + bool(size), written + size
        data = _hierarchy_bytes(s)
        write_atomic(os.path.join(folder, RESULT_FILE), lambda fh, data=data: fh.write(data), mode="wb")
        written += len(data)
    return len(structure_ids), len(roles), objs, written, copied


@functools.cache
def _hierarchy_bytes(structure_id):
    return json.dumps(partnet_hierarchy(STRUCTURES[structure_id])).encode()


_LINK_FAILURES = (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.EACCES)


def _link(source, target):
    """Hard-link ``target`` to ``source`` (replacing what is there); copy where the file
    system refuses links. Returns the bytes copied (0 for a link)."""
    try:
        os.link(source, target)
        return 0
    except FileExistsError:
        tmp = f"{target}.tmp.{os.getpid()}"
        try:
            os.link(source, tmp)
            os.replace(tmp, target)
            return 0
        except OSError as exc:
            if os.path.exists(tmp):
                os.remove(tmp)
            if exc.errno not in _LINK_FAILURES:
                raise
    except OSError as exc:
        if exc.errno not in _LINK_FAILURES:
            raise
    with open(source, "rb") as fh:
        data = fh.read()
    write_atomic(target, lambda fh: fh.write(data), mode="wb")
    return len(data)


_WORKER_JOB = None


def _init_worker(job):
    global _WORKER_JOB
    _WORKER_JOB = job


def _run_task(task):
    return _write_geometry(_WORKER_JOB, *task)


def check_writable(out):
    """Create ``out`` if needed and check a file can be written in it.

    Raises
    ------
    InputError   named ``out``, with the system's reason
    """
    try:
        os.makedirs(out, exist_ok=True)
        probe = os.path.join(out, f".synchair-probe.{os.getpid()}")
        with open(probe, "wb"):
            pass
        os.remove(probe)
    except OSError as exc:
        raise InputError(out, f"cannot write ({exc.strerror or exc})") from None


def generate(out, structures=None, variations=N_VARIATIONS, limit=None, seed=0, remesh=False, workers=1,
             progress=None):  # fmt: skip
    """Write SynChair shapes into ``out``.

    Parameters
    ----------
    out : str                      the output folder (created)
    structures : list of int, optional   default all 54
    variations : int               geometry ids ``0..variations-1``
    limit : int, optional          write only the first ``limit`` shapes (by structure, then geometry)
    seed : int                     seeds the geometry parameters and the split
    remesh : bool                  build parts on :func:`remesh_tessellation` instead of the template
    workers : int                  processes; the output does not depend on it
    progress : callable, optional  ``progress(shapes_done, shapes_total)`` after each geometry

    Returns
    -------
    dict   counts (shapes, structures, geometries, meshes: unique part meshes, objs: OBJ
           files in shape folders, train, test), bytes written, copied (OBJ files copied
           because hard links failed), seconds
    """
    start = time.perf_counter()
    seed = int(seed)
    if seed < 0:
        raise InputError("--seed", f"must be >= 0, got {seed}")
    shapes = plan_shapes(structures, variations, limit)
    out = os.fspath(out)
    check_writable(out)
    by_geometry = {}
    for s, g in shapes:
        by_geometry.setdefault(g, []).append(s)
    tasks = sorted(by_geometry.items())
    job = _Job(out, seed, bool(remesh))
    totals = np.zeros(5, dtype=np.int64)
    done = 0
    for result in _map_tasks(job, tasks, workers):
        totals += result
        done += int(result[0])
        if progress is not None:
            progress(done, len(shapes))
    index = index_data(shapes, seed, variations, limit, remesh, structures)
    data = (json.dumps(index, indent=1) + "\n").encode()
    write_atomic(os.path.join(out, INDEX_FILE), lambda fh: fh.write(data), mode="wb")
    splits = [entry["split"] for entry in index["shapes"]]
    return {
        "shapes": len(shapes),
        "structures": len({s for s, _ in shapes}),
        "geometries": len(tasks),
        "meshes": int(totals[1]),
        "objs": int(totals[2]),
        "train": splits.count("train"),
        "test": splits.count("test"),
        "bytes": int(totals[3]) + len(data),
        "copied": int(totals[4]),
        "seconds": time.perf_counter() - start,
    }


def _map_tasks(job, tasks, workers):
    workers = max(1, min(int(workers), len(tasks)))
    if workers == 1:
        for task in tasks:
            yield _write_geometry(job, *task)
        return
    import multiprocessing

    template_tessellation()  # built once, inherited by forked workers
    context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else None)
    with context.Pool(workers, initializer=_init_worker, initargs=(job,)) as pool:
        # each file is written by exactly one task, so the order tasks finish in is irrelevant
        yield from pool.imap_unordered(_run_task, tasks)


def index_data(shapes, seed=0, variations=N_VARIATIONS, limit=None, remesh=False, structures=None):
    """The contents of ``synchair.json`` for a list of shapes ``[(s, g)]``.

    Returns
    -------
    dict   format version, seed, frame, selection, tessellation, parameter ranges,
           the 54 structure definitions (with their symbolic trees), and per shape its id,
           structure, geometry, split and parameters
    """
    tessellation = remesh_tessellation() if remesh else template_tessellation()
    parameters = {}
    entries = []
    for s, g in shapes:
        if g not in parameters:
            parameters[g] = geometry_parameters(g, seed)
        entries.append({"id": shape_id(s, g), "structure": s, "geometry": g, "split": split_of(s, g, seed),
                        "parameters": parameters[g]})  # fmt: skip
    return {
        "format": "synchair",
        "format_version": FORMAT_VERSION,
        "generator": f"acapkit {__version__}",
        "seed": int(seed),
        "frame": {"units": "m", "up": "+y", "front": "+z", "left": "+x", "floor": "y = 0"},
        "selection": {
            "structures": sorted({s for s, _ in shapes}) if structures is not None else "all",
            "variations": int(variations),
            "limit": None if limit is None else int(limit),
            "remesh": bool(remesh),
        },
        "tessellation": {
            "name": tessellation.name,
            "vertices": len(tessellation.unit),
            "faces": len(tessellation.faces),
        },  # fmt: skip
        "split_rule": f"test iff (a[structure] + b[geometry]) % {TEST_EVERY} == 0 (seeded; see docs/synchair.md)",
        "parameters": [
            {"name": p.name, "low": p.low, "high": p.high, "unit": p.unit, "description": p.description}
            for p in PARAMETERS
        ],
        "structures": [
            {
                "id": s.id,
                "name": s.name,
                "back": s.back.name,
                "back_surface": s.back.surface,
                "back_frame": s.back.frame,
                "legs": s.legs,
                "arms": s.arms,
                "counts": structure_counts(s),
                "tree": structure_tree(s),
            }
            for s in STRUCTURES
        ],  # fmt: skip
        "shapes": entries,
    }


# -- preview ------------------------------------------------------------------------------

#: Pixels at the top of each preview cell for its caption.
_CAPTION_BAND = 18


def render_preview(path, shapes, seed=0, max_columns=8, cell_size=200, workers=1):
    """A PNG grid of shapes: one row per structure, one column per geometry (the first
    ``max_columns`` geometry ids among ``shapes``), parts in their label colours, each
    cell captioned ``s{sid} g{gid}``. Parts are built on a coarse cube
    (:func:`preview_tessellation`), the same surfaces at a lower resolution. Rows are
    drawn by ``workers`` processes (headless, matplotlib's Agg) and stacked.

    Returns
    -------
    (rows, columns) : ints
    """
    from PIL import Image

    rows = sorted({s for s, _ in shapes})
    columns = tuple(sorted({g for _, g in shapes})[:max_columns])
    wanted = set(shapes)
    tasks = [(s, tuple(g for g in columns if (s, g) in wanted), columns, int(seed), int(cell_size)) for s in rows]
    workers = max(1, min(int(workers), len(tasks)))
    if workers == 1:
        strips = [_preview_row(task) for task in tasks]
    else:
        import multiprocessing

        context = multiprocessing.get_context("fork" if "fork" in multiprocessing.get_all_start_methods() else None)
        with context.Pool(workers) as pool:
            strips = pool.map(_preview_row, tasks)
    Image.fromarray(np.concatenate(strips, axis=0)).save(os.fspath(path))
    return len(rows), len(columns)


def _preview_row(task):
    """One row of the preview, ``(cell, columns * cell, 3) uint8``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from acapkit import render
    from acapkit.parts.semantics import load_semantics

    structure_id, present, columns, seed, cell = task
    semantics = load_semantics("SynChair")
    tessellation = preview_tessellation()
    leaves = structure_leaves(structure_id)
    colors = [render.label_color(semantics.semantic_id(full)) for full, _ in leaves]
    dpi = 100
    figure = Figure(figsize=(len(columns) * cell / dpi, cell / dpi), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    for k, g in enumerate(columns):
        if g not in present:
            continue
        ax = figure.add_axes([k / len(columns), 0.0, 1.0 / len(columns), 1.0 - _CAPTION_BAND / cell])
        geometry = _preview_geometry(g, seed)
        meshes = [(geometry.vertices(role, tessellation), tessellation.faces) for _, role in leaves]
        render.draw(ax, meshes, colors, title=f"s{structure_id} g{g}")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


@functools.lru_cache(maxsize=64)
def _preview_geometry(geometry_id, seed):
    return ChairGeometry(geometry_parameters(geometry_id, seed))
