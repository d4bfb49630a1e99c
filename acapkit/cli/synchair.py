"""``acapkit synchair``: generate the SynChair benchmark."""

import os
import time

import click

from acapkit.cli.progress import Progress
from acapkit.datasets import synchair
from acapkit.errors import InputError


@click.command("synchair")
@click.option("--out", "out_dir", required=True, help="Folder to write the shapes, the mesh pool and synchair.json to.")
@click.option(
    "--structures",
    default=None,
    help="Structures to generate: ids, ranges or names, comma separated (e.g. 0,5,10-13). Default: all 54.",
)
@click.option(
    "--variations",
    default=synchair.N_VARIATIONS,
    show_default=True,
    type=int,
    help="Geometry variations per structure (geometry ids 0..N-1).",
)
@click.option("--limit", default=None, type=int, help="Write only the first N shapes (by structure, then geometry).")
@click.option("--seed", default=0, show_default=True, type=int, help="Seeds the geometry parameters and the split.")
@click.option(
    "--split",
    "split_rule",
    default="shape",
    show_default=True,
    type=click.Choice(synchair.SPLIT_RULES),
    help="shape: 3:1 train/test over the shapes, every structure and geometry seen in training; geometry: "
    "70 / 10 / 20 % of the geometry ids train / val / test, the same for every structure, so the mix of "
    "two test shapes is a test shape no model saw.",
)
@click.option(
    "--remesh",
    is_flag=True,
    help="Build every part on another tessellation (3458 vertices) instead of the template: the same "
    "surfaces, for testing registration against the known answer.",
)
@click.option(
    "--preview",
    type=click.Path(dir_okay=False),
    default=None,
    help="Also render a PNG grid: rows are structures, columns the first 8 variations.",
)
@click.option(
    "--workers",
    default=min(2, os.cpu_count() or 1),
    show_default=True,
    type=int,
    help="Processes (the output does not depend on it).",
)
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def synchair_command(out_dir, structures, variations, limit, seed, split_rule, remesh, preview, workers, quiet):
    """Generate SynChair: 54 chair structures x N geometric variations, PartNet format.

    Writes into OUT one folder per shape, `s{structure:02d}_g{geometry:04d}/` with
    `result_after_merging.json` and `objs/` (each part the 5402-vertex template box
    deformed: an exact ground-truth registration), the mesh pool `.meshes/` the OBJ files
    are hard links to, and `synchair.json` (structures, parameters, per-shape ids and the
    seeded split, --split). The same arguments give byte-identical files. All
    10,800 shapes take about a minute on 2 cores and 2.8 GB of disk; a preview of all 54
    structures adds about half a minute.
    """
    try:
        ids = None if structures is None else synchair.parse_structures(structures)
        total = len(synchair.plan_shapes(ids, variations, limit))
        progress = Progress(total, quiet, label="shapes")
        summary = synchair.generate(out_dir, ids, variations, limit, seed, remesh, workers,
                                    lambda done, total: progress.advance(done - progress.count),
                                    split=split_rule)  # fmt: skip
        progress.done()
        grid = None
        if preview:
            started = time.perf_counter()
            shapes = synchair.plan_shapes(ids, variations, limit)
            grid = synchair.render_preview(preview, shapes, seed, workers=workers)
            grid += (time.perf_counter() - started,)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        where = exc.filename or out_dir
        raise click.ClickException(f"{where}: cannot write ({exc.strerror or exc})") from None
    if not quiet:
        _print_summary(out_dir, summary, preview, grid)


def _print_summary(out_dir, summary, preview, grid):
    seconds = summary["seconds"]
    rate = summary["shapes"] / seconds if seconds > 0 else 0.0
    click.echo(
        f"wrote {summary['shapes']} shapes ({summary['structures']} structures, {summary['geometries']} "
        f"geometries) to {out_dir} in {seconds:.1f} s ({rate:.0f} shapes/s)"
    )
    linked = summary["objs"] - summary["copied"]
    rows = [
        ("train/val/test", f"{summary['train']} / {summary['val']} / {summary['test']}")
        if summary["val"]
        else ("train / test", f"{summary['train']} / {summary['test']}"),
        ("unique meshes", f"{summary['meshes']} in {os.path.join(out_dir, synchair.POOL_DIR)}"),
        ("part files", f"{summary['objs']} ({linked} hard links, {summary['copied']} copies)"),
        ("bytes written", f"{summary['bytes'] / 1e6:.1f} MB"),
        ("index", os.path.join(out_dir, synchair.INDEX_FILE)),
    ]
    if preview:
        rows.append(("preview", f"{preview} ({grid[0]} rows x {grid[1]} columns, {grid[2]:.1f} s)"))
    for name, value in rows:
        click.echo(f"  {name:<15} {value}")
