"""``acapkit import-parts``: segmented meshes of one's own -> a PartNet shape folder."""

import click

from acapkit.errors import InputError
from acapkit.parts.importer import import_parts
from acapkit.parts.partnet import read_partnet
from acapkit.parts.semantics import CATEGORIES, read_semantics
from acapkit.parts.tree import format_tree, validate_tree


@click.command("import-parts")
@click.argument("source", type=click.Path())
@click.option(
    "-o",
    "--out",
    "out_dir",
    required=True,
    type=click.Path(file_okay=False),
    help="Folder the shape folder goes in (made if missing).",
)
@click.option("--id", "shape_id", default=None, help="The shape folder's name (default: SOURCE's stem).")
@click.option(
    "--category",
    type=click.Choice(CATEGORIES),
    default=None,
    help="Label set whose root label is the tree's root (default: Chair, root `chair`).",
)
@click.option(
    "--semantics",
    "semantics_file",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help="A label set of your own instead (`<id> <full/path> <leaf|subcomponents>` lines).",
)
@click.option(
    "--mapping",
    type=click.Path(exists=True, dir_okay=False),
    default=None,
    help='Each part\'s full label path: JSON {"file or node name": "chair/chair_back/back_surface"} '
    "or `NAME full/label/path` lines. Parts it does not name are skipped.",
)
@click.option("--force", is_flag=True, help="Replace an existing shape folder of that name.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def import_parts_command(source, out_dir, shape_id, category, semantics_file, mapping, force, quiet):
    """Write a PartNet shape folder (result_after_merging.json + objs/) from your own parts.

    SOURCE is a folder with one mesh file per part (OBJ, PLY, STL, OFF, GLB, glTF), the
    file name its label (`seat.obj`) or its label path below the root with `.` or `__`
    between levels (`chair_back.back_surface.obj`); a trailing number numbers duplicates
    (`leg_1.obj`, `leg_2.obj`: two `leg` parts). Or SOURCE is a GLB/glTF scene: each mesh
    node is a part, labelled by its node name below its named parent nodes, transforms
    applied. Plain labels go under the root. Writes OUT/ID atomically (a hidden temporary
    folder, then a rename), then reads it back and prints the tree and, as warnings, what
    `acapkit tree validate` would reject against the label set. Writing costs about what
    reading the meshes does; the summary costs an `acapkit tree show --no-relations` of
    the result (every box fitted), which --quiet skips.
    """
    if category and semantics_file:
        raise click.UsageError("give --category or --semantics, not both")
    warnings = []
    try:
        semantics = read_semantics(semantics_file) if semantics_file else (category or "Chair")
        path = import_parts(source, out_dir, semantics, shape_id, mapping, force, warn=warnings.append)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or out_dir}: cannot write ({exc.strerror or exc})") from None
    if quiet:
        return
    for line in warnings:
        click.echo(f"warning: {line}", err=True)
    try:
        tree = read_partnet(path, semantics)
    except InputError as exc:  # what was written should read back; say so if it does not
        raise click.ClickException(f"{path}: written, but does not read back: {exc.reason}") from None
    problems = validate_tree(tree)
    click.echo(f"wrote {path}: {len(tree.leaves())} parts, {len(tree.nodes())} nodes")
    click.echo(format_tree(tree))
    for problem in problems:
        click.echo(f"warning: {path}: {problem}", err=True)
    category_name = tree.semantics.category
    verdict = "passes" if not problems else f"has {len(problems)} problems for training (warnings above)"
    click.echo(f"against the {category_name} label set: {verdict}", err=True)
