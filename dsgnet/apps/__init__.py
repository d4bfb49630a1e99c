"""The applications of a trained DSG-Net: reconstruct, generate, interpolate, grid, mix, explore.

Each application is a *plan*: a list of codes to decode (``(z_s, z_g)`` pairs, with a
name and a caption) and of stored shapes to show beside them, laid out as the cells
of one picture. :func:`execute` decodes the codes, optionally post-processes them
(:mod:`dsgnet.apps.postprocess`), and writes for every shape a folder

``<name>/part<k>_<label>.obj|ply``  one mesh per leaf part, coloured by its label
``<name>/shape.glb``                 all parts merged, vertex colours by label
``<name>/tree.json``                 the part tree as StructureNet JSON (decoded shapes)

and, at the top of the output folder, ``<command>.png`` (the captioned picture) and
``summary.json`` (what was decoded, from what, the files, the post-processing gaps).

Codes: a stored shape's are the means of its posteriors; samples are seeded numpy
standard-normal draws mapped through the prior (:mod:`dsgnet.apps.prior`: by default the
Gaussian fitted to the training codes, or ``N(0, I)`` itself); interpolation is linear in
the latent spaces.
"""

import functools
import json
import os
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.spatial import cKDTree

from acapkit.errors import InputError
from acapkit.geometry import acap
from acapkit.geometry.template import box_mesh, get_template
from acapkit.io.atomic import write_atomic
from acapkit.render import label_color, render_grid
from acapkit.shards.export import decode_shape, safe_name, write_mesh
from dsgnet.apps.prior import prior_codes, space_codes
from dsgnet.data import EDGE_TYPES
from dsgnet.runs import seeded_normal

MODES = ("joint", "structure", "geometry")
FORMATS = ("obj", "ply")


@dataclass
class ShapeGeometry:
    """A shape to write or draw.

    Attributes
    ----------
    vertices : (P, V, 3) float   part vertices on the template's faces
    labels : list of str         (P,) full labels
    semantic_ids : (P,) int      what colours are keyed on
    tree : dict or None          StructureNet JSON
    """

    vertices: np.ndarray
    labels: list
    semantic_ids: np.ndarray
    tree: dict = None

    @property
    def n_parts(self):
        return len(self.vertices)


@dataclass
class Item:
    """One cell of a plan: codes to decode, a stored shape, or the SynChair ground truth.

    ``kind`` is ``"decoded"`` (``z_s``, ``z_g`` given), ``"input"`` (``shape_id``) or
    ``"truth"`` (``structure``, ``geometry`` of SynChair's generator).
    """

    name: str
    caption: str
    kind: str = "decoded"
    z_s: torch.Tensor = None
    z_g: torch.Tensor = None
    shape_id: str = None
    truth: tuple = None


@dataclass
class Plan:
    """What an application decodes and how its picture is laid out (cells row-major)."""

    command: str
    items: list
    ncols: int
    meta: dict = field(default_factory=dict)


# -- the applications ---------------------------------------------------------------------


def lerp(a, b, t):
    """``(1 - t) a + t b`` for code rows ``(latent,)``."""
    return (1.0 - t) * a + t * b


def plan_reconstruct(run, shape_ids):
    """Each shape's input beside its reconstruction from the codes' means."""
    z_s, z_g = run.encode(list(shape_ids))
    items = []
    for k, sid in enumerate(shape_ids):
        items.append(Item(f"input_{safe_name(sid)}", f"{sid} (input)", "input", shape_id=sid))
        items.append(Item(f"recon_{safe_name(sid)}", f"{sid} reconstructed", z_s=z_s[k], z_g=z_g[k]))
    return Plan("reconstruct", items, 2 * min(len(shape_ids), 3), {"shape_ids": list(shape_ids)})


def plan_generate(run, n, seed=0, prior="fitted"):
    """``n`` shapes with codes from ``prior`` (:mod:`dsgnet.apps.prior`: ``N(0, I)`` or fitted)."""
    z_s, z_g = prior_codes(run, n, seed, prior)
    items = [Item(f"sample_{k:03d}", f"sample {k}", z_s=z_s[k], z_g=z_g[k]) for k in range(n)]
    return Plan("generate", items, int(np.ceil(np.sqrt(n))), {"n": n, "seed": seed, "prior": prior})


