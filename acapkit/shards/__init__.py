"""HDF5 shards: the preprocessed shapes DSG-Net trains on, with a manifest.

A shard set is a folder holding ``manifest.json`` and a few HDF5 files of at most
``shapes_per_shard`` shapes and, optionally, about ``shard_bytes`` bytes each
(``shard-00000-<sha8>.h5``; the suffix is the start of the file's sha256, so a rewrite
never overwrites a file the old manifest lists). Per
shape a shard holds its id, its StructureNet tree JSON, its node boxes and, per leaf
part, the ACAP feature ``(5402, 9)``, the part centre, the registered template vertices
and the registration report. Arrays of all shapes of a shard are concatenated with
offset tables, so one shape is a few slices: O(1) random access. See ``docs/formats.md``.

- :class:`ShapeRecord`: one shape, as written and as read.
- :class:`ShardWriter`: buffers records (spilling to disk beyond a memory budget) and
  writes the shards sorted by shape id, then the manifest; byte-identical output for
  identical input; atomic (temporary names, renames, the manifest last).
- :func:`open_shards` -> :class:`ShardSet`: the reader (no torch). Files open lazily,
  read-only, and are reopened after a fork, so DataLoader workers can share one set.
- :func:`summarize`: counts, label histogram, feature ranges, registration error
  percentiles (``acapkit inspect``).
"""

import contextlib
import errno
import functools
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry.template import N_VERTICES
from acapkit.io.atomic import read_json, write_atomic
from acapkit.version import __version__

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
#: Registration report keys whose distribution :func:`summarize` reports.
ERROR_KEYS = ("chamfer_mean", "hausdorff", "decode_error", "acap_roundtrip_mean", "acap_roundtrip_max")
_SHARD_NAME = re.compile(r"^shard-\d{5}-[0-9a-f]{8}\.h5$")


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


# -- JSON ---------------------------------------------------------------------------------


class WriteError(InputError):
    """A file could not be written (a full disk, a read-only folder, a quota).

    Nothing is wrong with the input: what was written before is kept, and the same run
    goes on from there once there is room. Picklable, so it crosses process pools.
    """

    def __reduce__(self):
        return type(self), (self.source, self.reason)


def write_output(path, write, mode="w"):
    """:func:`acapkit.io.atomic.write_atomic`, failing with a :class:`WriteError` naming ``path``."""
    try:
        write_atomic(path, write, mode=mode)
    except OSError as exc:
        raise WriteError(path, f"cannot write ({exc.strerror or exc})") from None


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


# -- writing ------------------------------------------------------------------------------


