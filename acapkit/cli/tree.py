"""``acapkit tree show|validate`` and ``acapkit tree-distance``: part trees on the command line."""

import json
import os
import sys

import click

from acapkit.cli.progress import Progress
from acapkit.cli.rejections import admit_hint, summary_line
from acapkit.errors import InputError
from acapkit.parts.partnet import read_shape
from acapkit.parts.relations import detect_relations
from acapkit.parts.semantics import CATEGORIES, load_label_set, read_label_sets
from acapkit.parts.tree import CHECKS, MAX_CHILDREN, PartTree, format_tree, tree_to_structurenet, validate_tree, walk
from acapkit.parts.tree_distance import read_tree, tree_distance, tree_size

#: Help of ``--semantics`` wherever it is taken (here and ``acapkit preprocess``).
SEMANTICS_HELP = (
    "Label set: a semantics file (`<id> <full/path> <leaf|subcomponents>` lines, e.g. from `acapkit "
    "semantics`) or a shipped category's name. A file's category is the shipped one of its root "
    "(line 1 `table`: Table), else the file's name."
)
#: ``tree validate`` and ``tree show`` also take a folder of them.
TREE_SEMANTICS_HELP = (
    SEMANTICS_HELP + " A folder of such files (`acapkit semantics -o FOLDER/`): each shape gets the file of its root."
)
MAX_CHILDREN_HELP = "Most children a parent may have (the model gets as many child slots)."


def _semantics_options(command):
    command = click.option("--semantics", "semantics_spec", metavar="FILE|NAME|FOLDER", help=TREE_SEMANTICS_HELP)(
        command
    )
    command = click.option(
        "--max-children", default=MAX_CHILDREN, show_default=True, type=click.IntRange(min=1), help=MAX_CHILDREN_HELP
    )(command)
    return click.option(
        "--category",
        type=click.Choice(CATEGORIES),
        help="Category whose label set to use (default: guessed from the root label; "
        "`chair` gives Chair, not SynChair).",
    )(command)


def _semantics(category, semantics_spec):
    if category and semantics_spec:
        raise click.UsageError("give --category or --semantics, not both")
    if semantics_spec:
        try:
            return read_label_sets(semantics_spec) if os.path.isdir(semantics_spec) else load_label_set(semantics_spec)
        except InputError as exc:
            raise click.ClickException(str(exc)) from None
    return category


def _read(path, semantics):
    """:func:`read_shape` with a label set, a category, None, or ``{root: Semantics}`` (a folder's)."""
    if not isinstance(semantics, dict):
        return read_shape(path, semantics)
    shape = read_shape(path)
    own = semantics.get(shape.root.label)
    return shape if own is None else PartTree(shape.root, shape.source, own)


def most_children(tree):
    """The most children under one parent of a part tree (0 for a lone root)."""
    return max(len(node.children) for node, _ in walk(tree.root))


@click.group()
def tree():
    """Part trees: show one, validate many (PartNet folders or StructureNet JSON)."""


@tree.command()
@click.argument("path", type=click.Path())
@_semantics_options
@click.option(
    "--relations/--no-relations",
    default=True,
    help="For a PartNet folder, detect ADJ and symmetry edges (default: on). "
    "StructureNet JSON shows the edges it stores.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the tree as StructureNet JSON instead of text.")
@click.option("--quiet", "-q", is_flag=True, help="Print the tree only.")
def show(path, category, semantics_spec, max_children, relations, as_json, quiet):
    """Print the part tree of PATH: labels, ids, semantic ids, boxes and edges.

    PATH is a PartNet shape folder (result_after_merging.json or result.json plus
    objs/) or a StructureNet JSON file. A PartNet folder is read with its meshes, boxes
    are fitted and, unless --no-relations, relations detected: seconds for a typical
    shape. With --json the output is StructureNet JSON (redirect it to convert a PartNet
    shape). A parent with more than --max-children children is named on stderr (`tree
    validate` and `preprocess` would reject the shape). Writes nothing.
    """
    semantics = _semantics(category, semantics_spec)
    try:
        shape = _read(path, semantics)
        if relations and shape.has_geometry:
            detect_relations(shape)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(json.dumps(tree_to_structurenet(shape)) if as_json else format_tree(shape))
    if not quiet:
        n_nodes = len(shape.nodes())
        n_edges = sum(len(node.edges) for node in shape.nodes())
        category_name = "no known category" if shape.semantics is None else shape.semantics.category
        click.echo(f"{n_nodes} nodes, {len(shape.leaves())} leaves, {n_edges} edges ({category_name})", err=True)
    crowded = [node for node, _ in walk(shape.root) if len(node.children) > max_children]
    if crowded and not quiet:
        most = max(len(node.children) for node in crowded)
        names = ", ".join(f"{node.name} ({len(node.children)})" for node in crowded)
        click.echo(f"warning: more than {max_children} children under {names}: validate and preprocess reject "
                   f"the shape; --max-children {most} would admit it", err=True)  # fmt: skip