def plan_interpolate(run, a, b, mode="joint", steps=5):
    """``steps`` codes from A to B (both ends included): both codes, or one with the other kept at A's.

    ``joint`` moves ``z_s`` and ``z_g`` together; ``structure`` moves ``z_s`` and keeps
    A's geometry code; ``geometry`` moves ``z_g`` and keeps A's structure code.
    """
    if mode not in MODES:
        raise InputError("--mode", f"must be one of {', '.join(MODES)}, got {mode!r}")
    if steps < 2:
        raise InputError("--steps", f"need at least 2 (the two ends), got {steps}")
    z_s, z_g = run.encode([a, b])
    items = [Item("input_a", f"A: {a}", "input", shape_id=a)]
    for k, t in enumerate(np.linspace(0.0, 1.0, steps)):
        zs = lerp(z_s[0], z_s[1], t) if mode in ("joint", "structure") else z_s[0]
        zg = lerp(z_g[0], z_g[1], t) if mode in ("joint", "geometry") else z_g[0]
        items.append(Item(f"step_{k:02d}", f"{mode} t={t:.2f}", z_s=zs, z_g=zg))
    items.append(Item("input_b", f"B: {b}", "input", shape_id=b))
    return Plan("interpolate", items, steps + 2, {"a": a, "b": b, "mode": mode, "steps": steps})


def plan_grid(run, a, b, size=4):
    """The paper's disentangled grid: row ``i`` has the structure code ``lerp(S_A, S_B, i/(K-1))``,
    column ``j`` the geometry code ``lerp(G_A, G_B, j/(K-1))``; A top left, B bottom right."""
    if size < 2:
        raise InputError("--size", f"need at least 2, got {size}")
    z_s, z_g = run.encode([a, b])
    items = []
    for i, ti in enumerate(np.linspace(0.0, 1.0, size)):
        for j, tj in enumerate(np.linspace(0.0, 1.0, size)):
            caption = f"S {ti:.2f} / G {tj:.2f}"
            if (i, j) == (0, 0):
                caption = f"A {a} (S_A, G_A)"
            elif (i, j) == (size - 1, size - 1):
                caption = f"B {b} (S_B, G_B)"
            items.append(Item(f"r{i}_c{j}", caption, z_s=lerp(z_s[0], z_s[1], ti), z_g=lerp(z_g[0], z_g[1], tj)))
    return Plan("grid", items, size, {"a": a, "b": b, "size": size, "rows": "structure", "columns": "geometry"})


def plan_mix(run, structure, geometry):
    """Disentangled reconstruction: decode ``(S_A, G_B)``; the SynChair ground truth beside it when known."""
    z_s, z_g = run.encode([structure, geometry])
    items = [Item("input_structure", f"structure: {structure}", "input", shape_id=structure),
             Item("input_geometry", f"geometry: {geometry}", "input", shape_id=geometry),
             Item("mix", "mix (S_A, G_B)", z_s=z_s[0], z_g=z_g[1])]  # fmt: skip
    truth = synchair_pair(run, structure, geometry)
    if truth is not None:
        items.append(Item("truth", f"ground truth s{truth[0]:02d} g{truth[1]:04d}", "truth", truth=truth))
    return Plan("mix", items, len(items), {"structure": structure, "geometry": geometry})


def plan_explore(run, a, fix="structure", n=6, seed=0, prior="fitted"):
    """Keep one of A's codes and sample the other ``n`` times from ``prior``."""
    if fix not in ("structure", "geometry"):
        raise InputError("--fix", f"must be 'structure' or 'geometry', got {fix!r}")
    z_s, z_g = run.encode([a])
    other = "geometry" if fix == "structure" else "structure"
    z = space_codes(run, other, seeded_normal(n, run.model.config.latent, seed), prior)
    items = [Item("input", f"{a} (input)", "input", shape_id=a),
             Item("recon", f"{a} reconstructed", z_s=z_s[0], z_g=z_g[0])]  # fmt: skip
    for k in range(n):
        zs, zg = (z_s[0], z[k]) if fix == "structure" else (z[k], z_g[0])
        items.append(Item(f"sample_{k:03d}", f"{fix} of A, {other} {k}", z_s=zs, z_g=zg))
    return Plan("explore", items, min(len(items), 4), {"a": a, "fix": fix, "n": n, "seed": seed, "prior": prior})


# -- geometry of decoded, stored and ground-truth shapes ------------------------------------


def decoded_geometry(run, shape):
    """The :class:`ShapeGeometry` of one decoded shape (a dict of :meth:`DSGNet.decode_trees`)."""
    vertices = acap.decode(shape["features"], center=shape["centers"]) if len(shape["centers"]) else \
        np.zeros((0, get_template().n_vertices, 3))  # fmt: skip
    classes = leaf_classes(shape["root"], len(vertices))
    labels = [run.vocab.labels[c] for c in classes]
    return ShapeGeometry(vertices, labels, np.array([run.semantic_id(c) for c in classes], dtype=np.int64),
                         tree_json(shape["root"], run.vocab))  # fmt: skip