class ShardWriter:
    """Collect shape records and write them as a shard set.

    Parameters
    ----------
    out_dir : str              the shard folder (created; an existing set in it is
                               replaced only once the new one is complete)
    category : str             e.g. "Chair"
    semantics : str            name of the label set the semantic ids refer to
    template_sha256 : str      ``get_template().sha256`` of the template the features use
    stage_params : dict        JSON parameters of the stages that made the records
    shapes_per_shard : int     at most this many shapes per file
    shard_bytes : int or None  a file also ends before a shape that would take its part
                               arrays (features and vertices, uncompressed) past this;
                               each file holds at least one shape
    feature_dtype : "float32" or "float16"
    compression : "none" or "gzip"   filter of the per-part chunks (:data:`COMPRESSIONS`)
    buffer_bytes : int         records beyond this many bytes are spilled to a staging
                               folder inside ``out_dir`` until :meth:`close`

    Use ``with ShardWriter(...) as w:``; leaving the block without :meth:`close` (an
    error) discards what was buffered and leaves the folder as it was.
    """

    def __init__(self, out_dir, *, category, semantics, template_sha256, stage_params, shapes_per_shard=256,
                 feature_dtype="float32", compression="none", buffer_bytes=1 << 30, shard_bytes=None):  # fmt: skip
        self.out_dir = os.fspath(out_dir)
        if feature_dtype not in FEATURE_DTYPES:
            raise InputError("feature_dtype", f"must be one of {', '.join(FEATURE_DTYPES)}, got {feature_dtype!r}")
        if compression not in COMPRESSIONS:
            raise InputError("compression", f"must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
        if int(shapes_per_shard) < 1:
            raise InputError("shapes_per_shard", f"must be at least 1, got {shapes_per_shard}")
        if shard_bytes is not None and not shard_bytes > 0:
            raise InputError("shard_bytes", f"must be positive, got {shard_bytes}")
        try:
            to_json(stage_params)
        except (TypeError, ValueError) as exc:
            raise InputError("stage_params", f"must be JSON-serialisable ({exc})") from None
        self.header = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "template_sha256": str(template_sha256),
            "category": str(category),
            "semantics": str(semantics),
            "feature_dtype": feature_dtype,
            "compression": compression,
        }
        self.stage_params = stage_params
        self.shapes_per_shard = int(shapes_per_shard)
        self.shard_bytes = shard_bytes
        self.buffer_bytes = int(buffer_bytes)
        self._records = {}  # shape_id -> ShapeRecord, or the path of its spilled copy
        self._counts = {}  # shape_id -> (parts, nodes)
        self._held = 0
        self._staging = None
        self._closed = False
        _prepare_folder(self.out_dir)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if not self._closed:
            self.abort()

    def __len__(self):
        return len(self._records)

    def add(self, rec):
        """Buffer one shape (any order). Raises :class:`InputError` for a bad record or a
        shape id added twice."""
        if self._closed:
            raise InputError(self.out_dir, "the writer is closed")
        rec = check_record(rec, self.header["feature_dtype"])
        if rec.shape_id in self._records:
            raise InputError(f"shape {rec.shape_id}", "added twice")
        self._records[rec.shape_id] = rec
        self._counts[rec.shape_id] = (rec.n_parts, rec.n_nodes)
        self._held += rec.features.nbytes + rec.vertices.nbytes
        if self._held > self.buffer_bytes:
            self._spill()

    def _spill(self):
        try:
            if self._staging is None:
                self._staging = tempfile.mkdtemp(prefix=".staging-", dir=self.out_dir)
            for sid, rec in self._records.items():
                if isinstance(rec, ShapeRecord):
                    path = os.path.join(self._staging, f"{len(os.listdir(self._staging)):08d}.npz")
                    _save_spill(path, rec)
                    self._records[sid] = path
        except OSError as exc:
            raise WriteError(self.out_dir, f"cannot spill buffered records to disk ({exc.strerror or exc})") from None
        self._held = 0

    def close(self, splits):
        """Write the shards and the manifest; return the manifest (a dict).

        Parameters
        ----------
        splits : dict          shape_id -> "train", "val" or "test", for every added shape

        Raises
        ------
        InputError
          A shape without a split or with an unknown one.
        WriteError
          A write that fails (a full disk, a read-only folder): the message names the
          folder and the reason; the folder then holds what it held before, and the
          writer keeps its records, so ``close`` can be called again once there is room.
        """
        if self._closed:
            raise InputError(self.out_dir, "the writer is closed")
        ids = sorted(self._records)
        split = {}
        for sid in ids:
            value = splits.get(sid) if splits is not None else None
            if value not in SPLITS:
                raise InputError(f"shape {sid}", f"split must be one of {', '.join(SPLITS)}, got {value!r}")
            split[sid] = value
        temps, placed = [], []
        old = _previous_files(self.out_dir)
        try:
            entries = []
            part_bytes = part_nbytes(self.header["feature_dtype"])
            sizes = [self._counts[sid][0] * part_bytes for sid in ids]
            for k, chunk in enumerate(cut_shards(ids, sizes, self.shapes_per_shard, self.shard_bytes)):
                tmp = os.path.join(self.out_dir, f".shard-{k:05d}.h5.tmp.{os.getpid()}")
                temps.append(tmp)
                records = (self._load(sid) for sid in chunk)
                totals = np.sum([self._counts[sid] for sid in chunk], axis=0)
                reserve(tmp, int(totals[0]) * part_bytes + (1 << 20) * (1 + int(totals[0]) // 256))
                parts, nodes = write_shard(tmp, records, {**self.header, "shard_index": k}, totals)
                digest = sha256_file(tmp)
                entries.append({"file": f"shard-{k:05d}-{digest[:8]}.h5", "sha256": digest,
                                "bytes": os.path.getsize(tmp), "shapes": len(chunk), "parts": parts,
                                "nodes": nodes, "shape_ids": chunk})  # fmt: skip
            manifest = self._manifest(entries, split)
            for tmp, shard in zip(temps, entries):
                os.replace(tmp, os.path.join(self.out_dir, shard["file"]))
                placed.append(shard["file"])
            text = json.dumps(manifest, indent=1, ensure_ascii=False) + "\n"
            write_atomic(os.path.join(self.out_dir, MANIFEST), lambda fh: fh.write(text))
        except OSError as exc:
            # the old manifest still stands: take back the new shards it does not list
            for name in set(placed) - old:
                with contextlib.suppress(OSError):
                    os.remove(os.path.join(self.out_dir, name))
            raise WriteError(self.out_dir, f"cannot write shards ({exc.strerror or exc}); "
                                           "the folder keeps what it held before") from None  # fmt: skip
        finally:
            for tmp in temps:
                if os.path.exists(tmp):
                    os.remove(tmp)
        self.abort()
        current = {s["file"] for s in entries}
        for name in old - current:
            try:
                os.remove(os.path.join(self.out_dir, name))
            except OSError:
                pass
        return manifest

    def abort(self):
        """Discard everything buffered (the staging folder too); the shard folder is left as it was."""
        self._closed = True
        self._records = {}
        if self._staging is not None:
            shutil.rmtree(self._staging, ignore_errors=True)
            self._staging = None

    def _load(self, sid):
        rec = self._records[sid]
        return _load_spill(rec) if isinstance(rec, str) else rec

    def _manifest(self, shards, split):
        counts = Counter(split.values())
        return {
            **self.header,
            "writer": f"acapkit {__version__}",
            "feature_channels": list(CHANNELS),
            "template_vertices": N_VERTICES,
            "shapes": sum(s["shapes"] for s in shards),
            "parts": sum(s["parts"] for s in shards),
            "nodes": sum(s["nodes"] for s in shards),
            "split_counts": {name: counts.get(name, 0) for name in SPLITS},
            "stage_params": self.stage_params,
            "shards": shards,
            "split": split,
        }


def part_nbytes(feature_dtype="float32"):
    """Bytes of one part's arrays in a shard: its feature and its vertices (float32)."""
    return N_VERTICES * (len(CHANNELS) * np.dtype(feature_dtype).itemsize + 3 * 4)


def reserve(path, nbytes):
    """Raise OSError now if ``nbytes`` do not fit at ``path`` (a full disk, a quota).

    HDF5 that runs out of space mid-file leaves a handle that crashes the interpreter
    later (a segmentation fault at exit, seen on a full tmpfs), so a shard's room is
    allocated (``posix_fallocate``) and released just before it is written; a file
    system that cannot allocate ahead is not checked. The file is removed either way.
    """
    fd = os.open(path, os.O_CREAT | os.O_WRONLY | os.O_TRUNC, 0o644)
    try:
        os.posix_fallocate(fd, 0, max(int(nbytes), 1))
    except OSError as exc:
        if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
            raise
    except AttributeError:  # no posix_fallocate (not Linux)
        pass
    finally:
        os.close(fd)
        os.remove(path)


def cut_shards(ids, sizes, max_shapes, max_bytes=None):
    """Cut sorted shape ids into consecutive runs, one per shard file.

    Parameters
    ----------
    ids : list of str          sorted
    sizes : list of int        bytes of each shape
    max_shapes : int           a run ends at this many shapes,
    max_bytes : int or None    or before a shape that would take it past this many bytes

    Returns
    -------
    list of list of str        every run holds at least one shape
    """
    runs, run, held = [], [], 0
    for sid, size in zip(ids, sizes):
        if run and (len(run) == max_shapes or (max_bytes is not None and held + size > max_bytes)):
            runs.append(run)
            run, held = [], 0
        run.append(sid)
        held += size
    return runs + [run] if run else runs


def _prepare_folder(out_dir):
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise InputError(out_dir, f"cannot create the shard folder ({exc.strerror or exc})") from None
    if not os.access(out_dir, os.W_OK | os.X_OK):
        raise InputError(out_dir, "the shard folder is not writable")
    path = os.path.join(out_dir, MANIFEST)
    if os.path.lexists(path) and not is_manifest(path):
        raise InputError(path, "is not an acapkit shard manifest: not replacing it (choose another folder)")


def _previous_files(out_dir):
    """Shard files the folder's current manifest lists (to delete once replaced)."""
    try:
        manifest = read_json(os.path.join(out_dir, MANIFEST))
        return {s["file"] for s in manifest.get("shards", []) if _SHARD_NAME.match(str(s.get("file", "")))}
    except (InputError, AttributeError, TypeError, KeyError):
        return set()


_SPILL_ARRAYS = ("boxes", "leaf_nodes", "semantic_ids", "features", "centers", "vertices")


def _save_spill(path, rec):
    text = to_json({"shape_id": rec.shape_id, "tree": rec.tree, "labels": rec.labels,
                    "registration": rec.registration, "meta": rec.meta})  # fmt: skip
    arrays = {name: getattr(rec, name) for name in _SPILL_ARRAYS}
    write_atomic(path, lambda fh: np.savez(fh, json=np.array(text), **arrays), mode="wb")


def _load_spill(path):
    with np.load(path, allow_pickle=False) as data:
        values = json.loads(str(data["json"]))
        values.update({name: data[name] for name in _SPILL_ARRAYS})
    return ShapeRecord(**values)


def write_shard(path, records, header, totals=None):
    """Write one shard file from records sorted by shape id (checked with :func:`check_record`).

    Parameters
    ----------
    path : str
    records : iterable of ShapeRecord     features already in the stored dtype
    header : dict                         written as file attributes; its ``feature_dtype``
                                          and ``compression`` set the big datasets
    totals : (int, int), optional         parts and nodes of all records: given, the
                                          records are streamed (one in memory at a time)

    Returns
    -------
    parts, nodes : int
    """
    h5py = _h5py()
    if totals is None:
        records = list(records)
        totals = (sum(r.n_parts for r in records), sum(r.n_nodes for r in records))
    P, N = (int(x) for x in totals)
    filters = {"gzip": {"compression": "gzip", "compression_opts": 1, "shuffle": True}, "none": {}}
    filters = filters[header.get("compression", "none")]
    text = h5py.string_dtype("utf-8")
    fixed = dict(track_times=False)
    small = {k: [] for k in ("shape_id", "n_parts", "n_nodes", "json", "boxes", "centers", "leaf_node",
                             "semantic_id", "label")}  # fmt: skip
    with h5py.File(path, "w", libver="earliest") as f:
        for key, value in header.items():
            f.attrs[key] = value
        features = f.create_dataset("features", shape=(P, N_VERTICES, 9), dtype=header.get("feature_dtype", "float32"),
                                    chunks=(1, N_VERTICES, 9), **fixed, **filters)  # fmt: skip
        vertices = f.create_dataset("vertices", shape=(P, N_VERTICES, 3), dtype=np.float32,
                                    chunks=(1, N_VERTICES, 3), **fixed, **filters)  # fmt: skip
        lo = 0
        for r in records:
            if lo + r.n_parts > P:
                raise ValueError(f"records hold more than the {P} parts announced")
            features[lo : lo + r.n_parts] = r.features
            vertices[lo : lo + r.n_parts] = r.vertices
            lo += r.n_parts
            for key, value in (("shape_id", [r.shape_id]), ("n_parts", [r.n_parts]), ("n_nodes", [r.n_nodes]),
                               ("boxes", r.boxes), ("centers", r.centers), ("leaf_node", r.leaf_nodes),
                               ("semantic_id", r.semantic_ids), ("label", r.labels)):  # fmt: skip
                small[key].extend(value)
            small["json"].append(to_json({"tree": r.tree, "registration": r.registration, "meta": r.meta}).encode())
        if lo != P or len(small["boxes"]) != N:
            raise ValueError(f"records hold {lo} parts and {len(small['boxes'])} nodes, not the {P} and {N} announced")

        def put(name, values, dtype):
            f.create_dataset(name, data=np.asarray(values, dtype=dtype), **fixed)

        def offsets(counts):
            return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)

        put("shape_id", np.array(small["shape_id"], dtype=object), text)
        put("part_offset", offsets(small["n_parts"]), np.int64)
        put("node_offset", offsets(small["n_nodes"]), np.int64)
        put("json_offset", offsets([len(t) for t in small["json"]]), np.int64)
        put("shape_json", np.frombuffer(b"".join(small["json"]), dtype=np.uint8), np.uint8)
        put("boxes", np.reshape(small["boxes"], (-1, 12)), np.float64)
        put("centers", np.reshape(small["centers"], (-1, 3)), np.float64)
        put("leaf_node", small["leaf_node"], np.int32)
        put("semantic_id", small["semantic_id"], np.int32)
        put("label", np.array(small["label"], dtype=object), text)
    return P, N


def mismatch(path, entry):
    """Why a shard file is not the one its manifest entry describes, or None.

    A size other than ``entry["bytes"]`` is reported without reading the file;
    otherwise its sha256 is compared with ``entry["sha256"]``.

    Returns
    -------
    None, ``"sha256 mismatch (N bytes, manifest says M)"`` or ``"sha256 mismatch"``
    """
    size = os.path.getsize(path)
    if size != entry["bytes"]:
        return f"sha256 mismatch ({size} bytes, manifest says {entry['bytes']})"
    return None if sha256_file(path) == entry["sha256"] else "sha256 mismatch"


def is_manifest(path):
    """True when ``path`` is a readable shard set manifest (of any version)."""
    try:
        return read_json(path).get("format") == FORMAT
    except (InputError, AttributeError):
        return False


def sha256_file(path, block=1 << 20):
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(block), b""):
            h.update(chunk)
    return h.hexdigest()


