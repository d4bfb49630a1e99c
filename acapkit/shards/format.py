"""The shard set's format: layout constants, :class:`ShapeRecord` and the checks of records and manifests.

A shard set is ``manifest.json`` plus HDF5 files (``docs/formats.md``). This module says what
may go in: :func:`check_record` validates one shape before it is written, and
:func:`check_manifest` decides whether a manifest is one this version reads.
"""

import json
import os
import re
from dataclasses import dataclass, field

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry.template import N_VERTICES
from acapkit.io.atomic import read_json
from acapkit.parts.semantics import parse_semantics

FORMAT = "acapkit-shards"
FORMAT_VERSION = "1.0"
MANIFEST = "manifest.json"
SPLITS = ("train", "val", "test")
FEATURE_DTYPES = ("float32", "float16")
#: Chunk filters: "none" (default: fastest reads) or "gzip" (byte shuffle + deflate level 1,
#: 7-30% smaller, several times slower to read; docs/benchmarks.md). LZF is not offered: its
#: compressor leaves its hash table uninitialised, so equal input can give unequal bytes.
COMPRESSIONS = ("none", "gzip")
CHANNELS = ("K01", "K02", "K12", "S00", "S01", "S02", "S11", "S12", "S22")


def _h5py():
    try:
        import h5py
    except ImportError:  # pragma: no cover - h5py is a dependency
        raise InputError("h5py", "is needed for shards: pip install 'h5py>=3.8'") from None
    return h5py


@dataclass
class ShapeRecord:
    """One preprocessed shape (P leaf parts, N nodes).

    Attributes
    ----------
    shape_id : str
    tree : dict                      StructureNet JSON of the shape, nodes in DFS pre-order
    boxes : (N, 12) float            one StructureNet box per node, DFS pre-order
    leaf_nodes : (P,) int            the DFS index of each leaf part
    labels : list of str             (P,) full labels of the leaves, 'chair/chair_base/leg'
    semantic_ids : (P,) int
    features : (P, 5402, 9) float    ACAP features (read back as float32)
    centers : (P, 3) float           part centres (vertex mean of the registered part)
    vertices : (P, 5402, 3) float    registered template vertices (read back as float32)
    registration : list of dict      (P,) the registration report of each leaf
    meta : dict                      free JSON metadata
    """

    shape_id: str
    tree: dict
    boxes: np.ndarray
    leaf_nodes: np.ndarray
    labels: list
    semantic_ids: np.ndarray
    features: np.ndarray
    centers: np.ndarray
    vertices: np.ndarray
    registration: list
    meta: dict = field(default_factory=dict)

    @property
    def n_parts(self):
        return len(self.leaf_nodes)

    @property
    def n_nodes(self):
        return len(self.boxes)


# -- JSON ------------------------------------------------------------------------------


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def to_json(value):
    """Compact, deterministic JSON text (numpy scalars and arrays become numbers and lists)."""
    return json.dumps(value, separators=(",", ":"), default=_json_default, ensure_ascii=False)


def tree_leaves(tree):
    """DFS pre-order walk of a StructureNet JSON tree.

    Returns
    -------
    n_nodes : int
    leaves : list of (dfs_index, full_label)
    """
    count, leaves = 0, []
    stack = [(tree, "")]
    while stack:
        node, parent = stack.pop()
        if not isinstance(node, dict):
            raise InputError("tree", f"a node must be a JSON object, got {type(node).__name__}")
        path = f"{parent}/{node.get('label')}" if parent else str(node.get("label"))
        children = node.get("children") or []
        if not children:
            leaves.append((count, path))
        count += 1
        stack.extend((child, path) for child in reversed(children))
    return count, leaves


# -- records ------------------------------------------------------------------------------