def stored_geometry(run, shape_id):
    """A stored shape as the network sees it: its features decoded with its centres."""
    rec = run.shards.get(shape_id, vertices=False)
    return ShapeGeometry(decode_shape(rec), list(rec.labels), np.asarray(rec.semantic_ids), rec.tree)


def registered_geometry(run, shape_id):
    """A stored shape's registered part meshes (its stored vertices, float64), with its tree."""
    rec = run.shards.get(shape_id, features=False)
    return ShapeGeometry(rec.vertices.astype(np.float64), list(rec.labels), np.asarray(rec.semantic_ids), rec.tree)


def synchair_pair(run, a, b):
    """``(structure of a, geometry of b)`` when both are SynChair shapes, else None."""
    if run.shards.category != "SynChair":
        return None
    ma = run.shards.get(a, features=False, vertices=False).meta
    mb = run.shards.get(b, features=False, vertices=False).meta
    if "structure" not in ma or "geometry" not in mb:
        return None
    return int(ma["structure"]), int(mb["geometry"])


@functools.lru_cache(maxsize=64)
def _synchair_meshes(structure, geometry, seed):
    from acapkit.datasets import synchair

    return synchair.shape_meshes(structure, geometry, seed=seed)


def synchair_truth(run, structure, geometry, seed=0):
    """The generator's shape with a SynChair structure and geometry (the mix benchmark's truth)."""
    meshes = _synchair_meshes(int(structure), int(geometry), int(seed))
    labels = [m[0] for m in meshes]
    ids = np.array([run.semantics.ids[label] for label in labels], dtype=np.int64)
    return ShapeGeometry(np.stack([m[2] for m in meshes]), labels, ids, None)


def leaf_classes(root, n_parts):
    """``(P,)`` class index of each leaf, in part order."""
    out = np.zeros(n_parts, dtype=np.int64)

    def visit(node):
        if node["part"] is not None:
            out[node["part"]] = node["label"]
        for child in node["children"]:
            visit(child)

    visit(root)
    return out


def tree_json(root, vocab):
    """A decoded tree as StructureNet JSON: ids in DFS pre-order, the label at each level.

    Decoded relations carry no parameters (``params: []``, as StructureNet's own files
    store some symmetries).
    """
    counter = [0]

    def node_json(node):
        out = {"id": counter[0], "label": vocab.labels[node["label"]].rsplit("/", 1)[-1],
               "box": [float(x) for x in node["box"]]}  # fmt: skip
        counter[0] += 1
        if node["children"]:
            out["children"] = [node_json(c) for c in node["children"]]
            out["edges"] = [{"part_a": int(a), "part_b": int(b), "type": EDGE_TYPES[t], "params": []}
                            for a, b, t in node["edges"]]  # fmt: skip
        return out

    return node_json(root)


# -- running a plan ---------------------------------------------------------------------------


@dataclass
class Written:
    """One shape of an executed plan."""

    item: Item
    geometry: ShapeGeometry
    files: list
    postprocess: dict = None


