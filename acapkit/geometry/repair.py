"""Cleaning and isotropic remeshing of triangle soups before registration (pymeshlab).

PartNet leaves are soups: many components, duplicated and near-duplicated vertices,
zero-area and duplicated faces, non-manifold edges, and triangles from a few tiny ones to
long slivers. :func:`repair` welds and cleans such a mesh and remeshes it isotropically
(MeshLab's explicit remeshing: split, collapse, flip and relax to one target edge
length), so that the surface samples registration fits to come from even triangles.

Needs the ``[remesh]`` extra (``pip install 'acapkit[remesh]'``): pymeshlab, which is
GPL-3.0 licensed (acapkit itself is MIT; installing the extra brings GPL code into the
environment, not into acapkit).
"""

import logging

import numpy as np

from acapkit.errors import InputError
from acapkit.extras import require

log = logging.getLogger(__name__)

#: target edge length of the remeshing, percent of the bounding-box diagonal
TARGET_EDGE_PERCENT = 2.0
#: remeshing iterations
ITERATIONS = 4


def repair(vertices, faces, target_edge_percent=TARGET_EDGE_PERCENT, iterations=ITERATIONS, remesh=True,
           source="part"):  # fmt: skip
    """Weld, clean and (by default) isotropically remesh a triangle soup.

    Steps: merge vertices closer than 1e-6 of the diagonal, drop duplicate, zero-area
    and unreferenced elements, repair non-manifold edges and vertices, orient each
    connected piece's faces coherently, then explicit isotropic remeshing to an edge of
    ``target_edge_percent`` of the diagonal.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int
    target_edge_percent : float   target edge length, percent of the bounding-box diagonal
    iterations : int              remeshing iterations
    remesh : bool                 False: clean only
    source : str                  names the part in errors

    Returns
    -------
    vertices : (k, 3) float
    faces : (l, 3) int

    Raises
    ------
    MissingExtra
      pymeshlab is not installed.
    InputError
      Nothing is left after cleaning.
    """
    pymeshlab = require("pymeshlab", "remesh", "--repair")
    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int32)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f))
    ms.meshing_merge_close_vertices(threshold=pymeshlab.PercentageValue(1e-4))
    ms.meshing_remove_duplicate_faces()
    ms.meshing_remove_null_faces()
    ms.meshing_remove_unreferenced_vertices()
    ms.meshing_repair_non_manifold_edges()
    ms.meshing_repair_non_manifold_vertices()
    ms.meshing_re_orient_faces_coherently()  # one winding per connected piece (registration flips pieces whole)
    if remesh:
        ms.meshing_isotropic_explicit_remeshing(iterations=iterations,
                                                targetlen=pymeshlab.PercentageValue(target_edge_percent))  # fmt: skip
        ms.meshing_remove_unreferenced_vertices()
    mesh = ms.current_mesh()
    out_v = np.asarray(mesh.vertex_matrix(), dtype=np.float64)
    out_f = np.asarray(mesh.face_matrix(), dtype=np.int64)
    if len(out_f) == 0:
        raise InputError(source, "no triangles left after cleaning")
    log.debug("%s: repaired %d vertices / %d faces -> %d / %d", source, len(v), len(f), len(out_v), len(out_f))
    return out_v, out_f
