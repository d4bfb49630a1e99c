"""Part label sets per category (DSG-Net's ``part_semantics``).

A semantics file has one line per label, ``<id> <full/path> <leaf|subcomponents>``; line
1 is the root (``1 chair subcomponents``). Full labels are the '/'-joined labels from the
root down (``chair/chair_back/back_surface``). The five sets DSG-Net uses (Chair, Table,
StorageFurniture, Lamp and the synthetic SynChair) ship with the package; a set of one's own
is read from a file (:func:`read_semantics`) or built from the shapes themselves
(:func:`semantics_from_trees`, written out with :func:`format_semantics`).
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
    """Semantics from a file of one's own.

    The category defaults to the shipped category whose root is the file's root (a file
    whose line 1 is ``table`` is a Table label set, whatever its name: ``labels.txt``), else
    to the file's stem (``Bench.txt`` with root ``bench``): shapes and shard sets of a
    category are then named alike however the file is called.
    """
    try:
        with open(path) as fh:
            text = fh.read()
    except OSError as exc:
        raise InputError(path, f"cannot read semantics ({exc.strerror})") from None
    stem = os.path.splitext(os.path.basename(path))[0]
    semantics = parse_semantics(text, category or stem, source=os.fspath(path))
    if category is None:
        category = _shipped_category(semantics.root) or stem
        semantics = Semantics(category, semantics.ids, semantics.kinds)
    return semantics


def load_label_set(spec):
    """A label set named on a command line: a semantics file, or a shipped category's name.

    An existing file wins over a category of the same name.

    Raises
    ------
    InputError
      Neither a readable file nor a shipped category, or a file that does not parse.
    """
    if os.path.isfile(spec):
        return read_semantics(spec)
    if spec in CATEGORIES:
        return load_semantics(spec)
    if os.path.isdir(spec):
        raise InputError(spec, "is a folder: give one semantics file (one category)")
    raise InputError(spec, f"no such semantics file, nor a shipped category (known: {', '.join(CATEGORIES)})")


def read_label_sets(folder):
    """The semantics files of a folder (``*.txt``, as ``acapkit semantics -o FOLDER/`` writes
    them), by root label: ``{"table": Semantics, ...}``.

    Raises
    ------
    InputError
      No ``.txt`` file there, a file that does not parse, or two files of one root.
    """
    folder = os.fspath(folder)
    names = sorted(n for n in os.listdir(folder) if n.endswith(".txt") and not n.startswith("."))
    if not names:
        raise InputError(folder, "holds no semantics files (*.txt)")
    by_root, files = {}, {}
    for name in names:
        semantics = read_semantics(os.path.join(folder, name))
        if semantics.root in by_root:
            raise InputError(folder, f"{files[semantics.root]} and {name} both have root {semantics.root!r}")
        by_root[semantics.root], files[semantics.root] = semantics, name
    return by_root


def is_shipped(semantics):
    """True when ``semantics`` is the shipped label set of its category, label for label."""
    if semantics.category not in CATEGORIES:
        return False
    shipped = load_semantics(semantics.category)
    return semantics.ids == shipped.ids and semantics.kinds == shipped.kinds


def semantics_name(semantics):
    """The label set's name in a shard manifest: the category for a shipped set, else
    ``"<category> (custom)"``, which no shipped set has (a reader that knows only the
    shipped sets refuses it instead of reading the ids with the wrong labels)."""
    return semantics.category if is_shipped(semantics) else f"{semantics.category} (custom)"


def _shipped_category(root_label):
    try:
        return guess_category(root_label)
    except InputError:
        return None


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


# -- label sets from data ---------------------------------------------------------------


def semantics_from_trees(trees, category=None, source="shapes"):
    """The label set of the shapes given: every full label met.

    Labels are numbered depth-first over the tree of labels, siblings in sorted order, so
    the same labels give the same ids whatever the order of the shapes. A label is
    ``leaf`` when no shape has a part below it, else ``subcomponents``.

    Parameters
    ----------
    trees : iterable of dict or PartNode
      Root nodes: PartNet hierarchy nodes (``name``, ``children``), StructureNet JSON nodes
      (``label``, ``children``) or :class:`~acapkit.parts.tree.PartNode`.
    category : str, optional
      Default: the shipped category whose root the shapes have, else their root label.
    source : str
      What the trees are, for error messages.

    Returns
    -------
    Semantics

    Raises
    ------
    InputError
      No trees, roots of several labels (named), or a label a semantics file cannot hold
      (empty, or with spaces or '/').
    """
    parents, labels = set(), set()
    for root in trees:
        stack = [(root, "")]
        while stack:
            node, path = stack.pop()
            label, children = _label_and_children(node)
            if not label or label != "".join(label.split()) or "/" in label:
                raise InputError(source, f"label {label!r} under {path or 'the root'} cannot be written in a "
                                         "semantics file (empty, or with spaces or '/')")  # fmt: skip
            full = f"{path}/{label}" if path else label
            labels.add(full)
            if children:
                parents.add(full)
            stack.extend((child, full) for child in children)
    roots = sorted(label for label in labels if "/" not in label)
    if not roots:
        raise InputError(source, "no shapes")
    if len(roots) > 1:
        raise InputError(source, f"shapes of {len(roots)} roots ({', '.join(roots)}): a semantics file holds one "
                                 "category")  # fmt: skip
    ordered = sorted(labels, key=lambda label: label.split("/"))  # depth-first, siblings sorted
    ids = {label: k for k, label in enumerate(ordered, start=1)}
    kinds = {label: "subcomponents" if label in parents else "leaf" for label in ordered}
    return Semantics(category or _shipped_category(roots[0]) or roots[0], ids, kinds)


def _label_and_children(node):
    if isinstance(node, dict):
        label = node.get("name", node.get("label"))
        children = node.get("children") or []
        return (label if isinstance(label, str) else ""), [c for c in children if isinstance(c, dict)]
    return node.label, node.children


def format_semantics(semantics):
    """The text of a semantics file: ``<id> <full/path> <leaf|subcomponents>`` per line, by id."""
    return "".join(
        f"{i} {label} {semantics.kinds[label]}\n"
        for label, i in sorted(semantics.ids.items(), key=lambda item: item[1])
    )