# -- reading ------------------------------------------------------------------------------


def open_shards(path, expect_template_sha256=None, verify=True):
    """Open a shard set (the folder, or its ``manifest.json``) for reading.

    Parameters
    ----------
    path : str
    expect_template_sha256 : str, optional
      Refuse a set whose features are relative to another template
      (``get_template().sha256`` for ours).
    verify : bool
      Check each shard's size and sha256 against the manifest when it is first opened
      (once per set and process, inherited by forked and spawned workers; about 1 s per
      GB, docs/reliability.md); a damaged shard raises :class:`InputError` naming it.

    Returns
    -------
    ShardSet

    Raises
    ------
    InputError
      No manifest, malformed manifest, another format, a newer major format version, or a
      template hash other than the expected one.
    """
    path = os.fspath(path)
    folder = os.path.dirname(path) if os.path.basename(path) == MANIFEST else path
    manifest_path = os.path.join(folder, MANIFEST)
    if not os.path.isdir(folder):
        raise InputError(path, "not a folder" if os.path.exists(folder) else "no such folder")
    if not os.path.isfile(manifest_path):
        raise InputError(path, f"no {MANIFEST}: not a shard folder (or its writing never finished)")
    manifest = read_json(manifest_path)
    check_manifest(manifest, manifest_path, expect_template_sha256)
    return ShardSet(folder, manifest, verify=verify)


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


