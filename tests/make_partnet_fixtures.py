"""Write tests/fixtures/partnet/: small shape folders in PartNet's published layouts.

Modelled on real PartNet files (never copied from them): each part is a box.

- ``v0/1001``: PartNet v0, a chair (seat, two legs) in ``objs/``; every part file carries
  the whole shape's 24 vertices while its faces use its own 8.
- ``mobility/2001``: PartNet-Mobility, a table (top, two legs) in ``textured_objs/`` as CAD
  exporters write it (``mtllib``/``o``/``g``/``s``/``usemtl``, ``vt``/``vn``, ``f v/vt/vn``,
  ``f v//vn``, quads, negative indices), with a convex-hull STL, a URDF and ``meta.json``
  beside it, and both ``result.json`` and ``result_after_merging.json``.
- ``bad/3001``: the v0 chair with one leg file referring to a vertex it does not have.
- ``mixed/``: a chair (4001), a table (4002) and a cabinet (4003), one part each.

Run ``python tests/make_partnet_fixtures.py`` to rewrite them.
"""

import itertools
import json
import os
import shutil

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "fixtures", "partnet")
#: A box's faces as quads over its corners numbered 4 x + 2 y + z (0: low, 1: high), outward.
QUADS = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
NORMALS = [(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)]


def box_corners(center, size):
    """``(8, 3)``: a box's corners, numbered 4 x + 2 y + z."""
    signs = np.array(list(itertools.product((-0.5, 0.5), repeat=3)))
    return np.asarray(center) + signs * np.asarray(size)


def node(node_id, name, children=None, objs=None):
    data = {"id": node_id, "name": name, "text": name.replace("_", " ")}
    if children is not None:
        data["children"] = children
    if objs is not None:
        data["objs"] = objs
    return data


def write(path, text):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w", newline="\n") as fh:
        fh.write(text)


def v_lines(vertices):
    return "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in vertices)


CHAIR_BOXES = [
    ((0, 0.45, 0), (0.5, 0.05, 0.5)),
    ((0.2, 0.2, 0.2), (0.05, 0.4, 0.05)),
    ((-0.2, 0.2, 0.2), (0.05, 0.4, 0.05)),
]


def chair_hierarchy():
    legs = [node(6, "leg", objs=["new-1"]), node(7, "leg", objs=["new-2"])]
    return node(0, "chair", objs=["new-0", "new-1", "new-2"], children=[
        node(1, "chair_seat", objs=["new-0"], children=[
            node(2, "seat_surface", objs=["new-0"], children=[node(3, "seat_single_surface", objs=["new-0"])])]),
        node(4, "chair_base", objs=["new-1", "new-2"], children=[
            node(5, "regular_leg_base", objs=["new-1", "new-2"], children=legs)]),
    ])  # fmt: skip


def write_v0_chair(folder, bad_part=None):
    """PartNet v0: each ``objs/new-k.obj`` lists all 24 vertices; its faces use box k's."""
    everything = np.concatenate([box_corners(c, s) for c, s in CHAIR_BOXES])
    for k in range(len(CHAIR_BOXES)):
        faces = [[8 * k + i + 1 for i in quad] for quad in QUADS]
        if k == bad_part:
            faces[0][0] = len(everything) + 5  # past the file's vertices
        triangles = [(q[0], q[i], q[i + 1]) for q in faces for i in (1, 2)]
        text = v_lines(everything) + "".join(f"f {a} {b} {c}\n" for a, b, c in triangles)
        write(os.path.join(folder, "objs", f"new-{k}.obj"), text)
    write(os.path.join(folder, "result_after_merging.json"), json.dumps([chair_hierarchy()]))


def mobility_obj(name, corners, style):
    """A box as an exporter writes it, in one of three styles."""
    lines = [f"# exported part {name}", f"mtllib {name}.mtl"]
    if style == "triangles":  # o, usemtl, s, vt/vn and f v/vt/vn, as most Mobility parts
        lines += ["o mesh0", v_lines(corners).rstrip()]
        lines += [f"vn {x} {y} {z}" for x, y, z in NORMALS]
        lines += ["vt 0.0 0.0", "vt 1.0 0.0", "vt 1.0 1.0", "vt 0.0 1.0", "usemtl material_0", "s off"]
        for n, quad in enumerate(QUADS):
            for i in (1, 2):
                corners_uv = [(quad[0], 1), (quad[i], i + 1), (quad[i + 1], i + 2)]
                lines.append("f " + " ".join(f"{v + 1}/{t}/{n + 1}" for v, t in corners_uv))
    elif style == "quads":  # f v//vn quads with negative (relative) indices
        lines += ["g leg", v_lines(corners).rstrip(), "vn 0 1 0", "usemtl material_0"]
        lines += ["f " + " ".join(f"{v - 8}//-1" for v in quad) for quad in QUADS]
    else:  # two groups, each a polygon and a quad, with plain indices and a trailing comment
        lines += ["g side_a", v_lines(corners).rstrip(), "usemtl material_0"]
        lines += ["f " + " ".join(str(v + 1) for v in quad) + " # quad" for quad in QUADS[:3]]
        lines += ["g side_b", "usemtl material_1", "s 1"]
        lines += ["f " + " ".join(str(v + 1) for v in quad) for quad in QUADS[3:]]
    return "\n".join(lines) + "\n"


