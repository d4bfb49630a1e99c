"""acapkit: the geometry core of the toolkit (no torch).

Template box mesh, oriented boxes, non-rigid registration, ACAP encode/decode, part trees
and relations, shards, metrics, mesh I/O and rendering, as small functions over numpy
arrays. The verbs a user needs are here at the top (docs/api.md)::

    import acapkit
    t = acapkit.template()
    features = acapkit.encode(deformed_vertices)          # (5402, 9)
    vertices = acapkit.decode(features)                   # (5402, 3)

The library never prints: it logs through ``logging.getLogger("acapkit....")`` (no
handlers attached) and takes ``progress`` callbacks; the CLI draws the bars.
"""

import logging

from acapkit import datasets, geometry, io, metrics, parts, registration, render, shards
from acapkit.api import (
    chamfer,
    coverage_quality,
    decode,
    detect_relations,
    emd,
    encode,
    fit_obb,
    load_mesh,
    open_shards,
    read_tree,
    register,
    sample_shape,
    save_mesh,
    template,
    tree_distance,
    write_tree,
)
from acapkit.errors import AcapkitError, InputError, MeshReadError
from acapkit.extras import MissingExtra
from acapkit.geometry.boxes import Box
from acapkit.geometry.template import Template
from acapkit.parts.tree import PartNode, PartTree
from acapkit.registration import Registration, RegistrationOptions
from acapkit.version import __version__

#: The 0.1 name of :class:`RegistrationOptions`, kept for one version (not in ``__all__``).
Options = RegistrationOptions

logging.getLogger(__name__).addHandler(logging.NullHandler())

# The 0.1 module names, kept for one version (CHANGELOG.md lists every move)
acap = geometry.acap
obb = geometry.boxes
meshio = io.meshes
parttree = parts.tree

__all__ = [
    "AcapkitError",
    "Box",
    "InputError",
    "MeshReadError",
    "MissingExtra",
    "PartNode",
    "PartTree",
    "Registration",
    "RegistrationOptions",
    "Template",
    "__version__",
    "chamfer",
    "coverage_quality",
    "datasets",
    "decode",
    "detect_relations",
    "emd",
    "encode",
    "fit_obb",
    "geometry",
    "io",
    "load_mesh",
    "metrics",
    "open_shards",
    "parts",
    "read_tree",
    "register",
    "registration",
    "render",
    "sample_shape",
    "save_mesh",
    "shards",
    "template",
    "tree_distance",
    "write_tree",
]
