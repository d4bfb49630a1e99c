"""Segmented meshes of one's own -> a PartNet shape folder.

:func:`import_parts` reads the parts of one shape and writes the folder that
:func:`acapkit.parts.partnet.read_partnet` and ``acapkit preprocess`` read:
``result_after_merging.json`` and ``objs/<part>.obj``. Its input is either

- a **folder of part meshes**, one file per part (:data:`PART_EXTENSIONS`), whose name
  without the extension is the part's label (``back_surface.obj``) or its label path
  below the root, with ``.`` or ``__`` between the levels
  (``chair_back.back_surface.obj``, ``chair_back__back_surface.obj``). A trailing number
  numbers duplicates and is dropped (``leg_1.obj``, ``leg_2.obj``, Blender's
  ``leg.001.obj``: two ``leg`` parts). Or a **mapping** (:func:`read_mapping`) gives each
  file's full label path, taken as written; or
- a **GLB/glTF scene**: each node that holds a mesh is a part, labelled from its node name
  as a file is from its file name, below the labels of its named ancestor nodes; every
  node's transform is applied. A mapping then names node names.

Labels that are paths build the intermediate nodes (``chair/chair_back/back_surface``
makes ``chair_back`` a parent); a plain label goes under the root. The root is the
category's root label (``chair``); a path may start with it or not. A leaf is one part
(PartNet leaves may be several OBJ files; an imported leaf is one). Node ids are
pre-order from 0.

The folder is written into a temporary sibling (a hidden name) and renamed into place,
so a failure leaves nothing half-written. Labels are not checked against the category's
set here: :func:`acapkit.parts.tree.validate_tree` on the folder read back says which
fall outside it.
"""

import itertools
import json
import logging
import os
import re
import shutil
from dataclasses import dataclass

import numpy as np

from acapkit.errors import InputError, MeshReadError
from acapkit.io.atomic import read_json, write_atomic
from acapkit.io.meshes import load_mesh, save_obj
from acapkit.parts.partnet import MESH_FOLDERS, RESULT_FILES, find_result_file
from acapkit.parts.semantics import Semantics, load_semantics

log = logging.getLogger(__name__)

#: Extensions read as part meshes in a folder (through :func:`acapkit.io.meshes.load_mesh`).
PART_EXTENSIONS = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
#: Extensions of a scene whose nodes are the parts.
SCENE_EXTENSIONS = (".glb", ".gltf")
#: Files that travel with meshes (materials, textures, glTF buffers): skipped without a warning.
COMPANION_EXTENSIONS = (".mtl", ".bin", ".png", ".jpg", ".jpeg")

# Between label levels in a file or node name; labels themselves hold neither.
_LEVEL_SEPARATOR = re.compile(r"\.|__")
# A duplicate's number at the end of a label: leg_1, leg-2.
_DUPLICATE_NUMBER = re.compile(r"[_-]\d+$")


@dataclass(eq=False)
class Part:
    """One part read from the input.

    Attributes
    ----------
    path : tuple of str    its labels below the root, the last one its own
    source : str           the file, or ``scene.glb: node NAME``, for messages
    name : str             the file's stem or the node's name (the written OBJ's name comes from it)
    vertices : (n, 3) float
    faces : (m, 3) int
    """

    path: tuple
    source: str
    name: str
    vertices: np.ndarray
    faces: np.ndarray