def remove_set(folder):
    """Remove a shard set this toolkit wrote: ``manifest.json`` first (so nothing trusts a
    half-removed set), then the shard files it listed. Returns the names removed."""
    path = os.path.join(folder, MANIFEST)
    if not os.path.isfile(path):
        return []
    names = sorted(_previous_files(folder))
    os.remove(path)
    for name in names:
        with contextlib.suppress(FileNotFoundError):
            os.remove(os.path.join(folder, name))
    return [MANIFEST, *names]


@functools.cache
def _half_table():
    return np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16).astype(np.float32)


def half_to_single(values):
    """float16 -> float32 by table lookup (exact; faster than ``astype`` here)."""
    return np.take(_half_table(), np.ascontiguousarray(values).view(np.uint16))


class _Shard:
    """One open shard file, with its small per-part and per-node tables held in memory
    (offsets, boxes, centres, leaf indices, semantic ids, labels: about 0.3 KB per part),
    so a shape costs one read of each large array and of its JSON strings."""

    def __init__(self, h5file):
        self.file = h5file
        self.d = {name: h5file[name] for name in h5file}
        self.part_offset = self.d["part_offset"][...]
        self.node_offset = self.d["node_offset"][...]
        self.boxes = self.d["boxes"][...]
        self.centers = self.d["centers"][...]
        self.leaf_node = self.d["leaf_node"][...]
        self.semantic_id = self.d["semantic_id"][...]
        self.label = [x.decode("utf-8") for x in self.d["label"][...]]
        self.json_offset = self.d["json_offset"][...]

    def shape_json(self, i):
        """The parsed ``{"tree", "registration", "meta"}`` of row ``i``."""
        return json.loads(self.d["shape_json"][self.json_offset[i] : self.json_offset[i + 1]].tobytes())

    def all_json(self):
        """``shape_json`` of every row (one read)."""
        blob = self.d["shape_json"][...].tobytes()
        return [json.loads(blob[a:b]) for a, b in zip(self.json_offset[:-1], self.json_offset[1:])]


