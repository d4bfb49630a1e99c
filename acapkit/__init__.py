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
from importlib import metadata as _metadata

try:  # first: submodules read it while the package is still importing
    __version__ = _metadata.version("acapkit")
except _metadata.PackageNotFoundError:  # a source tree that was never installed
    __version__ = "0+unknown"

# The submodule acapkit.template is imported before the function template() takes its
# name at the top: ``from acapkit.template import get_template`` keeps working.
from acapkit import acap, meshio, metrics, obb, parttree, registration, render, shards
from acapkit import template as template_module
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
from acapkit.obb import Box
from acapkit.parttree import PartNode, PartTree
from acapkit.registration import Options, Registration
from acapkit.template import Template

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = [
    "AcapkitError",
    "Box",
    "InputError",
    "MeshReadError",
    "MissingExtra",
    "Options",
    "PartNode",
    "PartTree",
    "Registration",
    "Template",
    "__version__",
    "acap",
    "chamfer",
    "coverage_quality",
    "decode",
    "detect_relations",
    "emd",
    "encode",
    "fit_obb",
    "load_mesh",
    "meshio",
    "metrics",
    "obb",
    "open_shards",
    "parttree",
    "read_tree",
    "register",
    "registration",
    "render",
    "sample_shape",
    "save_mesh",
    "shards",
    "template",
    "template_module",
    "tree_distance",
    "write_tree",
]
