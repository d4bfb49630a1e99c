"""Part label sets per category (DSG-Net's ``part_semantics``).

A semantics file has one line per label, ``<id> <full/path> <leaf|subcomponents>``; line
1 is the root (``1 chair subcomponents``). Full labels are the '/'-joined labels from the
root down (``chair/chair_back/back_surface``). The five sets DSG-Net uses (Chair, Table,
StorageFurniture, Lamp and the synthetic SynChair) ship with the package.
"""

import functools
import os
from dataclasses import dataclass
from importlib import resources

from acapkit.errors import InputError

#: Categories whose semantics ship with the package, in the order they are tried when a
#: category is guessed from a root label (Chair before SynChair: both have root ``chair``).
CATEGORIES = ("Chair", "Table", "StorageFurniture", "Lamp", "SynChair")

_KINDS = ("leaf", "subcomponents")


@dataclass(frozen=True)
class Semantics:
    """The label set of one category.

    Attributes
    ----------
    category : str
    ids : dict of str -> int
      Full label -> semantic id (the number at the start of its line).
    kinds : dict of str -> str
      Full label -> ``"leaf"`` or ``"subcomponents"`` (whether the label may have parts).
    """

    category: str
    ids: dict
    kinds: dict

    @property
    def root(self):
        """The root label (``chair``)."""
        return min(self.ids, key=self.ids.get)

    def __contains__(self, full_label):
        return full_label in self.ids

    def __len__(self):
        return len(self.ids)

    def semantic_id(self, full_label):
        """The semantic id of a full label, or None when the label is not in the set."""
        return self.ids.get(full_label)

    def is_leaf(self, full_label):
        """True when the set marks the label as a leaf (no sub-parts)."""
        return self.kinds[full_label] == "leaf"


def parse_semantics(text, category, source="semantics"):
    """Parse the text of a semantics file.

    Parameters
    ----------
    text : str
    category : str
    source : str      what the text is, for error messages

    Returns
    -------
    Semantics

    Raises
    ------
    InputError
      A line that is not ``<id> <full/path> <leaf|subcomponents>``, a repeated id or
      label, a label whose parent is missing, or no lines at all.
    """
    ids, kinds = {}, {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 3 or not fields[0].isdigit() or fields[2] not in _KINDS:
            raise InputError(f"{source}:{number}", f"expected '<id> <full/path> <leaf|subcomponents>', got {line!r}")
        sem_id, label, kind = int(fields[0]), fields[1], fields[2]
        if label in ids:
            raise InputError(f"{source}:{number}", f"label {label!r} appears twice")
        if sem_id in ids.values():
            raise InputError(f"{source}:{number}", f"id {sem_id} appears twice")
        parent = label.rpartition("/")[0]
        if ids and parent not in ids:
            raise InputError(f"{source}:{number}", f"label {label!r} has no parent {parent!r} above it")
        ids[label] = sem_id
        kinds[label] = kind
    if not ids:
        raise InputError(source, "no labels")
    return Semantics(category, ids, kinds)


@functools.cache
def load_semantics(category):
    """The shipped semantics of a category (one of :data:`CATEGORIES`).

    Parsed once per process; the returned object is shared, so do not modify its dicts.

    Raises
    ------
    InputError
      Unknown category; the message lists the known ones.
    """
    if category not in CATEGORIES:
        raise InputError("category", f"unknown category {category!r} (known: {', '.join(CATEGORIES)})")
    text = (resources.files("acapkit") / "data" / "part_semantics" / f"{category}.txt").read_text()
    return parse_semantics(text, category, source=f"{category}.txt")


def read_semantics(path, category=None):
    """Semantics from a file of one's own; the category defaults to the file's stem."""
    try:
        with open(path) as fh:
            text = fh.read()
    except OSError as exc:
        raise InputError(path, f"cannot read semantics ({exc.strerror})") from None
    category = category or os.path.splitext(os.path.basename(path))[0]
    return parse_semantics(text, category, source=os.fspath(path))


def guess_category(root_label):
    """The first shipped category whose root is ``root_label`` (``chair`` -> Chair).

    Raises
    ------
    InputError
      No shipped category has that root.
    """
    for category in CATEGORIES:
        if load_semantics(category).root == root_label:
            return category
    raise InputError("category", f"no known category has root label {root_label!r} (known: {', '.join(CATEGORIES)})")