class ShardSet:
    """Read access to a shard set (see :func:`open_shards`).

    ``len(ds)``, ``ds.ids`` (sorted), ``ds.get(shape_id)``, ``ds[i]`` (int: the i-th id;
    str: by id), ``iter(ds)`` (records in id order), ``ds.split("train")`` (ids),
    ``ds.manifest``. Safe to share with DataLoader worker processes: files open lazily,
    read-only, and each process opens its own.
    """

    def __init__(self, folder, manifest, verify=True):
        self.folder = folder
        self.manifest = manifest
        self.verify_on_open = bool(verify)
        self._verified = set()  # shards whose bytes matched the manifest (in this process or its parent)
        self.ids = []
        self._where = {}
        for k, shard in enumerate(manifest["shards"]):
            for i, sid in enumerate(shard["shape_ids"]):
                self._where[sid] = (k, i)
                self.ids.append(sid)
        if self.ids != sorted(self._where):
            raise InputError(os.path.join(folder, MANIFEST), "shape ids are not unique and sorted across shards")
        self._open = {}
        self._pid = os.getpid()

    # properties of the set
    @property
    def template_sha256(self):
        return self.manifest["template_sha256"]

    @property
    def category(self):
        return self.manifest.get("category")

    @property
    def semantics(self):
        return self.manifest.get("semantics")

    def __len__(self):
        return len(self.ids)

    def __contains__(self, shape_id):
        return shape_id in self._where

    def __iter__(self):
        for sid in self.ids:
            yield self.get(sid)

    def __getitem__(self, key):
        if isinstance(key, str):
            return self.get(key)
        return self.get(self.ids[key])

    def split(self, name):
        """Ids of one split ("train", "val", "test"), sorted."""
        if name not in SPLITS:
            raise InputError("split", f"must be one of {', '.join(SPLITS)}, got {name!r}")
        split = self.manifest["split"]
        return [sid for sid in self.ids if split.get(sid) == name]

    def locate(self, shape_id):
        """``(shard index, row)`` of a shape."""
        try:
            return self._where[shape_id]
        except KeyError:
            raise InputError(f"shape {shape_id}", f"not in {self.folder}") from None

    def shard_path(self, k):
        return os.path.join(self.folder, self.manifest["shards"][k]["file"])

    # reading
    def _shard(self, k):
        if os.getpid() != self._pid:  # forked: handles of the parent are not ours to use
            self._drop()
            self._pid = os.getpid()
        shard = self._open.get(k)
        if shard is None:
            path = self.shard_path(k)
            if not os.path.isfile(path):
                raise InputError(path, f"no such file (listed in {MANIFEST})")
            if self.verify_on_open and k not in self._verified:
                self._check_bytes(k, path)
            h5py = _h5py()
            try:
                h5file = h5py.File(path, "r")
                shard = _Shard(h5file)
            except (OSError, KeyError) as exc:
                raise InputError(path, f"not a readable shard ({exc}); `acapkit inspect` verifies checksums") from None
            if h5file.attrs.get("template_sha256") != self.template_sha256:
                h5file.close()
                raise InputError(path, "belongs to another shard set (its template hash differs from the manifest's)")
            self._open[k] = shard
        return shard

    def _check_bytes(self, k, path):
        """Raise InputError naming the shard unless its size and sha256 are the manifest's."""
        try:
            why = mismatch(path, self.manifest["shards"][k])
        except OSError as exc:
            raise InputError(path, f"cannot read ({exc.strerror or exc})") from None
        if why:
            raise InputError(path, f"damaged: {why}, not the file {MANIFEST} lists; restore it or preprocess again")
        self._verified.add(k)

    def get(self, shape_id, features=True, vertices=True, feature_dtype="float32"):
        """Read one shape: a few slices of one shard, whatever the set's size.

        Parameters
        ----------
        shape_id : str
        features, vertices : bool    False leaves that field None (faster)
        feature_dtype : "float32" or None
          None returns the features in the stored dtype (float16 sets: half the memory,
          and no conversion on the CPU; about 100 us per part saved).

        Returns
        -------
        ShapeRecord
          features float32 ``(P, 5402, 9)``, vertices float32 ``(P, 5402, 3)``, centers
          and boxes float64, leaf_nodes and semantic_ids int32.
        """
        k, i = self.locate(shape_id)
        shard = self._shard(k)
        try:
            return self._read(shard, i, shape_id, features, vertices, feature_dtype)
        except OSError as exc:
            raise InputError(self.shard_path(k), f"cannot read shape {shape_id} ({exc}); "
                                                 "`acapkit inspect` verifies checksums") from None  # fmt: skip

    def _read(self, shard, i, shape_id, features, vertices, feature_dtype):
        d = shard.d
        lo, hi = int(shard.part_offset[i]), int(shard.part_offset[i + 1])
        nlo, nhi = int(shard.node_offset[i]), int(shard.node_offset[i + 1])
        f = d["features"][lo:hi] if features else None
        if f is not None and feature_dtype is not None and f.dtype != feature_dtype:
            f = half_to_single(f) if f.dtype == np.float16 and feature_dtype == "float32" else f.astype(feature_dtype)
        texts = shard.shape_json(i)
        return ShapeRecord(
            shape_id=shape_id,
            tree=texts["tree"],
            boxes=shard.boxes[nlo:nhi].copy(),
            leaf_nodes=shard.leaf_node[lo:hi].copy(),
            labels=shard.label[lo:hi],
            semantic_ids=shard.semantic_id[lo:hi].copy(),
            features=f,
            centers=shard.centers[lo:hi].copy(),
            vertices=d["vertices"][lo:hi] if vertices else None,
            registration=texts["registration"],
            meta=texts["meta"],
        )

    def verify(self):
        """Check every shard file against the manifest's sha256 and size.

        Returns
        -------
        problems : list of (file, reason)     empty when all match
        """
        problems = []
        for k, shard in enumerate(self.manifest["shards"]):
            path = self.shard_path(k)
            if not os.path.isfile(path):
                problems.append((shard["file"], "missing"))
                continue
            try:
                why = mismatch(path, shard)
            except OSError as exc:
                problems.append((shard["file"], f"unreadable ({exc.strerror})"))
                continue
            if why:
                problems.append((shard["file"], why))
        return problems

    def close(self):
        for shard in self._open.values():
            shard.file.close()
        self._open = {}

    def _drop(self):
        for shard in self._open.values():
            try:
                shard.file.close()
            except Exception:  # an inherited handle may already be unusable; it is only dropped
                pass
        self._open = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __getstate__(self):  # pickled to spawned workers: no file handles
        return {"folder": self.folder, "manifest": self.manifest, "verify": self.verify_on_open,
                "verified": sorted(self._verified)}  # fmt: skip

    def __setstate__(self, state):
        self.__init__(state["folder"], state["manifest"], state.get("verify", True))
        self._verified = set(state.get("verified", ()))