def import_parts(source, out_dir, category="Chair", shape_id=None, mapping=None, force=False, warn=None):
    """Write a PartNet shape folder from a folder of part meshes or a GLB/glTF scene.

    Parameters
    ----------
    source : str or os.PathLike    a folder of part meshes, or a ``.glb`` / ``.gltf`` file
    out_dir : str or os.PathLike   the folder the shape folder goes in (made if missing)
    category : str or Semantics    the label set whose root label is the tree's root
    shape_id : str, optional       the shape folder's name (default: the input's stem)
    mapping : str or os.PathLike or dict, optional
      Each file's (or node's) full label path (:func:`read_mapping`); parts it does not
      name are skipped with a warning.
    force : bool                   replace an existing shape folder
    warn : callable, optional
      Called with each warning line (a skipped file); default: the module's logger.

    Returns
    -------
    str    the shape folder written, ``out_dir/shape_id``

    Raises
    ------
    InputError
      No input, no parts, an unreadable or empty mesh, non-finite coordinates, an empty
      label, a part that is also the parent of another, a mapping entry naming no file,
      or an existing shape folder without ``force``; one line naming the input.
    """
    warn = warn or log.warning
    source = os.fspath(source)
    semantics = category if isinstance(category, Semantics) else load_semantics(category)
    root = semantics.root
    mapping_source = "mapping"
    if isinstance(mapping, (str, os.PathLike)):
        mapping_source = os.fspath(mapping)
        mapping = read_mapping(mapping_source)
    if os.path.isdir(source):
        parts = read_part_folder(source, root, mapping, warn, mapping_source)
    elif os.path.isfile(source) and source.lower().endswith(SCENE_EXTENSIONS):
        parts = read_part_scene(source, root, mapping, warn, mapping_source)
    elif os.path.exists(source):
        raise InputError(source, f"expected a folder of part meshes or a {'/'.join(SCENE_EXTENSIONS)} scene")
    else:
        raise InputError(source, "no such file or folder")
    if not parts:
        raise InputError(source, "no parts to import")
    shape_id = _check_shape_id(shape_id or os.path.splitext(os.path.basename(os.path.normpath(source)))[0])
    hierarchy, objs = build_hierarchy(parts, root)
    return write_shape_folder(os.path.join(os.fspath(out_dir), shape_id), hierarchy, objs, force)


# -- labels -------------------------------------------------------------------------------


def label_path_from_name(name, root, source):
    """The label path a file stem or node name stands for.

    ``chair_back.back_surface`` and ``chair_back__back_surface`` give
    ``("chair_back", "back_surface")``; a leading root label is dropped; a trailing
    duplicate number (``leg_1``, ``leg-1``, ``leg.001``) is dropped; spaces become ``_``
    (``Back Surface`` -> ``Back_Surface``: labels are compared as written, case included).

    Returns
    -------
    tuple of str    the labels below the root, at least one

    Raises
    ------
    InputError
      An empty label (``_1.obj``, ``chair_back..seat.obj``) or a name that is the root.
    """
    levels = _LEVEL_SEPARATOR.split(re.sub(r"\s+", "_", name.strip()))
    if len(levels) > 1 and levels[-1].isdigit():  # Blender numbers copies leg.001
        levels = levels[:-1]
    levels[-1] = _DUPLICATE_NUMBER.sub("", levels[-1])
    return _below_root(levels, root, source, f"name {name!r}")


def label_path_from_mapping(value, root, source):
    """The labels below the root of a mapping's ``full/label/path`` (taken as written)."""
    if not isinstance(value, str):
        raise InputError(source, f"label path must be a string, got {value!r}")
    return _below_root(value.strip().split("/"), root, source, f"label path {value!r}")


def _below_root(levels, root, source, what):
    levels = [level.strip() for level in levels]
    if not all(levels):
        raise InputError(source, f"{what} has an empty label")
    if any(any(c.isspace() for c in level) for level in levels):
        raise InputError(source, f"{what}: labels cannot hold spaces (label sets are space separated)")
    if levels[0] == root:
        levels = levels[1:]
    if not levels:
        raise InputError(source, f"{what} is the root {root!r}, not a part")
    return tuple(levels)


