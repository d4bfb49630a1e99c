"""Reading a shard set: :func:`open_shards` -> :class:`ShardSet` (no torch).

Files open lazily, read-only, are checked against the manifest's checksums when first
opened, and are reopened after a fork, so DataLoader workers can share one set.
"""

import functools
import json
import os

import numpy as np

from acapkit.errors import InputError
from acapkit.io.atomic import read_json
from acapkit.parts.semantics import load_semantics, parse_semantics
from acapkit.parts.tree import MAX_CHILDREN
from acapkit.shards.format import MANIFEST, SPLITS, ShapeRecord, _h5py, check_manifest
from acapkit.shards.verify import mismatch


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
        """The label set's name (``"Chair"``; ``"Table (custom)"`` for one of one's own)."""
        return self.manifest.get("semantics")

    @functools.cached_property
    def label_set(self):
        """The :class:`~acapkit.parts.semantics.Semantics` the semantic ids refer to: the
        manifest's ``label_set`` text, or, in sets written before it, the shipped set
        :attr:`semantics` names."""
        text = self.manifest.get("label_set")
        if text is None:
            return load_semantics(self.semantics)
        return parse_semantics(text, self.category or self.semantics, source=f"{self.folder}: label_set")

    @property
    def max_children(self):
        """The most children a parent may have in this set (the manifest's; 10 in sets written before it)."""
        return int(self.manifest.get("max_children", MAX_CHILDREN))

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
