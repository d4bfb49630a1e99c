"""Small PartNet shape folders for tests: box parts written as OBJ files.

The chair: a back panel standing on the rear of a seat, and four legs under the seat's
corners (a regular leg base). Units are PartNet's (y up, about a metre tall).
"""

import json
import os

import numpy as np
import trimesh

LEG_SIZE = (0.05, 0.4, 0.05)
LEG_X, LEG_Z = 0.2, 0.2
SEAT_CENTER, SEAT_SIZE = (0.0, 0.425, 0.0), (0.5, 0.05, 0.5)
BACK_CENTER, BACK_SIZE = (0.0, 0.75, -0.225), (0.5, 0.6, 0.05)
LEG_CENTERS = [(LEG_X, 0.2, LEG_Z), (-LEG_X, 0.2, LEG_Z), (-LEG_X, 0.2, -LEG_Z), (LEG_X, 0.2, -LEG_Z)]


def box_obj(path, center, size):
    """Write an axis-aligned box (12 triangles) as an OBJ file."""
    mesh = trimesh.creation.box(extents=size)
    mesh.apply_translation(center)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    mesh.export(path)


def leaf(node_id, name, objs):
    return {"id": node_id, "name": name, "text": name.replace("_", " ").title(), "objs": objs}


def node(node_id, name, children):
    return {"id": node_id, "name": name, "text": name.replace("_", " ").title(), "children": children}


def chair_hierarchy():
    """The hierarchy of :func:`write_chair` (a PartNet ``result_after_merging.json`` root)."""
    legs = [leaf(10 + k, "leg", [f"new-{10 + k}"]) for k in range(4)]
    return node(
        0,
        "chair",
        [
            node(1, "chair_back", [node(2, "back_surface", [leaf(3, "back_single_surface", ["new-3"])])]),
            node(4, "chair_seat", [node(5, "seat_surface", [leaf(6, "seat_single_surface", ["new-6", "new-7"])])]),
            node(8, "chair_base", [node(9, "regular_leg_base", legs)]),
        ],
    )


def write_chair(folder, hierarchy=None, result_file="result_after_merging.json"):
    """Write the chair's meshes and a hierarchy file (default: :func:`chair_hierarchy`).

    The seat is split in two OBJ files (front and back halves), as PartNet often splits a
    leaf. Returns the folder.
    """
    objs = os.path.join(folder, "objs")
    box_obj(os.path.join(objs, "new-3.obj"), BACK_CENTER, BACK_SIZE)
    sx, sy, sz = SEAT_SIZE
    cx, cy, cz = SEAT_CENTER
    box_obj(os.path.join(objs, "new-6.obj"), (cx, cy, cz + sz / 4), (sx, sy, sz / 2))
    box_obj(os.path.join(objs, "new-7.obj"), (cx, cy, cz - sz / 4), (sx, sy, sz / 2))
    for k, center in enumerate(LEG_CENTERS):
        box_obj(os.path.join(objs, f"new-{10 + k}.obj"), center, LEG_SIZE)
    with open(os.path.join(folder, result_file), "w") as fh:
        json.dump([chair_hierarchy() if hierarchy is None else hierarchy], fh)
    return folder


def leg_base(tree):
    """The regular_leg_base node of a chair tree."""
    return next(n for n in tree.nodes() if n.label == "regular_leg_base")


def seat_vertices():
    """``(n, 3)``: the corners of the whole seat (both halves)."""
    return trimesh.creation.box(extents=SEAT_SIZE).vertices + np.asarray(SEAT_CENTER)
