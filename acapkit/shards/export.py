"""Meshes back out of shards: decode a shape's ACAP features into coloured part meshes.

:func:`decode_shape` gives the part vertices (one batched decode on the template);
:func:`export_shape` writes one mesh per part coloured by its label, the merged shape,
a PNG render and a small JSON index (``acapkit export``); :func:`scene` gathers the
meshes and colours ``acapkit view`` shows.
"""

import json
import os
import re

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry import acap
from acapkit.geometry.template import get_template
from acapkit.io import meshes as meshio
from acapkit.io.atomic import write_atomic
from acapkit.render import label_color, render
from acapkit.shards.reader import open_shards

FORMATS = ("obj", "ply", "glb")


def check_template(ds):
    """Raise :class:`InputError` unless the set's features are relative to our template."""
    ours = get_template().sha256
    if ds.template_sha256 != ours:
        raise InputError(ds.folder, f"features are relative to template {ds.template_sha256[:12]}..., not this "
                                    f"acapkit's {ours[:12]}...: they cannot be decoded here")  # fmt: skip


def decode_shape(rec):
    """Part vertices from a record's features and centres.

    Parameters
    ----------
    rec : ShapeRecord   with ``features (P, 5402, 9)`` and ``centers (P, 3)``

    Returns
    -------
    vertices : (P, 5402, 3) float
    """
    return acap.decode(rec.features, center=rec.centers)


def decode_errors(decoded, registered):
    """Per part, the largest vertex distance between two vertex sets over the registered
    part's bounding-box diagonal.

    Parameters
    ----------
    decoded, registered : (P, V, 3) float

    Returns
    -------
    errors : (P,) float
    """
    registered = np.asarray(registered, dtype=np.float64)
    diagonal = np.linalg.norm(np.ptp(registered, axis=1), axis=1)
    distance = np.linalg.norm(np.asarray(decoded) - registered, axis=2).max(axis=1)
    return distance / np.maximum(diagonal, 1e-12)


def safe_name(text):
    """``text`` with every character outside ``[A-Za-z0-9._-]`` replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9._-]", "_", text) or "_"


def export_shape(ds, shape_id, out_dir, fmt="obj", source="decoded", image=True, size=512):
    """Write a shape's parts, the merged shape and a render.

    Files, with ``<id>`` the shape id made file-safe and ``<k>`` the part index:
    ``<id>_part<k>_<label>.<fmt>`` per part (the last level of its label), ``<id>.<fmt>``
    (all parts in one mesh), ``<id>.png`` and ``<id>.json`` (per part: file, full label,
    semantic id, colour, decode error).

    Parameters
    ----------
    ds : ShardSet
    shape_id : str
    out_dir : str
    fmt : "obj", "ply" or "glb"       OBJ is written with ``v x y z r g b`` colours, PLY
                                      and GLB with per-vertex colours
    source : "decoded" or "registered"
      Decode the stored features (with the stored centres), or write the stored
      registered vertices.
    image : bool                      write the PNG
    size : int                        PNG side in pixels

    Returns
    -------
    dict  ``files`` (paths written), ``parts`` (per-part entries of the JSON index),
    ``decode_error_max`` (over the parts, relative to each part's diagonal)
    """
    if fmt not in FORMATS:
        raise InputError("format", f"must be one of {', '.join(FORMATS)}, got {fmt!r}")
    if source not in ("decoded", "registered"):
        raise InputError("source", f"must be 'decoded' or 'registered', got {source!r}")
    check_template(ds)
    rec = ds.get(shape_id)
    decoded = decode_shape(rec)
    errors = decode_errors(decoded, rec.vertices)
    vertices = decoded if source == "decoded" else rec.vertices.astype(np.float64)
    faces = get_template().faces
    colors = [label_color(s) for s in rec.semantic_ids]
    stem = safe_name(shape_id)
    width = max(2, len(str(rec.n_parts - 1)))
    files, parts = [], []
    for k, (v, label) in enumerate(zip(vertices, rec.labels)):
        path = os.path.join(out_dir, f"{stem}_part{k:0{width}d}_{safe_name(label.split('/')[-1])}.{fmt}")
        write_mesh(path, v, faces, np.broadcast_to(colors[k], v.shape))
        files.append(path)
        parts.append({"file": os.path.basename(path), "label": label, "semantic_id": int(rec.semantic_ids[k]),
                      "color": [round(float(c), 4) for c in colors[k]],
                      "decode_error": float(errors[k])})  # fmt: skip
    merged = os.path.join(out_dir, f"{stem}.{fmt}")
    offsets = np.arange(rec.n_parts)[:, None, None] * len(vertices[0])
    write_mesh(merged, vertices.reshape(-1, 3), (faces[None] + offsets).reshape(-1, 3),
               np.concatenate([np.broadcast_to(c, v.shape) for c, v in zip(colors, vertices)]))  # fmt: skip
    files.append(merged)
    if image:
        png = os.path.join(out_dir, f"{stem}.png")
        tmp = os.path.join(out_dir, f".{stem}.tmp.{os.getpid()}.png")
        try:
            render(tmp, [(v, faces) for v in vertices], colors, size=size, title=f"{shape_id} ({source})")
            os.replace(tmp, png)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        files.append(png)
    index = os.path.join(out_dir, f"{stem}.json")
    summary = {"shape_id": shape_id, "source": source, "format": fmt, "parts": parts,
               "decode_error_max": float(errors.max())}  # fmt: skip
    text = json.dumps(summary, indent=1) + "\n"
    write_atomic(index, lambda fh: fh.write(text))
    files.append(index)
    return {**summary, "files": files}


def write_mesh(path, vertices, faces, colors):
    """Write a mesh with per-vertex colours (atomically) as OBJ, PLY or GLB, by extension
    (:func:`acapkit.io.meshes.save_mesh`).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    colors : (n, 3) float in [0, 1]
    """
    meshio.save_mesh(path, vertices, faces, colors)


def scene(target, shape_id=None, registered=False):
    """Meshes, colours and a title for ``target``.

    Parameters
    ----------
    target : str
      A mesh file (a part, or a registered part), or a shard folder (with ``shape_id``).
    shape_id : str, optional
      The shape to show from a shard folder.
    registered : bool
      From shards, the stored registered vertices instead of the decoded features.

    Returns
    -------
    meshes : list of (vertices (n, 3) float, faces (m, 3) int)
    colors : list of (3,) float
    title : str
    """
    target = os.fspath(target)
    if os.path.isdir(target):
        if shape_id is None:
            raise InputError(target, "a shard folder needs a SHAPE_ID (acapkit inspect lists them)")
        with open_shards(target) as ds:
            check_template(ds)
            rec = ds.get(shape_id)
            vertices = rec.vertices.astype(np.float64) if registered else decode_shape(rec)
            faces = get_template().faces
            return ([(v, faces) for v in vertices], [label_color(s) for s in rec.semantic_ids],
                    f"{shape_id} ({'registered' if registered else 'decoded'}, {rec.n_parts} parts)")  # fmt: skip
    if shape_id is not None:
        raise InputError(target, "SHAPE_ID is only for a shard folder")
    vertices, faces = meshio.load_mesh(target)
    return [(vertices, faces)], [label_color(1)], f"{os.path.basename(target)} ({len(vertices)} vertices)"
