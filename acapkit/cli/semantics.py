"""``acapkit semantics``: a label set built from the shapes themselves."""

import os
from collections import defaultdict

import click

from acapkit.errors import InputError
from acapkit.io.atomic import read_json, write_atomic
from acapkit.parts.partnet import RESULT_FILES, find_result_file
from acapkit.parts.semantics import format_semantics, semantics_from_trees


def find_hierarchies(path):
    """The hierarchy files a command-line INPUT stands for.

    A shape folder gives its hierarchy file, a folder of shape folders theirs (sorted), a
    JSON file itself (StructureNet JSON, or PartNet's own hierarchy file).

    Returns
    -------
    list of (shape, file) : (str, str)

    Raises
    ------
    InputError
      No such path, or a folder holding no shape folder.
    """
    path = os.fspath(path)
    if os.path.isfile(path):
        return [(path, path)]
    if not os.path.isdir(path):
        raise InputError(path, "no such file or folder")
    own = find_result_file(path)
    if own is not None:
        return [(path, own)]
    found = []
    for name in sorted(os.listdir(path)):
        folder = os.path.join(path, name)
        result = find_result_file(folder) if os.path.isdir(folder) and not name.startswith(".") else None
        if result is not None:
            found.append((folder, result))
    if not found:
        raise InputError(path, f"no shape folders (a folder with {' or '.join(RESULT_FILES)})")
    return found


def read_hierarchy(shape, path):
    """The root node of a hierarchy file: PartNet's (a list holding the root) or StructureNet's (the root)."""
    data = read_json(path)
    if isinstance(data, list) and len(data) == 1:
        data = data[0]
    if not isinstance(data, dict):
        raise InputError(shape, f"{os.path.basename(path)}: expected a part hierarchy (a root object)")
    return data


def _root_label(node):
    label = node.get("name", node.get("label"))
    return label if isinstance(label, str) else ""


@click.command("semantics")
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("--out", "-o", required=True, type=click.Path(),
              help="The semantics file to write, or an existing folder (or a path ending in '/'): one "
              "<Category>.txt per category there.")  # fmt: skip
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def semantics_command(inputs, out, quiet):
    """Build a label set (a semantics file) from the shapes given.

    Each INPUT is a PartNet shape folder (result_after_merging.json or result.json), a
    folder of them, or a StructureNet JSON file. Only the hierarchy files are read (no
    meshes): milliseconds per shape. The file lists every full label met, one line
    `<id> <full/path> <leaf|subcomponents>`, line 1 the root; ids go depth-first over the
    labels, siblings sorted, so the same labels give the same ids. A label is a leaf when
    no shape has parts below it.

    A file holds one category: shapes of several roots are refused, unless --out is a
    folder, which then gets one file per category (Chair.txt, Table.txt, ...; a root no
    shipped category has names its own, sofa.txt). Use the file with `--semantics FILE` on
    `acapkit tree validate|show` and `acapkit preprocess`; its category is the shipped
    one of its root (a table root makes a Table label set), else the file's name.
    """
    by_root = defaultdict(list)
    try:
        for spec in inputs:
            for shape, path in find_hierarchies(spec):
                root = read_hierarchy(shape, path)
                by_root[_root_label(root)].append((shape, root))
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    to_folder = os.path.isdir(out) or out.endswith(("/", os.sep))
    if len(by_root) > 1 and not to_folder:
        found = ", ".join(f"{label or '(empty)'} {len(shapes)}" for label, shapes in sorted(by_root.items()))
        raise click.ClickException(f"{out}: the shapes have {len(by_root)} roots ({found}): a semantics file holds "
                                   "one category; give a folder as --out for one file per category")  # fmt: skip
    written = []
    for label, shapes in sorted(by_root.items()):
        source = shapes[0][0] if len(shapes) == 1 else f"{len(shapes)} shapes of root {label!r}"
        try:
            semantics = semantics_from_trees([root for _, root in shapes], source=source)
        except InputError as exc:
            raise click.ClickException(str(exc)) from None
        path = os.path.join(out, f"{semantics.category}.txt") if to_folder else out
        text = format_semantics(semantics)
        try:
            if to_folder:
                os.makedirs(out, exist_ok=True)
            write_atomic(path, lambda fh, text=text: fh.write(text))
        except OSError as exc:
            raise click.ClickException(f"{path}: cannot write ({exc.strerror})") from None
        written.append((path, semantics, len(shapes)))
    if not quiet:
        for path, semantics, count in written:
            leaves = sum(1 for kind in semantics.kinds.values() if kind == "leaf")
            click.echo(f"{path}: {len(semantics)} labels ({leaves} leaves) of category {semantics.category}, "
                       f"from {count} shapes")  # fmt: skip
