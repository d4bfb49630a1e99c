"""Reading and writing triangle meshes as plain arrays.

OBJ files, the format of PartNet and SynChair, are read by our own parser: every ``v``
line in file order (extra columns such as colours ignored), every ``f`` line with its
``v/vt/vn`` or ``v//vn`` references reduced to the vertex and negative (relative) indices
resolved, polygons fanned into triangles; objects and groups (``o``, ``g``) are merged,
everything else (``mtllib``, ``usemtl``, ``s``, ``vt``, ``vn``, ``l``, comments) is
skipped. It is our own because trimesh's is slower (preprocessing feels it: a PartNet
shape is dozens of files), loads the ``mtllib`` materials (textures need pillow; every
PartNet-Mobility part names one) and splits vertices by texture coordinate or material: a
Mobility part of 8 vertices (45940 ``original-6.obj``) comes back with 16, so the file's
vertex order is lost. :func:`remove_unreferenced` drops the vertices no face uses (a
PartNet v0 part file can carry the whole shape's vertex list). Other formats (PLY, OFF,
GLB, ...) go through trimesh without any processing, so their vertex order is kept too.
STL has no shared vertices (every triangle carries its own three corners: the template is
32,400 vertices there), so an STL is welded on load: bit-identical corners become one
vertex, numbered in order of first use (:func:`weld`); :func:`match_vertex_order` then
puts a welded mesh back in a reference's vertex order when its triangles are the
reference's, in the same order. Writing OBJ is our own (exact, fast, with optional
per-vertex colours); :func:`save_mesh` writes OBJ, PLY, GLB, STL or OFF by extension. Every
failure is a :class:`~acapkit.errors.MeshReadError` naming the file and the reason.
"""

import io
import os
import re

import numpy as np

from acapkit.errors import InputError, MeshReadError
from acapkit.io.atomic import write_atomic

# OBJ lines read: vertices and faces (a keyword, then a space or a tab)
_V_HEADS = (b"v ", b"v\t")
_F_HEADS = (b"f ", b"f\t")


def load_mesh(path, referenced_only=False):
    """Load one triangle mesh, keeping its vertex order.

    Parameters
    ----------
    path : str or os.PathLike
    referenced_only : bool
      Drop the vertices no face uses (:func:`remove_unreferenced`) before anything is
      checked, so NaNs in another part's vertices of a shared vertex list do not matter.

    Returns
    -------
    vertices : (n, 3) float
    faces : (m, 3) int
      Polygons are fanned into triangles; a file holding several objects is merged; an
      STL is welded (:func:`weld`).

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
    if path.lower().endswith(".stl") and len(faces):
        vertices, faces = weld(vertices, faces)
    if len(faces) == 0 or faces.ndim != 2:
        unused = f" (its {len(vertices)} vertices are all unreferenced)" if len(vertices) else ""
        raise MeshReadError(path, f"no triangles in file{unused}")
    if referenced_only:
        vertices, faces = remove_unreferenced(vertices, faces)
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


def remove_unreferenced(vertices, faces):
    """Drop the vertices no face uses, keeping the others in their order.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int      0-based, within range

    Returns
    -------
    vertices : (k, 3) float   k <= n: the used ones, in file order (all used: unchanged)
    faces : (m, 3) int        the same triangles over them
    """
    faces = np.asarray(faces, dtype=np.int64)
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if used.all():
        return vertices, faces
    new_index = np.cumsum(used) - 1
    return vertices[used], new_index[faces]


def load_union(paths, referenced_only=False):
    """Load several mesh files as one mesh (a PartNet leaf is the union of its OBJs).

    Parameters
    ----------
    paths : iterable of str
    referenced_only : bool    see :func:`load_mesh`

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
        v, f = load_mesh(path, referenced_only)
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


def weld(vertices, faces):
    """Merge bit-identical vertices, numbering the kept ones in order of first use.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    vertices : (k, 3) float   k <= n; vertices no face uses are dropped
    faces : (m, 3) int        the same triangles, in the same order
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    corners = v[f.ravel()] + 0.0  # + 0.0 makes -0.0 and 0.0 the same corner
    _, first, inverse = np.unique(corners, axis=0, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # unique rows -> rank of first use
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    return corners[first[order]], rank[inverse.ravel()].reshape(f.shape)


def match_vertex_order(vertices, faces, reference_faces):
    """A mesh's vertices in a reference's order, when its triangles are the reference's.

    A welded STL of a template-topology mesh has the template's triangles in the
    template's order but its vertices numbered by first use; triangle ``t`` corner ``c``
    then says that vertex ``faces[t, c]`` is reference vertex ``reference_faces[t, c]``.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    reference_faces : (m, 3) int   over n vertices

    Returns
    -------
    vertices : (n, 3) float or None
      Reordered so that ``reference_faces`` index them; None when the faces do not
      correspond one to one (another topology, or triangles in another order).
    """
    f = np.asarray(faces, dtype=np.int64)
    ref = np.asarray(reference_faces, dtype=np.int64)
    n = len(vertices)
    if f.shape != ref.shape or len(f) == 0 or ref.max() >= n:
        return None
    to_reference = np.full(n, -1, dtype=np.int64)
    to_reference[f.ravel()] = ref.ravel()
    if (to_reference < 0).any() or not np.array_equal(to_reference[f], ref):
        return None
    if len(np.unique(to_reference)) != n:
        return None
    out = np.empty_like(np.asarray(vertices, dtype=np.float64))
    out[to_reference] = vertices
    return out


#: extensions :func:`save_mesh` writes (OBJ ourselves, the rest through trimesh)
MESH_FORMATS = ("obj", "ply", "glb", "stl", "off")


def save_mesh(path, vertices, faces, colors=None):
    """Write a mesh as OBJ, PLY, GLB, STL or OFF, chosen by the extension (atomically).

    Parameters
    ----------
    path : str
    vertices : (n, 3) float
    faces : (m, 3) int       0-based
    colors : (n, 3) or (3,) float in [0, 1], optional
      Per-vertex colours (STL and OFF drop them).

    Raises
    ------
    InputError
      An extension outside :data:`MESH_FORMATS`.
    """
    fmt = os.path.splitext(os.fspath(path))[1].lstrip(".").lower()
    if fmt not in MESH_FORMATS:
        raise InputError(path, f"unknown mesh format {fmt or '(no extension)'!r}: use one of "
                               f"{', '.join('.' + f for f in MESH_FORMATS)}")  # fmt: skip
    v = np.asarray(vertices, dtype=np.float64)
    if colors is not None:
        colors = np.broadcast_to(np.asarray(colors, dtype=np.float64), v.shape)
    if fmt == "obj":
        save_obj(path, v, faces, colors)
        return
    import trimesh

    rgba = None
    if colors is not None:
        rgba = np.hstack([np.round(colors * 255), np.full((len(v), 1), 255)]).astype(np.uint8)
    mesh = trimesh.Trimesh(vertices=v, faces=np.asarray(faces), vertex_colors=rgba, process=False)
    data = mesh.export(file_type=fmt)
    write_atomic(path, lambda fh: fh.write(data), mode="wb" if isinstance(data, bytes) else "w")
