"""Checksums: whether a shard file is the one its manifest entry lists (size, then sha256)."""

import hashlib
import os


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


def sha256_file(path, block=1 << 20):
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(block), b""):
            h.update(chunk)
    return h.hexdigest()
