"""Reading and writing triangle meshes as plain arrays.

OBJ files, the format of PartNet and SynChair, are read by our own parser (about twice
as fast as trimesh's, which preprocessing feels: a shape is a dozen or more files): every
``v`` line in file order (extra columns such as colours ignored), every ``f`` line with
its ``v/vt/vn`` references reduced to the vertex and negative (relative) indices
resolved, polygons fanned into triangles; objects and groups are merged, everything else
is skipped. Other formats (PLY, STL, OFF, GLB, ...) go through trimesh without any
processing, so their vertex order is kept too. Writing OBJ is our own (exact, fast, with
optional per-vertex colours). Every failure is a :class:`~acapkit.errors.MeshReadError`
naming the file and the reason.
"""

import io
import os
import re

import numpy as np

from acapkit.errors import InputError, MeshReadError
from acapkit.fileio import write_atomic

# OBJ lines read: vertices and faces (a keyword, then a space or a tab)
_V_HEADS = (b"v ", b"v\t")
_F_HEADS = (b"f ", b"f\t")


def load_mesh(path):
    """Load one triangle mesh, keeping its vertex order.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    vertices : (n, 3) float
    faces : (m, 3) int
      Polygons are fanned into triangles; a file holding several objects is merged.

    Raises
    ------
    MeshReadError
      Missing or unreadable file, no triangles, a face index out of range, or non-finite
      coordinates.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshReadError(path, "no such file")
    vertices, faces = read_obj(path) if path.lower().endswith(".obj") else _load_trimesh(path)
    if len(faces) == 0 or faces.ndim != 2:
        raise MeshReadError(path, "no triangles in file")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise MeshReadError(path, f"{bad} vertices have NaN or infinite coordinates")
    return vertices, faces


def read_obj(path):
    """Parse an OBJ file's vertices and faces (see the module docstring for what is read).

    Returns
    -------
    vertices : (n, 3) float
    faces : (m, 3) int    0-based; empty when the file has no faces
    """
    try:
        with open(path, "rb") as fh:
            lines = fh.read().splitlines()
    except OSError as exc:
        raise MeshReadError(path, f"cannot read file ({exc.strerror})") from None
    v_rows = [line[1:] for line in lines if line[:2] in _V_HEADS]
    f_rows = [line[1:] for line in lines if line[:2] in _F_HEADS]
    vertices = _obj_vertices(v_rows, path)
    faces = _obj_faces(f_rows, path)
    if (faces < 0).any():  # relative indices count back from the vertices read so far
        faces = np.where(faces < 0, faces + 1 + _vertices_before(lines)[:, None], faces)
    faces = faces - 1
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise MeshReadError(path, f"a face refers to a vertex out of range (the file has {len(vertices)})")
    return vertices, faces


def _obj_vertices(rows, path):
    """``(n, 3) float`` from the text after ``v`` of each vertex line."""
    if not rows:
        return np.zeros((0, 3))
    try:
        return np.loadtxt(rows, dtype=np.float64, ndmin=2, usecols=(0, 1, 2), comments="#")
    except ValueError as exc:
        raise MeshReadError(path, f"malformed vertex line ({exc})") from None


def _obj_faces(rows, path):
    """``(m, 3) int`` 1-based (or negative) indices from the text after ``f`` of each face line.

    Each row is one polygon ``i j k ...``, entries optionally ``i/t/n``; an n-gon becomes
    the fan ``(i0, i1, i2), (i0, i2, i3), ...``.
    """
    if not rows:
        return np.zeros((0, 3), dtype=np.int64)
    text = b"\n".join(rows)
    if b"/" in text:  # keep the vertex of each v/vt/vn reference
        text = re.sub(rb"/[^\s]*", b"", text)
    if b"#" in text:
        text = re.sub(rb"#[^\n]*", b"", text)
    try:
        faces = np.loadtxt(text.splitlines(), dtype=np.int64, ndmin=2)
        if faces.shape[1] == 3:  # all triangles (the usual case): one call
            return faces
    except ValueError:  # mixed polygons, or a malformed line (reported below)
        pass
    triangles = []
    for row in text.splitlines():
        try:
            polygon = [int(token) for token in row.split()]
        except ValueError:
            raise MeshReadError(path, f"malformed face line (f{row.decode(errors='replace')})") from None
        if len(polygon) < 3:
            raise MeshReadError(path, f"a face with {len(polygon)} vertices (f{row.decode(errors='replace')})")
        triangles += [(polygon[0], polygon[k], polygon[k + 1]) for k in range(1, len(polygon) - 1)]
    return np.asarray(triangles, dtype=np.int64).reshape(-1, 3)


def _vertices_before(lines):
    """``(m,) int``: the number of vertex lines above each face line (per triangle of its fan)."""
    count, before = 0, []
    for line in lines:
        head = line[:2]
        if head in _V_HEADS:
            count += 1
        elif head in _F_HEADS:
            before += [count] * max(1, len(line.split(b"#")[0].split()) - 3)
    return np.asarray(before, dtype=np.int64)


def _load_trimesh(path):
    import trimesh

    try:
        loaded = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:  # trimesh raises many types; the reason is what matters
        raise MeshReadError(path, f"cannot read mesh ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    return vertices, faces


def load_union(paths):
    """Load several mesh files as one mesh (a PartNet leaf is the union of its OBJs).

    Returns
    -------
    vertices : (n, 3) float
    faces : (m, 3) int
    """
    paths = list(paths)
    if not paths:
        raise InputError("meshes", "no mesh files given")
    vs, fs, offset = [], [], 0
    for path in paths:
        v, f = load_mesh(path)
        vs.append(v)
        fs.append(f + offset)
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def save_obj(path, vertices, faces, colors=None):
    """Write an OBJ file (atomically: a temporary name, then rename).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int       0-based
    colors : (n, 3) float in [0, 1], optional
      Written as the ``v x y z r g b`` extension most viewers read.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64) + 1
    rows = v if colors is None else np.hstack([v, np.asarray(colors, dtype=np.float64)])
    buffer = io.StringIO()
    np.savetxt(buffer, rows, fmt="v" + " %.9g" * rows.shape[1])
    np.savetxt(buffer, f, fmt="f %d %d %d")
    write_atomic(path, lambda fh: fh.write(buffer.getvalue()))