def check_record(rec, feature_dtype="float32"):
    """Validate a record and return a copy with the stored dtypes.

    Features are cast to ``feature_dtype``, vertices to float32, centres and boxes stay
    float64, indices become int32.

    Raises
    ------
    InputError
      Named by the shape id: wrong array shapes, non-finite numbers, leaves that are not
      the tree's leaves in DFS order, labels that differ from the tree's, or metadata that
      is not JSON.
    """
    sid = rec.shape_id
    if not isinstance(sid, str) or not sid:
        raise InputError("shape_id", f"must be a non-empty string, got {sid!r}")
    source = f"shape {sid}"
    features = _array(rec.features, source, "features", np.float64)
    P = len(features)
    _expect(features.shape, (P, N_VERTICES, 9), source, "features")
    if P == 0:
        raise InputError(source, "has no parts")
    vertices = _array(rec.vertices, source, "vertices", np.float64)
    _expect(vertices.shape, (P, N_VERTICES, 3), source, "vertices")
    centers = _array(rec.centers, source, "centers", np.float64)
    _expect(centers.shape, (P, 3), source, "centers")
    boxes = _array(rec.boxes, source, "boxes", np.float64)
    _expect(boxes.shape, (len(boxes), 12), source, "boxes")
    leaf_nodes = np.asarray(rec.leaf_nodes)
    semantic_ids = np.asarray(rec.semantic_ids)
    for name, values in (("leaf_nodes", leaf_nodes), ("semantic_ids", semantic_ids)):
        if values.shape != (P,) or (P and values.dtype.kind not in "iu"):
            raise InputError(source, f"{name} must be {P} integers, got {values.dtype} {values.shape}")
    labels = list(rec.labels)
    if len(labels) != P or not all(isinstance(x, str) for x in labels):
        raise InputError(source, f"labels must be {P} strings")
    registration = list(rec.registration)
    if len(registration) != P or not all(isinstance(x, dict) for x in registration):
        raise InputError(source, f"registration must be {P} dicts (one report per leaf)")
    if not isinstance(rec.tree, dict):
        raise InputError(source, f"tree must be a dict (StructureNet JSON), got {type(rec.tree).__name__}")
    if not isinstance(rec.meta, dict):
        raise InputError(source, f"meta must be a dict, got {type(rec.meta).__name__}")
    n_nodes, leaves = tree_leaves(rec.tree)
    if n_nodes != len(boxes):
        raise InputError(source, f"the tree has {n_nodes} nodes but there are {len(boxes)} boxes")
    if [k for k, _ in leaves] != leaf_nodes.tolist():
        raise InputError(source, f"leaf_nodes {leaf_nodes.tolist()} are not the tree's leaves in DFS order "
                                 f"{[k for k, _ in leaves]}")  # fmt: skip
    wrong = [(a, b) for (_, a), b in zip(leaves, labels) if a != b]
    if wrong:
        raise InputError(source, f"label {wrong[0][1]!r} differs from the tree's full label {wrong[0][0]!r}")
    try:
        texts = (to_json(rec.tree), to_json(rec.meta), [to_json(r) for r in registration])
    except (TypeError, ValueError) as exc:
        raise InputError(source, f"tree, meta and registration must be JSON-serialisable ({exc})") from None
    del texts
    return ShapeRecord(
        shape_id=sid,
        tree=rec.tree,
        boxes=boxes,
        leaf_nodes=leaf_nodes.astype(np.int32),
        labels=labels,
        semantic_ids=semantic_ids.astype(np.int32),
        features=features.astype(feature_dtype),
        centers=centers,
        vertices=vertices.astype(np.float32),
        registration=registration,
        meta=rec.meta,
    )


def _array(value, source, name, dtype):
    try:
        array = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError):
        raise InputError(source, f"{name} is not a numeric array") from None
    if not np.isfinite(array).all():
        raise InputError(source, f"{name} hold NaN or infinite values")
    return array


def _expect(shape, expected, source, name):
    if shape != expected:
        want = "(" + ", ".join(str(x) for x in expected) + ")"
        raise InputError(source, f"{name} must have shape {want}, got {shape}")


# -- manifests -------------------------------------------------------------------------


