"""An interactive Open3D window on a few meshes (the ``[viz]`` extra).

Open3D loads the system library ``libusb-1.0-0``. :func:`acapkit.shards.export.scene`
gathers what to show; :func:`acapkit.render.render` draws the same scene headless into
a PNG without Open3D.
"""

import logging
import os
import sys

import numpy as np

from acapkit.errors import InputError
from acapkit.extras import require
from acapkit.render import label_color

log = logging.getLogger(__name__)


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
