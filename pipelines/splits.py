"""Train/val/test splits chosen by the user (``acapkit preprocess --split``).

A split is read from a JSON file ``{"train": [ids], "val": [ids], "test": [ids]}``, or from
id lists with one id a line, the form of the authors' ``train_no_other_less_than_10_parts.txt``:
a ``.txt`` file's split is how its name starts (``train``, ``val`` or ``test``), and a folder
stands for the ``train*.txt``, ``val*.txt`` and ``test*.txt`` files in it. Several sources
can be given; an id may be listed more than once, but only ever under one split.
"""

import os

from acapkit.errors import InputError
from acapkit.io.atomic import read_json
from acapkit.shards import SPLITS


def read_splits(paths):
    """``{shape_id: split}`` from split files or folders.

    Parameters
    ----------
    paths : iterable of str     JSON files, ``.txt`` id lists or folders of them

    Raises
    ------
    InputError
      Named by the file: missing, malformed, a key or file name that is not a split, or
      an id listed under two splits.
    """
    splits = {}
    for path in paths:
        for source, split, ids in _lists(os.fspath(path)):
            for shape_id in ids:
                if splits.setdefault(shape_id, split) != split:
                    raise InputError(source, f"shape {shape_id} is listed as {split} and as {splits[shape_id]}")
    return splits


def _lists(path):
    """``(source, split, ids)`` for each id list that ``path`` holds or is."""
    if os.path.isdir(path):
        names = sorted(n for n in os.listdir(path) if n.endswith(".txt") and _split_of(n))
        if not names:
            raise InputError(path, f"no split lists in the folder ({', '.join(s + '*.txt' for s in SPLITS)})")
        return [_text_list(os.path.join(path, n)) for n in names]
    if not os.path.isfile(path):
        raise InputError(path, "no such file or folder")
    if path.endswith(".json"):
        return _json_lists(path)
    return [_text_list(path)]


def _split_of(name):
    """The split a list's file name starts with, or None."""
    return next((s for s in SPLITS if name.lower().startswith(s)), None)


def _text_list(path):
    split = _split_of(os.path.basename(path))
    if split is None:
        raise InputError(path, f"a split list's name must start with {', '.join(SPLITS)} (or give a JSON file)")
    try:
        with open(path, encoding="utf-8") as fh:
            lines = fh.read().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read the split list ({exc})") from None
    return path, split, [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]


def _json_lists(path):
    data = read_json(path)
    if not isinstance(data, dict):
        raise InputError(path, f"expected an object {{{', '.join(repr(s) + ': [ids]' for s in SPLITS)}}}")
    lists = []
    for split, ids in data.items():
        if split not in SPLITS:
            raise InputError(path, f"unknown split {split!r} (one of {', '.join(SPLITS)})")
        if not isinstance(ids, list) or not all(isinstance(i, (str, int)) and not isinstance(i, bool) for i in ids):
            raise InputError(path, f"{split}: expected a list of shape ids")
        lists.append((path, split, [str(i) for i in ids]))
    return lists
