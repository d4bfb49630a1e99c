"""HDF5 shards: the preprocessed shapes DSG-Net trains on, with a manifest.

A shard set is a folder holding ``manifest.json`` and a few HDF5 files of at most
``shapes_per_shard`` shapes and, optionally, about ``shard_bytes`` bytes each
(``shard-00000-<sha8>.h5``; the suffix is the start of the file's sha256, so a rewrite
never overwrites a file the old manifest lists). Per
shape a shard holds its id, its StructureNet tree JSON, its node boxes and, per leaf
part, the ACAP feature ``(5402, 9)``, the part centre, the registered template vertices
and the registration report. Arrays of all shapes of a shard are concatenated with
offset tables, so one shape is a few slices: O(1) random access. See ``docs/formats.md``.

Modules (their public names are re-exported here):

- :mod:`~acapkit.shards.format`: the layout constants, the format version,
  :class:`ShapeRecord` (one shape, as written and as read) and the checks of records
  and manifests.
- :mod:`~acapkit.shards.writer`: :class:`ShardWriter` buffers records (spilling to disk
  beyond a memory budget) and writes the shards sorted by shape id, then the manifest;
  byte-identical output for identical input; atomic (temporary names, renames, the
  manifest last). Also :class:`WriteError` and :func:`remove_set`.
- :mod:`~acapkit.shards.reader`: :func:`open_shards` -> :class:`ShardSet`, the reader (no
  torch). Files open lazily, read-only, and are reopened after a fork, so DataLoader
  workers can share one set.
- :mod:`~acapkit.shards.verify`: checksums of shard files against the manifest.
- :mod:`~acapkit.shards.summary`: :func:`summarize`: counts, label histogram, feature
  ranges, registration error percentiles (``acapkit inspect``).
- :mod:`~acapkit.shards.export` (meshes back out of shards) and
  :mod:`~acapkit.shards.authors` (the DSG-Net authors' data in), imported on demand.
"""

from acapkit.shards.format import (
    CHANNELS,
    COMPRESSIONS,
    FEATURE_DTYPES,
    FORMAT,
    FORMAT_VERSION,
    MANIFEST,
    SPLITS,
    ShapeRecord,
    check_manifest,
    check_record,
    is_manifest,
    to_json,
    tree_leaves,
)
from acapkit.shards.reader import ShardSet, half_to_single, open_shards
from acapkit.shards.summary import ERROR_KEYS, registration_stats, summarize
from acapkit.shards.verify import mismatch, sha256_file
from acapkit.shards.writer import (
    ShardWriter,
    WriteError,
    cut_shards,
    part_nbytes,
    remove_set,
    reserve,
    write_output,
    write_shard,
)

__all__ = [
    "CHANNELS",
    "COMPRESSIONS",
    "ERROR_KEYS",
    "FEATURE_DTYPES",
    "FORMAT",
    "FORMAT_VERSION",
    "MANIFEST",
    "SPLITS",
    "ShapeRecord",
    "ShardSet",
    "ShardWriter",
    "WriteError",
    "check_manifest",
    "check_record",
    "cut_shards",
    "half_to_single",
    "is_manifest",
    "mismatch",
    "open_shards",
    "part_nbytes",
    "registration_stats",
    "remove_set",
    "reserve",
    "sha256_file",
    "summarize",
    "to_json",
    "tree_leaves",
    "write_output",
    "write_shard",
]