def read_mapping(path):
    """Read a mapping from part names to full label paths.

    A ``.json`` file holds one object ``{"leg_front.obj": "chair/chair_base/regular_leg_base/leg", ...}``;
    any other file has one ``NAME full/label/path`` per line (the path is the last field,
    so names may hold spaces; blank lines and ``#`` comments are skipped). A name is a
    file name in the folder (with or without its extension) or a node name in a scene.

    Returns
    -------
    dict of str -> str

    Raises
    ------
    InputError
      An unreadable or malformed file, a line without two fields, a name given twice.
    """
    path = os.fspath(path)
    if path.lower().endswith(".json"):
        data = read_json(path)
        if not isinstance(data, dict) or not all(isinstance(v, str) for v in data.values()):
            raise InputError(path, 'expected a JSON object {"file name": "full/label/path", ...}')
        return data
    try:
        with open(path) as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read mapping ({getattr(exc, 'strerror', None) or exc})") from None
    mapping = {}
    for number, line in enumerate(lines, start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.rsplit(None, 1)
        if len(fields) != 2:
            raise InputError(f"{path}:{number}", f"expected 'NAME full/label/path', got {line!r}")
        if fields[0] in mapping:
            raise InputError(f"{path}:{number}", f"{fields[0]!r} is mapped twice")
        mapping[fields[0]] = fields[1]
    return mapping


# -- reading the parts --------------------------------------------------------------------


def read_part_folder(folder, root, mapping=None, warn=None, mapping_source="mapping"):
    """Read every part mesh of a folder (its direct files, in natural name order).

    Parameters
    ----------
    folder : str
    root : str                   the root label
    mapping : dict, optional     file name or stem -> full label path
    warn : callable              called with one line per skipped file
    mapping_source : str         the mapping's file, for messages (skipped when it is in the folder)

    Returns
    -------
    list of Part
    """
    warn = warn or log.warning
    names = sorted(os.listdir(folder), key=_natural_key)
    paths = {name: os.path.join(folder, name) for name in names if not name.startswith(".")}
    skip = os.path.realpath(mapping_source)
    meshes = []
    for name, path in paths.items():
        ext = os.path.splitext(name)[1].lower()
        if os.path.isdir(path):
            warn(f"{path}: a folder, skipped (parts are the folder's own files)")
        elif ext in PART_EXTENSIONS:
            meshes.append(name)
        elif ext not in COMPANION_EXTENSIONS and os.path.realpath(path) != skip:
            warn(f"{path}: not a part mesh ({', '.join(PART_EXTENSIONS)}), skipped")
    labels = None if mapping is None else _labels_from_mapping(mapping, meshes, folder, root, warn, mapping_source)
    parts = []
    for name in meshes:
        path = os.path.join(folder, name)
        stem = os.path.splitext(name)[0]
        if labels is None:
            label_path = label_path_from_name(stem, root, path)
        elif name in labels:
            label_path = labels[name]
        else:
            continue
        vertices, faces = load_mesh(path)  # MeshReadError names the file: unreadable, empty, NaN
        parts.append(Part(label_path, path, stem, vertices, faces))
    return parts


def _labels_from_mapping(mapping, meshes, folder, root, warn, mapping_source):
    """{mesh file name: label path} for the files a mapping names; warns of the others."""
    by_stem = {}
    for name in meshes:
        by_stem.setdefault(os.path.splitext(name)[0], []).append(name)
    labels = {}
    for key, value in mapping.items():
        if key in meshes:
            name = key
        elif len(by_stem.get(key, ())) == 1:
            name = by_stem[key][0]
        elif key in by_stem:
            raise InputError(mapping_source, f"entry {key!r} matches {', '.join(by_stem[key])}: give the file name")
        else:
            raise InputError(mapping_source, f"entry {key!r} names no part mesh in {folder}")
        labels[name] = label_path_from_mapping(value, root, f"{mapping_source}: entry {key!r}")
    for name in meshes:
        if name not in labels:
            warn(f"{os.path.join(folder, name)}: not in the mapping, skipped")
    return labels


def read_part_scene(path, root, mapping=None, warn=None, mapping_source="mapping"):
    """Read the parts of a GLB/glTF scene: one per node holding a triangle mesh.

    Node names are trimesh's (a name used twice is numbered ``leg_1``, ``leg_2``; an
    unnamed node is its index). Labels come from the node's name below those of its named
    ancestors; an ancestor named the root label stands for the root.

    Returns
    -------
    list of Part
      Vertices in scene coordinates (every transform from the node up applied).
    """
    import trimesh

    warn = warn or log.warning
    try:
        scene = trimesh.load(path, force="scene", process=False)
    except Exception as exc:  # trimesh raises many types; the reason is what matters
        raise MeshReadError(path, f"cannot read scene ({type(exc).__name__}: {exc})") from None
    graph = scene.graph
    nodes = list(graph.nodes_geometry)
    if mapping is not None:
        for key in mapping:
            if key not in nodes:
                raise InputError(mapping_source, f"entry {key!r} names no mesh node in {path}")
    parts = []
    for node in nodes:
        source = f"{path}: node {node!r}"
        transform, geometry_name = graph[node]
        mesh = scene.geometry[geometry_name]
        if not isinstance(mesh, trimesh.Trimesh):
            warn(f"{source}: a {type(mesh).__name__}, not a triangle mesh, skipped")
            continue
        if mapping is not None:
            if node not in mapping:
                warn(f"{source}: not in the mapping, skipped")
                continue
            label_path = label_path_from_mapping(mapping[node], root, f"{mapping_source}: entry {node!r}")
        else:
            label_path = _scene_label_path(graph, node, root, source)
        vertices, faces = _scene_mesh(mesh, transform, source)
        parts.append(Part(label_path, source, node, vertices, faces))
    return parts


def _scene_label_path(graph, node, root, source):
    """A mesh node's labels: its named ancestors' (up to one named the root), then its own."""
    if node.isdigit():
        raise InputError(source, "the node has no name (its label): name it, or give a mapping")
    ancestors, parents, frame = [], graph.transforms.parents, node
    while frame in parents and parents[frame] != graph.base_frame:
        frame = parents[frame]
        if frame == root:
            break
        if not frame.isdigit():  # unnamed nodes add no level
            ancestors.insert(0, frame)
    above = [level for name in ancestors for level in label_path_from_name(name, root, source)]
    return tuple(above) + label_path_from_name(node, root, source)


def _scene_mesh(mesh, transform, source):
    """``(vertices (n, 3) float, faces (m, 3) int)`` of a scene mesh, transformed to the scene."""
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshReadError(source, "no triangles in the mesh")
    matrix = np.asarray(transform, dtype=np.float64)
    vertices = vertices @ matrix[:3, :3].T + matrix[:3, 3]
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices).all(axis=1)).sum())
        raise MeshReadError(source, f"{bad} vertices have NaN or infinite coordinates")
    return vertices, faces


