"""Writing a shard set: :class:`ShardWriter` and the atomic steps it takes.

Records are buffered (spilled to a staging folder beyond a memory budget), written sorted
by shape id into shards under temporary names, renamed into place, and the manifest is
written last, so a failure leaves the folder as it was.
"""

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from collections import Counter

import numpy as np

from acapkit.errors import InputError
from acapkit.geometry.template import N_VERTICES
from acapkit.io.atomic import read_json, write_atomic
from acapkit.parts.semantics import format_semantics
from acapkit.shards.format import (
    CHANNELS,
    COMPRESSIONS,
    FEATURE_DTYPES,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    SPLITS,
    ShapeRecord,
    _h5py,
    check_record,
    is_manifest,
    to_json,
)
from acapkit.shards.verify import sha256_file
from acapkit.version import __version__

_SHARD_NAME = re.compile(r"^shard-\d{5}-[0-9a-f]{8}\.h5$")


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


class ShardWriter:
    """Collect shape records and write them as a shard set.

    Parameters
    ----------
    out_dir : str              the shard folder (created; an existing set in it is
                               replaced only once the new one is complete)
    category : str             e.g. "Chair"
    semantics : str            name of the label set the semantic ids refer to
    label_set : Semantics, optional   the label set itself: its text is stored in the
                               manifest (``label_set``), so a reader needs no file; without
                               it, readers take the shipped set named ``semantics``
    max_children : int, optional      the most children a parent may have in these shapes
                               (the child slots a model needs); without it readers take 10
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
                 feature_dtype="float32", compression="none", buffer_bytes=1 << 30, shard_bytes=None,
                 label_set=None, max_children=None):  # fmt: skip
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
        if max_children is not None and (isinstance(max_children, bool) or not isinstance(max_children, int)
                                         or max_children < 1):  # fmt: skip
            raise InputError("max_children", f"must be a positive integer, got {max_children!r}")
        # in the manifest only: the shard files stay as they were
        self.label_set = None if label_set is None else format_semantics(label_set)
        self.max_children = max_children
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
            **({} if self.label_set is None else {"label_set": self.label_set}),
            **({} if self.max_children is None else {"max_children": self.max_children}),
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
