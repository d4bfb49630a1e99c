"""SynChair: the synthetic chair benchmark with ground truth for disentanglement.

54 structures (9 back types x 3 leg styles x arms or not) times any number of geometric
variations (200 in the paper): shape ``(s, g)`` is a deterministic function of the
structure id ``s`` and the geometry id ``g`` (and the seed), so "the structure of A with
the geometry of B" has a ground truth. Counts of parts belong to the structure, sizes
to the geometry: every part that two structures share (the seat, the legs, the back
posts, the arms, ...) is the same mesh in both.

Frame and units (PartNet's): metres, y up, the floor at ``y = 0``, the chair's front
towards ``+z``, the seat centred on ``x = z = 0``. "Left" is ``+x`` (the left hand of a
person sitting on the chair).

Every part is the template box (:func:`acapkit.geometry.template.get_template`) deformed: scaled
into the part's extent, its long edges rounded (:func:`acapkit.geometry.deformations.round_section`),
its sections tapered or turned, sheared (splayed legs), and for the back a tilt and a
plan-view bow. A part is therefore a map of the unit cube; evaluated on the template's
vertices it keeps the template's vertex order and faces (an exact ground-truth
registration), evaluated on another tessellation of the cube it gives the same surface
with other triangles (``remesh``). Mirrored parts are exact mirror copies: vertex ``i``
of the copy is the mirror image of the vertex of the original at the mirrored template
position, so the template's faces stay outward.

Output (:func:`generate`): PartNet shape folders ``s{sid:02d}_g{gid:04d}/`` with
``result_after_merging.json`` and ``objs/``, a mesh pool ``.meshes/g{gid:04d}/`` that the
shapes' OBJ files are hard links to (every unique part mesh is written once), and
``synchair.json``. See ``docs/synchair.md``.

Modules (their public names are re-exported here):

- :mod:`~acapkit.datasets.synchair.structures`: the 54 structures (back types, leg
  styles, arms), their symbolic trees and PartNet hierarchies.
- :mod:`~acapkit.datasets.synchair.geometry`: the parameters of a geometry variation,
  the tessellations of the unit cube and the parts built on them (:class:`ChairGeometry`,
  :func:`shape_meshes`).
- :mod:`~acapkit.datasets.synchair.writer`: the shapes to write, their split, the shape
  folders, the mesh pool and ``synchair.json`` (:func:`generate`).
- :mod:`~acapkit.datasets.synchair.preview`: the preview picture (:func:`render_preview`).
"""

from acapkit.datasets.synchair.geometry import (
    PARAMETER_NAMES,
    PARAMETERS,
    Bar,
    ChairGeometry,
    Parameter,
    Slab,
    Tessellation,
    end_on,
    geometry_parameters,
    preview_tessellation,
    remesh_tessellation,
    section_points,
    shape_meshes,
    template_tessellation,
)
from acapkit.datasets.synchair.preview import render_preview
from acapkit.datasets.synchair.structures import (
    BACK_TYPES,
    FRAMES,
    LEG_STYLES,
    STRUCTURES,
    SURFACE_COUNTS,
    SURFACES,
    BackType,
    Structure,
    back_frame_parts,
    back_surface_parts,
    parse_structures,
    partnet_hierarchy,
    structure_counts,
    structure_leaves,
    structure_tree,
    tree_leaves,
)
from acapkit.datasets.synchair.writer import (
    FORMAT_VERSION,
    GEOMETRY_BLOCK,
    GEOMETRY_SPLIT,
    INDEX_FILE,
    N_VARIATIONS,
    POOL_DIR,
    RESULT_FILE,
    SPLIT_RULES,
    TEST_EVERY,
    check_writable,
    generate,
    geometry_split,
    index_data,
    plan_shapes,
    shape_id,
    split_of,
)

__all__ = [
    "BACK_TYPES",
    "BackType",
    "Bar",
    "ChairGeometry",
    "FORMAT_VERSION",
    "FRAMES",
    "GEOMETRY_BLOCK",
    "GEOMETRY_SPLIT",
    "INDEX_FILE",
    "LEG_STYLES",
    "N_VARIATIONS",
    "PARAMETERS",
    "PARAMETER_NAMES",
    "POOL_DIR",
    "Parameter",
    "RESULT_FILE",
    "SPLIT_RULES",
    "STRUCTURES",
    "SURFACES",
    "SURFACE_COUNTS",
    "Slab",
    "Structure",
    "TEST_EVERY",
    "Tessellation",
    "back_frame_parts",
    "back_surface_parts",
    "check_writable",
    "end_on",
    "generate",
    "geometry_parameters",
    "geometry_split",
    "index_data",
    "parse_structures",
    "partnet_hierarchy",
    "plan_shapes",
    "preview_tessellation",
    "remesh_tessellation",
    "render_preview",
    "section_points",
    "shape_id",
    "shape_meshes",
    "split_of",
    "structure_counts",
    "structure_leaves",
    "structure_tree",
    "template_tessellation",
    "tree_leaves",
]
