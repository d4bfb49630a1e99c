"""`acapkit preprocess` and `acapkit demo` (they compose the layers, so they live here).

They join the `acapkit` command line through the ``acapkit.commands`` entry points
(setup.cfg), and :data:`main` groups them for ``python -m pipelines``.
"""

import click

from acapkit.cli.progress import Progress
from acapkit.cli.rejections import admit_hint
from acapkit.cli.tree import MAX_CHILDREN_HELP, SEMANTICS_HELP
from acapkit.errors import InputError
from acapkit.parts.semantics import load_label_set
from acapkit.parts.tree import MAX_CHILDREN
from acapkit.shards import WriteError
from pipelines import executors
from pipelines.preprocess import SHARD_MB, preprocess
from pipelines.splits import read_splits
from pipelines.stages import ACAP_ENCODINGS, Params

#: Exit status when an output cannot be written (sysexits' EX_IOERR); bad input exits 1.
WRITE_FAILED = 74


@click.command(name="preprocess")
@click.argument("input_dir", type=click.Path(file_okay=False))
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder for the shards.")
@click.option("--workers", type=click.IntRange(min=1), default=None, help="Local processes [default: all cores].")
@click.option("--resume/--no-resume", default=True, show_default=True,
              help="Reuse finished work from OUT/.cache (resuming is the default; --no-resume drops it).")
@click.option("--executor", type=click.Choice(executors.EXECUTORS), default="local", show_default=True)
@click.option("--scheduler", default=None, help="Dask scheduler address (with --executor dask), e.g. tcp://host:8786.")
@click.option("--category", default=None, help="Label set (Chair, Table, StorageFurniture, Lamp, SynChair), and "
              "the shapes to write from a folder of several categories (the others are skipped) "
              "[default: guessed from each shape's root; a folder of several categories is refused].")
@click.option("--semantics", "semantics_spec", metavar="FILE|NAME", default=None,
              help=SEMANTICS_HELP + " Replaces --category (a shard set holds one category: shapes of "
              "another root are skipped); the manifest stores the set's text.")
@click.option("--max-children", default=MAX_CHILDREN, show_default=True, type=click.IntRange(min=1),
              help=MAX_CHILDREN_HELP + " Stored in the manifest; `dsgnet train` sizes its model from it.")
@click.option("--split", "split_paths", multiple=True, type=click.Path(exists=True),
              help="Train/val/test split to use: a JSON file {\"train\": [ids], \"val\": [...], \"test\": [...]}, "
              "an id list one id a line whose name starts with train, val or test (the authors' "
              "train_no_other_less_than_10_parts.txt), or a folder of such lists; may be given several times. "
              "Shapes not listed keep the default (a seeded hash: 3 in 4 train, else test).")
@click.option("--shard-size-mb", "shard_mb", type=click.FloatRange(min=0, min_open=True), default=SHARD_MB,
              show_default=True, help="Start a new shard before a shape that would take the part arrays "
              "past this many MiB (at most 256 shapes per shard either way).")
@click.option("--repair", is_flag=True, help="Clean and isotropically remesh each part before registering it "
              "(pymeshlab, GPL: pip install 'acapkit[remesh]'); about a second more per part.")
@click.option("--acap-encoding", type=click.Choice(ACAP_ENCODINGS), default="bounded", show_default=True,
              help="bounded: the authors' one-ring fits, corrected where needed to decode back within 2.5e-3 of "
              "each part's diagonal (as far as that reflects no gradient; the summary lists parts over 5e-3); "
              "reference: the fits alone, as the authors' released features (off by up to an edge length "
              "at sharp creases); exact: corrected to decode back to 1e-12, which models fit closer on their "
              "training shapes but generalised worse in one SynChair run (docs/benchmarks.md). A correction "
              "costs 0.05-0.2 s a part.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def preprocess_command(input_dir, out_dir, workers, resume, executor, scheduler, category, semantics_spec,
                       max_children, split_paths, shard_mb, repair, acap_encoding, quiet):
    """Turn PartNet-format shape folders into HDF5 shards for training.

    INPUT_DIR holds one folder per shape (result_after_merging.json or result.json plus
    objs/ or textured_objs/), as PartNet, PartNet-Mobility and `acapkit synchair` write
    them. A shard set holds one category: over a folder of several, --category chooses
    which to write. Stages per shape: read and fit
    every node's OBB, filter (with reasons), register the template onto every leaf (a
    leaf that already has the template's topology is taken as is), encode ACAP
    features, detect relations. Writes OUT/shard-*.h5, OUT/manifest.json,
    OUT/rejections.jsonl and OUT/summary.json. The summary says what would admit the
    rejected shapes: --max-children N, or for labels outside the category's,
    `acapkit semantics INPUT_DIR -o labels.txt`, then --semantics labels.txt.

    Every shape's result is cached under a hash of its files and the parameters, so a run
    stopped at any moment restarts where it was, and an unchanged re-run rewrites
    byte-identical shards. About 1-2 s per registered part per core; template-topology
    parts (SynChair) cost milliseconds (about 0.2 s where a correction is tried).

    Exits 1 on bad input, 74 when an output cannot be written (a full disk): the work
    finished so far is kept, and the same command resumes from it. A second run into the
    same OUT while one is writing it is refused.
    """
    if executor == "dask" and not scheduler:
        raise click.UsageError("--executor dask needs --scheduler ADDRESS")
    if category and semantics_spec:
        raise click.UsageError("give --category or --semantics, not both")
    if repair:
        from acapkit.extras import MissingExtra, require

        try:  # before any work: one line, not one rejection per part
            require("pymeshlab", "remesh", "--repair")
        except MissingExtra as exc:
            raise click.ClickException(str(exc)) from None
    bars = []  # made once the shapes to process are known
    try:
        splits = read_splits(split_paths)
        semantics = load_label_set(semantics_spec) if semantics_spec else None
        params = Params(category=category, repair=repair, acap_encoding=acap_encoding, semantics=semantics,
                        max_children=max_children)  # fmt: skip
        summary = preprocess(
            input_dir, out_dir, params, workers=workers, executor=executor, scheduler=scheduler,
            progress=lambda outcome: bars[0].advance(),
            log=None if quiet else (lambda line: bars[0].echo(line, err=True)), shard_mb=shard_mb, resume=resume,
            splits=splits, on_start=lambda total: bars.append(Progress(total, quiet, label="shapes")),
        )  # fmt: skip
        bars[0].done()
    except WriteError as exc:
        raise _WriteFailed(f"{exc}; finished work is kept: run again (--resume) once there is room") from None
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or out_dir}: {exc.strerror}") from None
    if not quiet:
        _print_summary(summary, out_dir, input_dir)
    if summary["shapes_written"] == 0:
        removed = "; the previous run's shard set was removed" if summary.get("removed_previous_set") else ""
        raise click.ClickException(f"{input_dir}: no shape was accepted (see {out_dir}/rejections.jsonl){removed}")


