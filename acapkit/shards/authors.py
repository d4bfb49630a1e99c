"""Import the DSG-Net authors' processed data into shards.

The published data holds, per shape ``<id>``, a hierarchy ``<id>.json`` (StructureNet
JSON whose nodes carry ids) and ``<id>.npz`` with one row per node id:

=========  ===============  ===============================================================
key        shape            meaning
=========  ===============  ===============================================================
``LOGR``   (R, 5402, 3)     log R entries (0,1), (0,2), (1,2) per template vertex
``S``      (R, 5402, 6)     stretch upper triangle (0,0), (0,1), (0,2), (1,1), (1,2), (2,2)
``partsV`` (R, 5402, 3)     the deformed template (the part's registered vertices)
``box``    (R, 12)          the node's StructureNet box
=========  ===============  ===============================================================

Our channel layout ``[K01, K02, K12, S00, S01, S02, S11, S12, S22]`` is their ``LOGR``
followed by their ``S``. Leaves (nodes without children) become the parts; every node's
box comes from ``box`` (and is written into the stored tree, so the two agree).
"""

import hashlib
import os

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry import acap
from acapkit.geometry.template import N_VERTICES, get_template
from acapkit.io.atomic import read_json
from acapkit.parts.semantics import load_semantics
from acapkit.parts.tree import MAX_CHILDREN, tree_from_structurenet, tree_to_structurenet, validate_tree
from acapkit.shards.format import ShapeRecord
from acapkit.shards.writer import ShardWriter

SPLIT_RULES = ("hash", "train")
ARRAYS = {"LOGR": 3, "S": 6, "partsV": 3}


def hash_split(shape_id):
    """A shape's split from its id alone: "test" for a quarter of ids, "train" otherwise.

    The first 8 hex digits of ``sha256(shape_id)`` taken modulo 4; 0 means test.
    """
    return "test" if int(hashlib.sha256(shape_id.encode("utf-8")).hexdigest()[:8], 16) % 4 == 0 else "train"


def find_shapes(input_dir):
    """Shape ids of a folder: the stems of ``*.json`` files, sorted.

    Raises
    ------
    InputError   the folder is missing or has no JSON file
    """
    input_dir = os.fspath(input_dir)
    if not os.path.isdir(input_dir):
        raise InputError(input_dir, "no such folder")
    ids = sorted(name[:-5] for name in os.listdir(input_dir) if name.endswith(".json"))
    if not ids:
        raise InputError(input_dir, "holds no <id>.json hierarchy files")
    return ids


def read_shape(input_dir, shape_id, semantics="Chair"):
    """Read one shape of the authors' data as a :class:`~acapkit.shards.ShapeRecord`.

    Parameters
    ----------
    input_dir : str
    shape_id : str                  reads ``<shape_id>.json`` and ``<shape_id>.npz``
    semantics : str or Semantics    the label set (category name)

    Returns
    -------
    ShapeRecord
      ``registration`` per part: ``{"source": "dsgnet", "decode_error": ...}``, the
      largest distance between our decode of their features and their ``partsV``, over
      the part's bounding-box diagonal.

    Raises
    ------
    InputError
      Named by the file: missing files, missing or misshapen arrays, non-finite values,
      node ids that are not rows, or a tree the filters reject (unknown labels, more than
      10 children, ...).
    """
    json_path = os.path.join(input_dir, f"{shape_id}.json")
    npz_path = os.path.join(input_dir, f"{shape_id}.npz")
    tree = tree_from_structurenet(read_json(json_path), json_path, semantics)
    arrays = _read_npz(npz_path)
    rows = len(arrays["box"])
    nodes = tree.nodes()
    for node in nodes:
        if isinstance(node.id, bool) or not isinstance(node.id, int) or not 0 <= node.id < rows:
            raise InputError(json_path, f"node {node.full_label} has id {node.id!r}, not a row of {npz_path} "
                                        f"(0..{rows - 1})")  # fmt: skip
        node.box = arrays["box"][node.id].copy()
    problems = validate_tree(tree)
    if problems:
        raise InputError(json_path, "; ".join(str(p) for p in problems))
    leaves = [k for k, node in enumerate(nodes) if node.is_leaf]
    rows = [nodes[k].id for k in leaves]
    features = np.concatenate([arrays["LOGR"][rows], arrays["S"][rows]], axis=2)
    vertices = arrays["partsV"][rows]
    centers = vertices.mean(axis=1)
    decoded = acap.decode(features, center=centers)
    diagonal = np.maximum(np.linalg.norm(np.ptp(vertices, axis=1), axis=1), 1e-12)
    errors = np.linalg.norm(decoded - vertices, axis=2).max(axis=1) / diagonal
    return ShapeRecord(
        shape_id=shape_id,
        tree=tree_to_structurenet(tree),
        boxes=np.array([node.box for node in nodes]),
        leaf_nodes=np.array(leaves),
        labels=[nodes[k].full_label for k in leaves],
        semantic_ids=np.array([nodes[k].semantic_id for k in leaves]),
        features=features,
        centers=centers,
        vertices=vertices,
        registration=[{"source": "dsgnet", "decode_error": float(e)} for e in errors],
        meta={"source": "dsgnet", "node_ids": [node.id for node in nodes]},
    )


