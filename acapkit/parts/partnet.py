"""Reading a PartNet shape folder into a part tree with each leaf's meshes.

A folder ``<anno_id>/`` holds ``result_after_merging.json`` (preferred, the hierarchy
StructureNet and DSG-Net use) or ``result.json``: a list holding the root node. Nodes are
``{id, name, text, children}``; leaves are ``{id, name, text, objs: [...]}`` and their
geometry is the union of the meshes ``<obj>.obj`` in the folder's mesh folder (often not
watertight, with many components and duplicated vertices; kept as they are). PartNet v0
keeps them in ``objs/``, PartNet-Mobility in ``textured_objs/`` (beside its URDF, convex-hull
STLs, images and ``meta.json``, which are not read); ``objs/`` wins when both exist
(:data:`MESH_FOLDERS`). A part file may carry the whole shape's vertex list (PartNet v0's
``objs/new-*.obj`` do) while its faces use a few hundred: only the vertices its faces use
are kept, so boxes, registration and relations see the part's own surface. ``name`` is the level label, so the
full label is the '/'-joined path of names; ``text`` (the human-readable name) is not kept.
PartNet is y-up; coordinates are kept as they are.

:func:`read_shape` reads either input of the toolkit: a PartNet folder or a StructureNet
JSON file.
"""

import os

from acapkit.errors import InputError, MeshReadError
from acapkit.io.atomic import read_json
from acapkit.io.meshes import load_union
from acapkit.parts.tree import PartNode, PartTree, check_depth, compute_boxes, read_structurenet, resolve_semantics

#: Hierarchy files, in the order they are looked for.
RESULT_FILES = ("result_after_merging.json", "result.json")
#: Mesh folders (PartNet v0, PartNet-Mobility), in the order they are looked for.
MESH_FOLDERS = ("objs", "textured_objs")


class PartMeshError(MeshReadError):
    """A leaf's mesh file is missing or unusable.

    ``source`` is the shape folder; ``leaf`` names the leaf (its label path and id) and
    ``detail`` the file and what is wrong with it, so a batch can report the part apart.
    """

    def __init__(self, folder, leaf, detail):
        self.leaf, self.detail = leaf, detail
        super().__init__(folder, f"leaf {leaf}: {detail}")


def find_mesh_folder(folder):
    """The mesh folder of a shape folder (the first of :data:`MESH_FOLDERS` there), or None."""
    return _first_of(folder, MESH_FOLDERS, os.path.isdir)


def read_root_label(folder):
    """The root's ``name`` from a shape folder's hierarchy file (no mesh is read), or None
    when the folder has no readable hierarchy file (reading it in full will say why)."""
    path = find_result_file(folder)
    if path is None:
        return None
    try:
        data = read_json(path)
    except InputError:
        return None
    if isinstance(data, list) and len(data) == 1 and isinstance(data[0], dict):
        name = data[0].get("name")
        return name if isinstance(name, str) else None
    return None


def find_result_file(folder):
    """The hierarchy file of a shape folder, or None when it has neither."""
    return _first_of(folder, RESULT_FILES, os.path.isfile)


def _first_of(folder, names, exists):
    """``folder/name`` for the first of ``names`` that ``exists(path)``, or None."""
    return next((p for p in (os.path.join(folder, n) for n in names) if exists(p)), None)


