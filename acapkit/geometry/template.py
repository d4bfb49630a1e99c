"""The template box mesh that every part is registered from and encoded against.

:class:`Template` is a reference mesh with its topology and ACAP factorisation cached;
:func:`get_template` the DSG-Net template box (built by :func:`acapkit.geometry.cube.box_mesh`:
the cube [-0.25, 0.25]^3, 30 segments per edge, 5402 vertices, 10800 triangles, in the
vertex order of the authors' ``ref_cube.obj``, so our ACAP features are interchangeable
with the published DSG-Net data).
"""

import functools
import hashlib

import numpy as np

from acapkit.geometry import acap, topology
from acapkit.geometry.cube import HALF_EXTENT, N_FACES, N_VERTICES, SEGMENTS, box_mesh

__all__ = ["HALF_EXTENT", "N_FACES", "N_VERTICES", "SEGMENTS", "Template", "box_mesh", "get_template"]


class Template:
    """A reference mesh with its topology and factorisations cached.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (m, 3) int

    Attributes (computed once, on first use)
    ----------------------------------------
    edges : (e, 2) int            undirected edges, ``i < j``
    cot_weights : (e,) float      ``(cot a + cot b) / 2`` per edge
    normals : (n, 3) float        unit vertex normals
    neighbors : (n, n) csr        0/1 adjacency; ``neighbors[i].indices`` is the one-ring
    acap : ACAPReference          encode moments and the decode factorisation
    """

    def __init__(self, vertices, faces, name="mesh"):
        self.vertices, self.faces = topology.check_mesh(vertices, faces, name)
        self.vertices.setflags(write=False)
        self.faces.setflags(write=False)
        self.name = name

    @property
    def n_vertices(self):
        return len(self.vertices)

    @functools.cached_property
    def _edges_and_weights(self):
        return topology.cotangent_weights(self.vertices, self.faces)

    @property
    def edges(self):
        return self._edges_and_weights[0]

    @property
    def cot_weights(self):
        return self._edges_and_weights[1]

    @functools.cached_property
    def normals(self):
        return topology.vertex_normals(self.vertices, self.faces)

    @functools.cached_property
    def neighbors(self):
        return topology.adjacency(self.edges, self.n_vertices)

    def one_ring(self, i):
        """Indices of the vertices adjacent to vertex ``i``, ``(k,) int``."""
        nb = self.neighbors
        return nb.indices[nb.indptr[i] : nb.indptr[i + 1]]

    @functools.cached_property
    def acap(self):
        return acap.reference_for(self.vertices, self.faces)

    @functools.cached_property
    def sha256(self):
        """Hash of the vertices (rounded to 1e-6) and faces: identifies the template in shards."""
        h = hashlib.sha256()
        h.update((np.round(self.vertices, 6) + 0.0).astype("<f8").tobytes())
        h.update(self.faces.astype("<i8").tobytes())
        return h.hexdigest()


@functools.cache
def get_template():
    """The DSG-Net template box (a process-wide singleton, so its caches are shared)."""
    vertices, faces = box_mesh()
    return Template(vertices, faces, name="template")
