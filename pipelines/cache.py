"""A content-addressed cache of stage results, safe against crashes.

A result is stored under a key that hashes everything it depends on (input bytes, stage
parameters, the pipeline version), as a ``.npz`` of arrays plus a ``.json`` of metadata.
Both are written to temporary names and renamed, the JSON last: an entry exists only when
it is complete, so a run killed at any moment (``kill -9``) leaves no half entry behind.
"""

import hashlib
import json
import os

import numpy as np

from acapkit.io.atomic import read_json
from acapkit.shards import write_output


def content_key(*parts):
    """sha256 hex digest of a sequence of ``bytes``, ``str`` or JSON-serialisable parts."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, bytes):
            data = part
        elif isinstance(part, str):
            data = part.encode()
        else:
            data = json.dumps(part, sort_keys=True, separators=(",", ":")).encode()
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def folder_key(folder, *extra):
    """Key of a shape folder: every file's relative path and bytes, plus ``extra``."""
    parts = []
    for root, dirs, files in os.walk(folder):
        dirs.sort()
        for name in sorted(files):
            path = os.path.join(root, name)
            parts.append(os.path.relpath(path, folder))
            with open(path, "rb") as fh:
                parts.append(fh.read())
    return content_key(*parts, *extra)


class StageCache:
    """Results of one stage under ``root/<stage>/<key[:2]>/<key>.{npz,json}``."""

    def __init__(self, root, stage):
        self.dir = os.path.join(root, stage)

    def _paths(self, key):
        base = os.path.join(self.dir, key[:2], key)
        return base + ".npz", base + ".json"

    def get(self, key):
        """``(arrays dict, meta dict)`` or None when absent or unreadable."""
        npz, meta = self._paths(key)
        if not os.path.exists(meta):
            return None
        try:
            info = read_json(meta)
            with np.load(npz, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except Exception:  # a damaged entry is a miss: it will be recomputed
            return None
        return arrays, info

    def put(self, key, arrays, meta):
        """Store a result; ``arrays`` maps names to numpy arrays, ``meta`` is JSON data.

        Raises
        ------
        WriteError
          The disk is full (or the folder read-only): the entry is absent, as if never
          computed, and every other entry is as it was.
        """
        npz, meta_path = self._paths(key)
        write_output(npz, lambda fh: np.savez(fh, **arrays), mode="wb")
        write_output(meta_path, lambda fh: json.dump(meta, fh, sort_keys=True))
