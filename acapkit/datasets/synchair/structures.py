"""SynChair's 54 structures: back types, leg styles, arms, and their symbolic trees.

A structure fixes the parts' labels, counts, hierarchy and the relations among them
(:func:`structure_tree`); a leaf's role key names its mesh in a geometry's pool. The
structure id is ``(back * 3 + legs) * 2 + arms``.
"""

import functools
from dataclasses import dataclass

from acapkit.errors import InputError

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