class _WriteFailed(click.ClickException):
    """An output could not be written (a full disk): the input is fine, retry with room."""

    exit_code = WRITE_FAILED


def _listed(parts, shown=5):
    """``shape[part], ...`` for the first few parts of a summary list, or 0."""
    if not parts:
        return 0
    names = ", ".join(f"{p['shape_id']}[{p['part']}]" for p in parts[:shown])
    return f"{len(parts)}: {names}" + (f" and {len(parts) - shown} more" if len(parts) > shown else "")


def _rejected_rows(s, input_dir):
    """``rejected: CHECK`` rows: the shapes with that reason, and what would admit them."""
    rows = []
    for check, count in s.get("shapes_with_reason", s["shapes_rejected"]).items():
        hint = admit_hint(check, s.get("rejected_most_children"), s.get("rejected_label_sets", ()), [input_dir])
        value = f"{count} shape{'' if count == 1 else 's'}"
        rows.append((f"rejected: {check}", f"{value} ({hint})" if hint else value))
    return rows


def _print_summary(s, out_dir, input_dir):
    rows = [
        ("shapes in", s["shapes_in"]),
        ("written", f"{s['shapes_written']} ({s['parts_written']} parts, {s['shards']} shards)"),
        ("from cache", s["shapes_from_cache"]),
    ]
    rows += [(f"skipped: {k}", v) for k, v in s.get("shapes_skipped", {}).items()]
    rows += _rejected_rows(s, input_dir)
    rows.append(("parts registered", f"{s['parts_registered']} (+{s['parts_template_topology']} template topology)"))
    if s["registration_chamfer_percentiles"]:
        p = s["registration_chamfer_percentiles"]
        rows.append(("chamfer / diag", f"p50 {p['p50']:.2e}  p90 {p['p90']:.2e}  max {p['p100']:.2e}"))
    rows.append(("inverted triangles", s["inverted_triangles"]))
    if s.get("acap_roundtrip"):
        rt = s["acap_roundtrip"]
        rows.append(("ACAP round trip / diag", f"mean {rt['mean']:.1e}  max {rt['max']:.1e}"))
    rows.append(("round trip over 5e-3", _listed(s.get("parts_over_round_trip_limit", []))))
    rows.append(("parts that fold", _listed(s.get("parts_folded", []))))
    rows.append(("parts one box cannot fit", _listed(s.get("parts_not_fitted", []))))
    rows += [(f"time: {k}", f"{v:.1f} s") for k, v in s["stage_seconds"].items()]
    rows += [("time: write shards", f"{s['write_seconds']:.1f} s"), ("wall time", f"{s['wall_seconds']:.1f} s")]
    width = max(len(k) for k, _ in rows)
    click.echo(f"preprocess -> {out_dir}")
    for key, value in rows:
        click.echo(f"  {key:<{width}}  {value}")


@click.command()
@click.option("--out", "out_dir", default="demo", show_default=True, type=click.Path(file_okay=False),
              help="Folder for everything the demo makes.")
@click.option("--workers", type=int, default=2, show_default=True, help="Processes for SynChair and preprocessing.")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors.")
def demo(out_dir, workers, quiet):
    """The geometry half of the main job on a small built-in default (about a minute, no torch).

    `dsgnet demo` runs all of it: this, then training and generated shapes.

    1. the geometry core on a demo part (a curved chair leg on the template): OBB, ACAP
       encode and decode, OUT/part/demo.png;
    2. six SynChair shapes (one per chosen structure), OUT/synchair/ and a preview
       OUT/synchair.png;
    3. `acapkit preprocess` of them into OUT/shards/;
    4. one shape decoded back from its shards: OUT/decoded/ (part meshes coloured by
       label, the merged shape, a PNG).
    """
    from pipelines.quickstart import run_quickstart

    try:
        run_quickstart(out_dir, workers=workers, log=(lambda line: None) if quiet else click.echo)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or out_dir}: cannot write ({exc.strerror})") from None


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main():
    """pipelines: the staged preprocessing (the same commands as `acapkit preprocess|demo`)."""


main.add_command(preprocess_command)
main.add_command(demo)