def _read_npz(path):
    if not os.path.isfile(path):
        raise InputError(path, "no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: np.asarray(data[key], dtype=np.float64) for key in ("LOGR", "S", "partsV", "box")
                      if key in data.files}  # fmt: skip
    except (OSError, ValueError) as exc:
        raise InputError(path, f"not a readable .npz file ({exc})") from None
    missing = [key for key in ("LOGR", "S", "partsV", "box") if key not in arrays]
    if missing:
        raise InputError(path, f"lacks {', '.join(missing)}")
    rows = len(arrays["box"])
    if arrays["box"].shape != (rows, 12):
        raise InputError(path, f"box must be (R, 12), got {arrays['box'].shape}")
    for key, width in ARRAYS.items():
        if arrays[key].shape != (rows, N_VERTICES, width):
            raise InputError(path, f"{key} must be ({rows}, {N_VERTICES}, {width}), got {arrays[key].shape}")
    for key, value in arrays.items():
        if not np.isfinite(value).all():
            raise InputError(path, f"{key} holds NaN or infinite values")
    return arrays


def import_dsgnet(input_dir, out_dir, category="Chair", split="hash", shapes_per_shard=256, feature_dtype="float32",
                  progress=None):  # fmt: skip
    """Convert a folder of the authors' data into a shard set.

    Parameters
    ----------
    input_dir, out_dir : str
    category : str                 semantics of the labels (also the manifest's category)
    split : "hash" or "train"      :func:`hash_split` (3:1 train:test), or all "train"
    shapes_per_shard : int
    feature_dtype : "float32" or "float16"
    progress : callable, optional  called as ``progress(shape_id, error_or_None)`` per shape

    Returns
    -------
    manifest : dict
    skipped : list of (shape_id, reason)   shapes that could not be converted; the others
                                           are written
    """
    if split not in SPLIT_RULES:
        raise InputError("split", f"must be one of {', '.join(SPLIT_RULES)}, got {split!r}")
    semantics = load_semantics(category)
    ids = find_shapes(input_dir)
    params = {"importer": "dsgnet", "category": category, "split": split}
    writer = ShardWriter(out_dir, category=category, semantics=category, label_set=semantics,
                         max_children=MAX_CHILDREN, template_sha256=get_template().sha256,
                         stage_params={"import": params}, shapes_per_shard=shapes_per_shard,
                         feature_dtype=feature_dtype)  # fmt: skip
    skipped, splits = [], {}
    with writer:
        for sid in ids:
            try:
                writer.add(read_shape(input_dir, sid, semantics))
                splits[sid] = hash_split(sid) if split == "hash" else "train"
                error = None
            except InputError as exc:
                error = str(exc)
                skipped.append((sid, error))
            if progress is not None:
                progress(sid, error)
        if not splits:
            raise InputError(input_dir, f"no shape could be converted (first: {skipped[0][1]})")
        manifest = writer.close(splits)
    return manifest, skipped