def stl(corners):
    facets = []
    for quad in QUADS:
        for i in (1, 2):
            facets.append("facet normal 0 0 0\n outer loop\n" + "".join(
                f"  vertex {corners[v][0]:.6f} {corners[v][1]:.6f} {corners[v][2]:.6f}\n"
                for v in (quad[0], quad[i], quad[i + 1])) + " endloop\nendfacet\n")  # fmt: skip
    return "solid hull\n" + "".join(facets) + "endsolid hull\n"


def write_mobility_table(folder):
    boxes = [((0, 0.75, 0), (1.0, 0.05, 0.6)), ((0.4, 0.36, 0.2), (0.05, 0.72, 0.05)),
             ((-0.4, 0.36, 0.2), (0.05, 0.72, 0.05))]  # fmt: skip
    styles = ["triangles", "quads", "groups"]
    meshes = os.path.join(folder, "textured_objs")
    for k, ((center, size), style) in enumerate(zip(boxes, styles)):
        corners = box_corners(center, size)
        write(os.path.join(meshes, f"original-{k + 1}.obj"), mobility_obj(f"original-{k + 1}", corners, style))
        write(os.path.join(meshes, f"original-{k + 1}.mtl"), "newmtl material_0\nKd 0.8 0.8 0.8\nmap_Kd t.png\n")
        write(os.path.join(meshes, f"original-{k + 1}.obj.convex.stl"), stl(corners))
    legs = [node(5, "leg", objs=["original-2"]), node(6, "leg", objs=["original-3"])]
    tree = node(0, "table", children=[node(1, "regular_table", children=[
        node(2, "tabletop", children=[node(3, "tabletop_surface", children=[node(7, "board", objs=["original-1"])])]),
        node(8, "table_base", children=[node(4, "regular_leg_base", children=legs)])])])  # fmt: skip
    write(os.path.join(folder, "result_after_merging.json"), json.dumps([tree]))
    write(os.path.join(folder, "result.json"), json.dumps([tree]))
    write(os.path.join(folder, "meta.json"), json.dumps({"anno_id": "2001", "model_cat": "Table", "version": "2"}))
    write(os.path.join(folder, "mobility.urdf"),
          '<?xml version="1.0"?>\n<robot name="2001">\n <link name="base"/>\n <link name="link_0">\n'
          '  <visual><geometry><mesh filename="textured_objs/original-1.obj"/></geometry></visual>\n'
          '  <collision><geometry><mesh filename="textured_objs/original-1.obj.convex.stl"/></geometry>'
          "</collision>\n </link>\n</robot>\n")  # fmt: skip


def write_one_part(folder, root, path, center, size):
    """A shape with one leaf: the nodes of ``path`` (labels below ``root``) down to it."""
    corners = box_corners(center, size)
    write(os.path.join(folder, "objs", "new-0.obj"),
          v_lines(corners) + "".join(f"f {' '.join(str(v + 1) for v in q)}\n" for q in QUADS))  # fmt: skip
    tree = node(len(path), path[-1], objs=["new-0"])
    for depth in range(len(path) - 2, -1, -1):
        tree = node(depth + 1, path[depth], children=[tree])
    write(os.path.join(folder, "result_after_merging.json"), json.dumps([node(0, root, children=[tree])]))


def main():
    shutil.rmtree(ROOT, ignore_errors=True)
    write_v0_chair(os.path.join(ROOT, "v0", "1001"))
    write_mobility_table(os.path.join(ROOT, "mobility", "2001"))
    write_v0_chair(os.path.join(ROOT, "bad", "3001"), bad_part=2)
    mixed = os.path.join(ROOT, "mixed")
    write_one_part(os.path.join(mixed, "4001"), "chair", ["chair_seat", "seat_surface", "seat_single_surface"],
                   (0, 0.45, 0), (0.5, 0.05, 0.5))  # fmt: skip
    write_one_part(os.path.join(mixed, "4002"), "table", ["regular_table", "tabletop", "tabletop_surface", "board"],
                   (0, 0.75, 0), (1.0, 0.05, 0.6))  # fmt: skip
    write_one_part(
        os.path.join(mixed, "4003"), "storage_furniture", ["cabinet", "shelf"], (0, 0.5, 0), (0.8, 0.02, 0.4)
    )


if __name__ == "__main__":
    main()