def read_partnet(folder, semantics=None, result_file=None):
    """Read a PartNet shape folder, with every leaf's meshes and every node's box.

    Parameters
    ----------
    folder : str or os.PathLike
    result_file : str, optional
      The hierarchy file to read (default: the first of :data:`RESULT_FILES` there).
    semantics : Semantics or str or None
      The category's label set, a category name, or None to guess it from the root's
      name (:func:`acapkit.parts.tree.resolve_semantics`).

    Returns
    -------
    PartTree
      ``source`` is the folder; leaves carry ``mesh = (vertices (n, 3), faces (m, 3))``
      (None for a leaf that lists no objs); boxes are fitted
      (:func:`acapkit.parts.tree.compute_boxes`). Labels are not checked here:
      :func:`acapkit.parts.tree.validate_tree` reports unknown ones.

    Raises
    ------
    InputError
      No folder or hierarchy file, malformed JSON, a node without a name or with
      malformed fields, a tree deeper than :data:`acapkit.parts.tree.MAX_DEPTH` levels.
    PartMeshError
      A leaf's OBJ file is missing, empty, unreadable, refers to vertices it does not have
      or has NaN coordinates where its faces are (the message names the leaf and file).
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise InputError(folder, "no such folder")
    path = find_result_file(folder) if result_file is None else os.fspath(result_file)
    if path is None:
        raise InputError(folder, f"no {' or '.join(RESULT_FILES)} in the folder")
    try:
        data = read_json(path)
    except InputError as exc:
        raise InputError(folder, f"{os.path.basename(path)}: {exc.reason}") from None
    if not isinstance(data, list) or len(data) != 1 or not isinstance(data[0], dict):
        raise InputError(folder, f"{os.path.basename(path)}: expected a list holding one root object")
    check_depth(data[0], folder)
    meshes = find_mesh_folder(folder) or os.path.join(folder, MESH_FOLDERS[0])
    root = _read_node(data[0], folder, "", meshes)
    tree = PartTree(root, folder, resolve_semantics(semantics, root.label))
    return compute_boxes(tree)


def _read_node(data, folder, parent_path, meshes):
    name = data.get("name")
    if not isinstance(name, str):
        raise InputError(folder, f"node under {parent_path or 'the root'}: 'name' must be a string, got {name!r}")
    where = f"{parent_path}/{name}" if parent_path else name
    node_id = data.get("id")
    if node_id is not None and (isinstance(node_id, bool) or not isinstance(node_id, int)):
        raise InputError(folder, f"node {where}: 'id' must be an integer, got {node_id!r}")
    children = data.get("children", [])
    if not isinstance(children, list) or not all(isinstance(c, dict) for c in children):
        raise InputError(folder, f"node {where}: 'children' must be a list of objects")
    node = PartNode(name, node_id, children=[_read_node(c, folder, where, meshes) for c in children])
    # Only leaves carry geometry: an internal node's parts are its children's.
    if node.is_leaf:
        node.mesh = _read_leaf_mesh(data.get("objs", []), folder, where, node_id, meshes)
    return node


def _read_leaf_mesh(objs, folder, where, node_id, meshes):
    leaf = where if node_id is None else f"{where} (id {node_id})"
    if not isinstance(objs, list) or not all(isinstance(o, str) for o in objs):
        raise InputError(folder, f"leaf {leaf}: 'objs' must be a list of names")
    for obj in objs:
        # a name, not a path: a hierarchy file must not reach outside its folder
        if not obj or os.path.basename(obj) != obj or obj in (".", ".."):
            raise InputError(folder, f"leaf {leaf}: bad obj name {obj!r}")
    if not objs:
        return None
    try:
        return load_union([os.path.join(meshes, f"{obj}.obj") for obj in objs], referenced_only=True)
    except MeshReadError as exc:
        relative = os.path.relpath(exc.source, folder)
        raise PartMeshError(folder, leaf, f"{relative}: {exc.reason}") from None


def read_shape(path, semantics=None):
    """Read a shape from a PartNet folder or a StructureNet JSON file.

    Parameters
    ----------
    path : str or os.PathLike     a folder is read as PartNet, a file as StructureNet JSON,
                                  except PartNet's own ``result_after_merging.json`` or
                                  ``result.json``, which is read with its folder
    semantics : Semantics or str or None   see :func:`acapkit.parts.tree.resolve_semantics`

    Returns
    -------
    PartTree
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        return read_partnet(path, semantics)
    if not os.path.exists(path):
        raise InputError(path, "no such file or folder")
    folder = os.path.dirname(path) or "."
    if os.path.basename(path) in RESULT_FILES and find_mesh_folder(folder) is not None:
        return read_partnet(folder, semantics, result_file=path)
    return read_structurenet(path, semantics)