def _natural_key(name):
    """Sort key putting leg_2 before leg_10."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t) for t in re.split(r"(\d+)", name)]


# -- the hierarchy ------------------------------------------------------------------------


def build_hierarchy(parts, root):
    """The PartNet hierarchy of the parts, and the OBJ each leaf names.

    Parameters
    ----------
    parts : list of Part
    root : str    the root label

    Returns
    -------
    hierarchy : list holding the root node (``result_after_merging.json``'s data)
    objs : dict of str -> Part    OBJ name (without ``.obj``) -> the part written there

    Raises
    ------
    InputError
      A part whose label path is also another part's parent (``chair_back.obj`` beside
      ``chair_back.back_surface.obj``): PartNet keeps geometry on leaves only.
    """
    top = {"name": root, "children": []}
    groups, leaves, objs = {(): top}, {}, {}
    for part in parts:
        parent = top
        for depth in range(1, len(part.path)):
            prefix = part.path[:depth]
            if prefix in leaves:
                raise _nesting_error(part, prefix, leaves[prefix], root)
            if prefix not in groups:
                groups[prefix] = {"name": prefix[-1], "children": []}
                parent["children"].append(groups[prefix])
            parent = groups[prefix]
        if part.path in groups:
            child = next(p for p in parts if p.path[: len(part.path)] == part.path and p.path != part.path)
            raise _nesting_error(child, part.path, part, root)
        leaves.setdefault(part.path, part)
        obj = _unique_name(_safe_name(part.name), objs)
        objs[obj] = part
        parent["children"].append({"name": part.path[-1], "objs": [obj]})
    return [_numbered(top, itertools.count())], objs


def _nesting_error(part, prefix, leaf, root):
    where = "/".join((root,) + prefix)
    return InputError(part.source, f"puts a part under {where}, which {leaf.source} makes a part itself "
                                   "(PartNet keeps geometry on leaves only)")  # fmt: skip


def _numbered(node, counter):
    """The node with ``id`` and ``text`` first, as PartNet writes them; ids pre-order."""
    out = {"id": next(counter), "name": node["name"], "text": node["name"].replace("_", " ").title()}
    if "objs" in node:
        out["objs"] = node["objs"]
    else:
        out["children"] = [_numbered(child, counter) for child in node["children"]]
    return out


def _safe_name(name):
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip(".") or "part"


def _unique_name(name, taken):
    if name not in taken:
        return name
    k = 2
    while f"{name}-{k}" in taken:
        k += 1
    return f"{name}-{k}"


def _check_shape_id(shape_id):
    if not shape_id or os.path.basename(shape_id) != shape_id or shape_id.startswith("."):
        raise InputError("--id", f"{shape_id!r} is not a folder name (no '/', not starting with '.')")
    return shape_id


# -- writing ------------------------------------------------------------------------------


def write_shape_folder(target, hierarchy, objs, force=False):
    """Write ``result_after_merging.json`` and ``objs/`` into ``target``, atomically.

    Everything goes into a hidden sibling first, which is renamed to ``target`` at the
    end; a failure removes it. With ``force`` an existing shape folder (one holding a
    hierarchy file, or empty) is replaced, never a folder of anything else.

    Parameters
    ----------
    target : str
    hierarchy : list      the hierarchy file's data
    objs : dict of str -> Part

    Returns
    -------
    str    ``target``
    """
    _check_target(target, force)
    parent, name = os.path.split(os.path.abspath(target))
    os.makedirs(parent, exist_ok=True)
    staging = os.path.join(parent, f".{name}.tmp.{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)  # a crashed run's, with this pid
    try:
        os.makedirs(os.path.join(staging, MESH_FOLDERS[0]))
        for obj, part in objs.items():
            save_obj(os.path.join(staging, MESH_FOLDERS[0], f"{obj}.obj"), part.vertices, part.faces)
        write_atomic(os.path.join(staging, RESULT_FILES[0]), lambda fh: json.dump(hierarchy, fh, indent=1))
        _move_into_place(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return target


def _check_target(target, force):
    if not os.path.lexists(target):
        return
    if not force:
        raise InputError(target, "already exists (--force replaces it)")
    if not os.path.isdir(target) or os.path.islink(target):
        raise InputError(target, "exists and is not a folder: not replaced")
    if os.listdir(target) and find_result_file(target) is None:
        raise InputError(target, "holds files but no hierarchy file: not a shape folder, not replaced")


def _move_into_place(staging, target):
    if not os.path.lexists(target):
        os.rename(staging, target)
        return
    parent, name = os.path.split(os.path.abspath(target))
    old = os.path.join(parent, f".{name}.old.{os.getpid()}")
    shutil.rmtree(old, ignore_errors=True)
    os.rename(target, old)
    try:
        os.rename(staging, target)
    except OSError:
        os.rename(old, target)  # put the previous folder back
        raise
    shutil.rmtree(old, ignore_errors=True)
