"""Reading and writing triangle meshes as plain arrays.

Reading goes through trimesh (OBJ, PLY, STL, OFF, GLB, ...) without any processing, so
the vertex order of a file is kept; writing OBJ is our own (exact, fast, with optional
per-vertex colours). Every failure is a :class:`~acapkit.errors.MeshReadError` naming
the file and the reason.
"""

import io
import os

import numpy as np

from acapkit.errors import InputError, MeshReadError
from acapkit.fileio import write_atomic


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
      Missing or unreadable file, no triangles, or non-finite coordinates.
    """
    import trimesh

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshReadError(path, "no such file")
    try:
        loaded = trimesh.load(path, process=False, maintain_order=True, force="mesh")
    except Exception as exc:  # trimesh raises many types; the reason is what matters
        raise MeshReadError(path, f"cannot read mesh ({type(exc).__name__}: {exc})") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64)
    if len(faces) == 0 or faces.ndim != 2:
        raise MeshReadError(path, "no triangles in file")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise MeshReadError(path, f"{bad} vertices have NaN or infinite coordinates")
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