# -- statistics ---------------------------------------------------------------------------


def summarize(ds, skip_shards=(), feature_parts=4096):
    """Statistics of a shard set (what ``acapkit inspect`` prints).

    Parameters
    ----------
    ds : ShardSet
    skip_shards : collection of int     shards to leave out (e.g. those failing verification)
    feature_parts : int                 at most this many parts are read for the feature
                                        ranges (evenly spread; all when there are fewer)

    Returns
    -------
    dict with ``shapes, parts, nodes, split_counts, labels`` (full label -> parts),
    ``features`` (per channel min/max/mean and how many parts were read) and
    ``registration`` (per error key count/p50/p90/p99/max, inverted triangles total),
    ``unreadable`` (``[(file, reason)]``: shards that could not be read, left out).
    """
    skip = set(skip_shards)
    shards = [k for k in range(len(ds.manifest["shards"])) if k not in skip]
    total = sum(ds.manifest["shards"][k]["parts"] for k in shards)
    chosen = np.unique(np.linspace(0, total - 1, min(total, max(int(feature_parts), 1))).astype(np.int64))
    labels, reports, unreadable, kept = Counter(), [], [], []
    lo, hi, sums, read, seen = np.full(9, np.inf), np.full(9, -np.inf), np.zeros(9), 0, 0
    for k in shards:
        n = ds.manifest["shards"][k]["parts"]
        try:
            stats = _shard_stats(ds, k, chosen[(chosen >= seen) & (chosen < seen + n)] - seen)
        except (InputError, OSError) as exc:
            unreadable.append((ds.manifest["shards"][k]["file"], getattr(exc, "reason", str(exc))))
        else:
            kept.append(k)
            labels.update(stats["labels"])
            reports.extend(stats["reports"])
            lo, hi = np.minimum(lo, stats["min"]), np.maximum(hi, stats["max"])
            sums, read = sums + stats["sum"], read + stats["read"]
        seen += n
    split = Counter(ds.manifest["split"][sid] for k in kept for sid in ds.manifest["shards"][k]["shape_ids"])
    return {
        "shapes": sum(ds.manifest["shards"][k]["shapes"] for k in kept),
        "parts": sum(ds.manifest["shards"][k]["parts"] for k in kept),
        "nodes": sum(ds.manifest["shards"][k]["nodes"] for k in kept),
        "split_counts": {name: split.get(name, 0) for name in SPLITS},
        "labels": dict(sorted(labels.items(), key=lambda kv: (-kv[1], kv[0]))),
        "features": {
            "parts_read": read,
            "sampled": read < sum(ds.manifest["shards"][k]["parts"] for k in kept),
            "channels": {
                c: {"min": float(lo[j]), "max": float(hi[j]), "mean": float(sums[j] / read)}
                for j, c in enumerate(CHANNELS)
            }
            if read
            else {},  # fmt: skip
        },
        "registration": registration_stats(reports),
        "unreadable": unreadable,
    }