@tree.command()
@click.argument("paths", nargs=-1, required=True, type=click.Path())
@_semantics_options
@click.option("--quiet", "-q", is_flag=True, help="Print rejections only: no accepted shapes, progress or summary.")
def validate(paths, category, semantics_spec, max_children, quiet):
    """Check shapes for training: print each rejection with its reason.

    Each PATH is a PartNet shape folder or a StructureNet JSON file. A shape is rejected
    for unreadable input (malformed JSON, missing OBJ files) or by a filter: a cycle,
    duplicate ids, an unlabeled ("other") part, a label missing from the semantics, more
    than --max-children children under a parent, or an empty leaf. One line per
    reason, `PATH: node: reason`; a bad shape never stops the others. The summary counts
    the shapes per reason and says which option would admit them (--max-children N, or
    a label set of the shapes' own: `acapkit semantics`, then --semantics). Exits with 1
    when any shape is rejected. PartNet folders are read with their meshes (about a
    second per shape).
    """
    semantics = _semantics(category, semantics_spec)
    progress = Progress(len(paths), quiet)
    counts = {check: 0 for check in ("unreadable",) + CHECKS}
    most, categories = 0, set()  # over the shapes rejected for too many children / unknown labels
    rejected = 0
    for path in paths:
        try:
            shape = _read(path, semantics)
        except InputError as exc:  # its message starts with the path (or a file in it)
            lines, checks = [str(exc)], ["unreadable"]
        else:
            found = validate_tree(shape, max_children=max_children)
            lines, checks = [f"{path}: {r}" for r in found], [r.check for r in found]
            if "too_many_children" in checks:
                most = max(most, most_children(shape))
            if "unknown_label" in checks:
                categories.add(None if shape.semantics is None else shape.semantics.category)
        for check in set(checks):
            counts[check] += 1
        for line in lines:
            progress.echo(line)
        rejected += bool(lines)
        if not lines and not quiet:
            progress.echo(f"{path}: ok")
        progress.advance()
    progress.done()
    if not quiet:
        click.echo(f"{len(paths)} shapes: {len(paths) - rejected} accepted, {rejected} rejected", err=True)
        for check, count in counts.items():
            if count:
                hint = admit_hint(check, most_children=most or None, categories=categories, inputs=paths)
                click.echo(summary_line(check, count, hint), err=True)
    if rejected:
        sys.exit(1)


@click.command("tree-distance")
@click.argument("trees", nargs=-1, required=True, type=click.Path())
@click.option("--quiet", "-q", is_flag=True, help="Print the mean only.")
def tree_distance_command(trees, quiet):
    """HierInsSeg tree edit distance of predicted part trees to ground truth.

    TREES are pairs GT.json PRED.json [GT2.json PRED2.json ...]: JSON trees whose nodes
    have `label` and optional `children` (StructureNet JSON qualifies). Prints per pair
    d(gt, pred), the gt node count and the score d / nodes, then on the last line the
    mean score over the pairs, with 6 decimals. A pair that cannot be read is reported
    on stderr and left out of the mean (exit code 1). Fast: milliseconds per pair.
    """
    if len(trees) % 2:
        raise click.UsageError(f"expected pairs GT PRED, got {len(trees)} paths")
    scores, failed = [], 0
    for gt_path, pred_path in zip(trees[0::2], trees[1::2]):
        try:
            gt, pred = read_tree(gt_path), read_tree(pred_path)
        except InputError as exc:
            failed += 1
            click.echo(f"error: {exc}", err=True)
            continue
        distance, size = tree_distance(gt, pred), tree_size(gt)
        scores.append(distance / size)
        if not quiet:
            click.echo(f"{gt_path} {pred_path}: distance {distance}, gt nodes {size}, score {scores[-1]:.6f}")
    if not scores:
        raise click.ClickException("no pair could be scored")
    click.echo(f"{sum(scores) / len(scores):.6f}")
    if failed:
        sys.exit(1)