def execute(run, plan, out, fmt="ply", postprocess=False, pp_weights=(1.0, 100.0), max_parts=64, max_depth=6,
            synchair_seed=0, cell_size=360, progress=None):  # fmt: skip
    """Decode, (post-process,) write and draw a plan (module docstring for the files).

    Parameters
    ----------
    run : LoadedRun
    plan : Plan
    out : str                 output folder (created)
    fmt : "obj" or "ply"      per-part meshes
    postprocess : bool        move the decoded leaves to close gaps (:func:`dsgnet.apps.postprocess.postprocess`)
    pp_weights : (float, float)   structure and identity weights
    max_parts, max_depth : int    limits of the decoded trees (:meth:`DSGNet.decode_trees`)
    progress : callable or None   called once per shape

    Returns
    -------
    list of Written, in plan order
    """
    if fmt not in FORMATS:
        raise InputError("--format", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")
    os.makedirs(out, exist_ok=True)
    decoded = [it for it in plan.items if it.kind == "decoded"]
    shapes = {}
    if decoded:
        z_s = torch.stack([it.z_s for it in decoded])
        z_g = torch.stack([it.z_g for it in decoded])
        for it, shape in zip(decoded, run.decode(z_s, z_g, max_parts, max_depth)):
            shapes[it.name] = shape
    written = []
    for it in plan.items:
        pp = None
        if it.kind == "decoded":
            shape = shapes[it.name]
            geom = decoded_geometry(run, shape)
            if postprocess and geom.n_parts:
                from dsgnet.apps.postprocess import postprocess as fix_parts

                result = fix_parts(geom.vertices, get_template().faces, shape["root"], weights=pp_weights)
                geom.vertices = result.vertices
                pp = result.summary()
        elif it.kind == "input":
            geom = stored_geometry(run, it.shape_id)
        else:
            geom = synchair_truth(run, *it.truth, seed=synchair_seed)
        files = write_shape(geom, os.path.join(out, it.name), fmt)
        written.append(Written(it, geom, files, pp))
        if progress:
            progress()
    picture = os.path.join(out, f"{plan.command}.png")
    render_plan(picture, written, plan.ncols, cell_size)
    write_summary(os.path.join(out, "summary.json"), run, plan, written, picture, postprocess)
    return written


def write_shape(geom, folder, fmt="obj"):
    """Write one shape's part meshes, merged GLB and tree JSON into ``folder``; the paths written."""
    os.makedirs(folder, exist_ok=True)
    faces = get_template().faces
    colors = [label_color(s) for s in geom.semantic_ids]
    files = []
    for k, (v, label) in enumerate(zip(geom.vertices, geom.labels)):
        path = os.path.join(folder, f"part{k:02d}_{safe_name(label.rsplit('/', 1)[-1])}.{fmt}")
        write_mesh(path, v, faces, np.broadcast_to(colors[k], v.shape))
        files.append(path)
    if geom.n_parts:
        merged = os.path.join(folder, "shape.glb")
        offsets = np.arange(geom.n_parts)[:, None, None] * geom.vertices.shape[1]
        write_mesh(merged, geom.vertices.reshape(-1, 3), (faces[None] + offsets).reshape(-1, 3),
                   np.concatenate([np.broadcast_to(c, v.shape) for c, v in zip(colors, geom.vertices)]))  # fmt: skip
        files.append(merged)
    if geom.tree is not None:
        path = os.path.join(folder, "tree.json")
        text = json.dumps(geom.tree) + "\n"
        write_atomic(path, lambda fh: fh.write(text))
        files.append(path)
    return files


@functools.lru_cache(maxsize=4)
def render_topology(segments=10):
    """A coarse box over a subset of the template's vertices, for fast pictures.

    Returns
    -------
    ids : (6 s^2 + 2,) int    template vertex of each coarse vertex
    faces : (12 s^2, 3) int   faces over the coarse vertices
    """
    fine = get_template().vertices
    coarse, faces = box_mesh(segments)
    d, ids = cKDTree(fine).query(coarse)
    if d.max() > 1e-9:
        raise ValueError(f"{segments} segments do not divide the template's")
    return ids, faces


def render_plan(path, written, ncols, cell_size=256):
    """The captioned picture of a plan: one cell per shape, parts in label colours."""
    ids, faces = render_topology()
    cells = []
    for w in written:
        g = w.geometry
        caption = f"{w.item.caption}, {g.n_parts} part{'s' if g.n_parts != 1 else ''}"
        cells.append({"meshes": [(v[ids], faces) for v in g.vertices],
                      "colors": [label_color(s) for s in g.semantic_ids], "title": caption})  # fmt: skip
    tmp = os.path.join(os.path.dirname(path) or ".", f".{os.path.basename(path)}.tmp.{os.getpid()}.png")
    try:
        render_grid(tmp, cells, max(1, ncols), cell_size)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def write_summary(path, run, plan, written, picture, postprocess):
    """``summary.json``: the run, the plan's parameters, and per shape its files and figures."""
    shapes = []
    for w in written:
        entry = {"name": w.item.name, "caption": w.item.caption, "kind": w.item.kind, "parts": w.geometry.n_parts,
                 "files": [os.path.relpath(f, os.path.dirname(path)) for f in w.files]}  # fmt: skip
        if w.item.shape_id:
            entry["shape_id"] = w.item.shape_id
        if w.item.truth:
            entry["synchair"] = {"structure": w.item.truth[0], "geometry": w.item.truth[1]}
        if w.postprocess:
            entry["postprocess"] = w.postprocess
        shapes.append(entry)
    data = {"command": plan.command, "run": os.path.abspath(run.path), "step": run.step,
            "shards": os.path.abspath(run.shards.folder), **plan.meta, "postprocess": bool(postprocess),
            "picture": os.path.basename(picture), "shapes": shapes}  # fmt: skip
    text = json.dumps(data, indent=1) + "\n"
    write_atomic(path, lambda fh: fh.write(text))
