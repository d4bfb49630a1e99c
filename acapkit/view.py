"""Look at a part, a registered part or a shard shape: an Open3D window, or a PNG.

:func:`scene` gathers what to show (meshes and colours) from a mesh file or a shape in a
shard set; :func:`show` opens an interactive Open3D window on it (the ``[viz]`` extra,
which loads the system library ``libusb-1.0-0``); :func:`acapkit.render.render` draws the
same scene headless into a PNG without Open3D.
"""

import logging
import os
import sys

import numpy as np

from acapkit import meshio
from acapkit.errors import InputError
from acapkit.extras import require
from acapkit.render import label_color

log = logging.getLogger(__name__)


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
        from acapkit import shards
        from acapkit.shard_export import check_template, decode_shape
        from acapkit.template import get_template

        if shape_id is None:
            raise InputError(target, "a shard folder needs a SHAPE_ID (acapkit inspect lists them)")
        with shards.open_shards(target) as ds:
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


def show(meshes, colors=None, title="acapkit"):
    """Open an interactive Open3D window on the meshes (returns when it is closed).

    Parameters
    ----------
    meshes : list of (vertices (n, 3) float, faces (m, 3) int)
    colors : list of (3,) float, optional

    Raises
    ------
    MissingExtra
      Open3D, or its system library libusb-1.0-0, is not installed.
    InputError
      There is no display to open a window on.
    """
    o3d = require("open3d", "viz", "acapkit view")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise InputError("display", "no display to open a window on ($DISPLAY is unset): use --png PATH")
    geometries = []
    for k, (vertices, faces) in enumerate(meshes):
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(vertices, dtype=np.float64)),
                                         o3d.utility.Vector3iVector(np.array(faces, dtype=np.int32)))  # fmt: skip
        mesh.compute_vertex_normals()
        mesh.paint_uniform_color(np.asarray(colors[k] if colors is not None else label_color(k), dtype=np.float64))
        geometries.append(mesh)
    log.info("opening an Open3D window on %d meshes", len(geometries))
    o3d.visualization.draw_geometries(geometries, window_name=title, mesh_show_back_face=True)