def _shard_stats(ds, k, rows):
    """One shard's labels, registration reports and the feature ranges of ``rows``."""
    d = ds._shard(k).d
    lo, hi, sums = np.full(9, np.inf), np.full(9, -np.inf), np.zeros(9)
    for block in np.split(rows, np.flatnonzero(np.diff(rows) != 1) + 1) if len(rows) else []:
        for start in range(int(block[0]), int(block[-1]) + 1, 64):  # a run of rows: one read per 64
            f = d["features"][start : min(start + 64, int(block[-1]) + 1)].astype(np.float64)
            lo, hi = np.minimum(lo, f.min(axis=(0, 1))), np.maximum(hi, f.max(axis=(0, 1)))
            sums += f.mean(axis=1).sum(axis=0)
    return {
        "labels": Counter(ds._shard(k).label),
        "reports": [report for shape in ds._shard(k).all_json() for report in shape["registration"]],
        "min": lo, "max": hi, "sum": sums, "read": len(rows),
    }  # fmt: skip


def registration_stats(reports):
    """Distribution of the registration errors over parts.

    Parameters
    ----------
    reports : list of dict     one registration report per part

    Returns
    -------
    dict: per key of :data:`ERROR_KEYS` present, ``count, p50, p90, p99, max``;
    ``inverted_triangles``: ``count, total, parts_with_any``; ``min_det``: ``count, min``;
    ``folded`` (parts whose registration report flags a fold): ``count, parts``.
    """
    out = {}
    for key in ERROR_KEYS:
        values = [float(r[key]) for r in reports if _is_number(r.get(key))]
        if values:
            p50, p90, p99 = np.percentile(values, [50, 90, 99])
            out[key] = {"count": len(values), "p50": float(p50), "p90": float(p90), "p99": float(p99),
                        "max": max(values)}  # fmt: skip
    inverted = [int(r["inverted_triangles"]) for r in reports if _is_number(r.get("inverted_triangles"))]
    if inverted:
        out["inverted_triangles"] = {"count": len(inverted), "total": sum(inverted),
                                     "parts_with_any": sum(x > 0 for x in inverted)}  # fmt: skip
    min_det = [float(r["min_det"]) for r in reports if _is_number(r.get("min_det"))]
    if min_det:
        out["min_det"] = {"count": len(min_det), "min": min(min_det)}
    folded = [bool(r["folded"]) for r in reports if isinstance(r.get("folded"), bool)]
    if folded:
        out["folded"] = {"count": len(folded), "parts": sum(folded)}
    return out


def _is_number(value):
    return isinstance(value, (int, float)) and not isinstance(value, bool)