def is_manifest(path):
    """True when ``path`` is a readable shard set manifest (of any version)."""
    try:
        return read_json(path).get("format") == FORMAT
    except (InputError, AttributeError):
        return False


def check_manifest(manifest, source, expect_template_sha256=None):
    """Raise :class:`InputError` unless ``manifest`` is one this reader can read."""
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise InputError(source, f"not an {FORMAT} manifest")
    version = str(manifest.get("format_version", ""))
    major = version.split(".")[0]
    ours = int(FORMAT_VERSION.split(".")[0])
    if not major.isdigit():
        raise InputError(source, f"format version {version!r} is not MAJOR.MINOR")
    if int(major) > ours:
        raise InputError(source, f"format version {version} is newer than this reader ({ours}.x): "
                                 "upgrade acapkit to read it")  # fmt: skip
    if int(major) < ours:
        raise InputError(source, f"format version {version} is older than this reader ({ours}.x) supports")
    missing = [k for k in ("template_sha256", "shards", "split", "feature_dtype") if k not in manifest]
    if missing:
        raise InputError(source, f"lacks {', '.join(missing)}")
    _check_manifest_fields(manifest, source)
    if expect_template_sha256 is not None and manifest["template_sha256"] != expect_template_sha256:
        raise InputError(source, f"template sha256 {manifest['template_sha256'][:12]}... differs from the expected "
                                 f"{str(expect_template_sha256)[:12]}...: the features are relative to another "
                                 "template mesh")  # fmt: skip


_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def _check_manifest_fields(manifest, source):
    """Raise InputError for a manifest field of the wrong type, or a shard file outside the folder."""
    if not isinstance(manifest["template_sha256"], str):
        raise InputError(source, "template_sha256 must be a string")
    if manifest["feature_dtype"] not in FEATURE_DTYPES:
        raise InputError(source, f"feature_dtype must be one of {', '.join(FEATURE_DTYPES)}, "
                                 f"got {manifest['feature_dtype']!r}")  # fmt: skip
    split = manifest["split"]
    if not isinstance(split, dict) or not all(v in SPLITS for v in split.values()):
        raise InputError(source, f"split must map shape ids to one of {', '.join(SPLITS)}")
    if "label_set" in manifest:  # optional (sets written before it name a shipped set)
        try:
            parse_semantics(manifest["label_set"] if isinstance(manifest["label_set"], str) else "", "label_set")
        except InputError as exc:
            raise InputError(source, f"label_set is not a semantics file's text ({exc.source}: {exc.reason})") from None
    max_children = manifest.get("max_children", 1)
    if isinstance(max_children, bool) or not isinstance(max_children, int) or max_children < 1:
        raise InputError(source, f"max_children must be a positive integer, got {max_children!r}")
    if not isinstance(manifest["shards"], list):
        raise InputError(source, "shards must be a list")
    for k, entry in enumerate(manifest["shards"]):
        where = f"shards[{k}]"
        if not isinstance(entry, dict):
            raise InputError(source, f"{where} must be an object")
        name = entry.get("file")
        if not isinstance(name, str) or not name.endswith(".h5") or name.startswith(".") \
                or os.path.basename(name) != name or "\\" in name:  # fmt: skip
            raise InputError(source, f"{where}: file {name!r} is not a shard file name in the shard folder")
        if not isinstance(entry.get("sha256"), str) or not _SHA256.match(entry["sha256"]):
            raise InputError(source, f"{where} ({name}): sha256 must be 64 hex digits")
        for key in ("bytes", "shapes", "parts", "nodes"):
            value = entry.get(key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise InputError(source, f"{where} ({name}): {key} must be a count, got {value!r}")
        ids = entry.get("shape_ids")
        if not isinstance(ids, list) or not all(isinstance(x, str) for x in ids) or len(ids) != entry["shapes"]:
            raise InputError(source, f"{where} ({name}): shape_ids must be {entry['shapes']} strings")
        missing = [x for x in ids if x not in split]
        if missing:
            raise InputError(source, f"{where} ({name}): shape {missing[0]} has no split")
