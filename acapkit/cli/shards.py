"""Shard commands: inspect, export, import-dsgnet."""

import json
import sys

import click

from acapkit import shards
from acapkit.cli.progress import Progress
from acapkit.errors import InputError

quiet_option = click.option("--quiet", "-q", is_flag=True, help="Print nothing but errors and problems.")


@click.command()
@click.argument("shards_dir", metavar="SHARDS", type=click.Path())
@click.option("--verify/--no-verify", default=True, show_default=True,
              help="Check every shard file against the sha256 in manifest.json.")  # fmt: skip
@click.option("--feature-parts", default=4096, show_default=True, type=int,
              help="Read at most this many parts (evenly spread) for the feature ranges.")  # fmt: skip
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of tables.")
@quiet_option
def inspect(shards_dir, verify, feature_parts, as_json, quiet):
    """Summarise a shard set and verify its checksums.

    Reads SHARDS/manifest.json and the shards: counts (shapes, parts, nodes, per split),
    the label histogram, per-channel feature ranges, registration error percentiles
    (relative to each part's diagonal) and, with --verify, the sha256 of every shard.
    A shard that is missing, corrupted or truncated is listed and the exit code is 1.
    Verification reads every byte (about 1 s per GB); the rest reads a sample.
    """
    try:
        ds = shards.open_shards(shards_dir, verify=False)  # verified below, every shard reported
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    problems = ds.verify() if verify else []
    bad = {k for k, s in enumerate(ds.manifest["shards"]) if s["file"] in {f for f, _ in problems}}
    stats = shards.summarize(ds, skip_shards=bad, feature_parts=feature_parts)
    problems += [(f, f"unreadable ({why})") for f, why in stats["unreadable"]]
    ds.close()
    header = {k: ds.manifest.get(k) for k in ("format_version", "category", "semantics", "template_sha256",
                                              "feature_dtype", "compression")}  # fmt: skip
    if as_json:
        out = {**header, "shards": len(ds.manifest["shards"]), "verified": verify,
               "problems": [{"file": f, "reason": why} for f, why in problems], **stats}  # fmt: skip
        del out["unreadable"]
        click.echo(json.dumps(out, indent=1))
    else:
        for f, why in problems:
            click.echo(f"{shards_dir}: {f}: {why}", err=True)
        if not quiet:
            click.echo(format_summary(shards_dir, header, ds.manifest, stats, verify, problems))
    if problems:
        sys.exit(1)


def format_summary(path, header, manifest, stats, verified, problems):
    """The text report of ``acapkit inspect``."""
    n = len(manifest["shards"])
    lines = [
        f"{path}: format {header['format_version']}, {header['category']} (semantics {header['semantics']}), "
        f"template {str(header['template_sha256'])[:12]}, features {header['feature_dtype']}, "
        f"compression {header['compression']}",
        f"  {n} shards, {stats['shapes']} shapes, {stats['parts']} parts, {stats['nodes']} nodes"
        + (f" (of {manifest.get('shapes')} shapes listed)" if stats["shapes"] != manifest.get("shapes") else ""),
        "  split: " + ", ".join(f"{k} {v}" for k, v in stats["split_counts"].items()),
    ]
    if verified:
        lines.append(f"  sha256: {n - len(problems)} of {n} shards match")
    if stats["labels"]:
        width = max(len(label) for label in stats["labels"])
        lines.append("labels (parts):")
        lines += [f"  {label:<{width}}  {count:6d}" for label, count in stats["labels"].items()]
    features = stats["features"]
    if features["channels"]:
        how = f"sampled {features['parts_read']} of {stats['parts']}" if features["sampled"] else "all"
        lines.append(f"feature ranges ({how} parts):")
        lines.append(f"  {'channel':8s} {'min':>11s} {'max':>11s} {'mean':>11s}")
        for c, r in features["channels"].items():
            lines.append(f"  {c:8s} {r['min']:11.4g} {r['max']:11.4g} {r['mean']:11.4g}")
    reg = stats["registration"]
    if reg:
        lines.append("registration (distances over the part diagonal):")
        for key in shards.ERROR_KEYS:
            if key in reg:
                r = reg[key]
                lines.append(f"  {key:14s} n {r['count']:6d}  p50 {r['p50']:.3g}  p90 {r['p90']:.3g}  "
                             f"p99 {r['p99']:.3g}  max {r['max']:.3g}")  # fmt: skip
        if "inverted_triangles" in reg:
            r = reg["inverted_triangles"]
            lines.append(f"  inverted triangles: {r['total']} in total, {r['parts_with_any']} of {r['count']} "
                         "parts have any")  # fmt: skip
        if "min_det" in reg:
            lines.append(f"  min det: {reg['min_det']['min']:.3g}")
    return "\n".join(lines)


@click.command()
@click.argument("shards_dir", metavar="SHARDS", type=click.Path())
@click.argument("shape_id")
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Folder to write to.")
@click.option("--format", "fmt", type=click.Choice(["obj", "ply", "glb"]), default="obj", show_default=True)
@click.option("--registered", is_flag=True,
              help="Write the stored registered vertices instead of decoding the features.")  # fmt: skip
@click.option("--no-image", is_flag=True, help="Skip the PNG render.")
@quiet_option
def export(shards_dir, shape_id, out_dir, fmt, registered, no_image, quiet):
    """Decode one shape of SHARDS into coloured part meshes, the merged shape and a PNG.

    The stored ACAP features are decoded on the template (one batched solve) and placed
    at the stored part centres. Writes into OUT: `<id>_part<k>_<label>.<fmt>` per part
    (coloured by its label), `<id>.<fmt>` (all parts), `<id>.png` and `<id>.json` (per
    part: label, colour, decode error against the registered vertices). About a second.
    """
    from acapkit.shards.export import export_shape

    try:
        with shards.open_shards(shards_dir) as ds:
            result = export_shape(ds, shape_id, out_dir, fmt, "registered" if registered else "decoded",
                                  image=not no_image)  # fmt: skip
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or out_dir}: cannot write ({exc.strerror or exc})") from None
    if not quiet:
        n = len(result["parts"])
        click.echo(f"wrote {len(result['files'])} files to {out_dir}: {n} parts, the merged shape"
                   + ("" if no_image else ", a PNG") + " and the index JSON")  # fmt: skip
        click.echo(f"decode vs registered vertices: max {result['decode_error_max']:.2e} of the part diagonal")


@click.command("import-dsgnet")
@click.argument("input_dir", metavar="INPUT", type=click.Path())
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False), help="Shard folder to write.")
@click.option("--category", default="Chair", show_default=True, help="Semantics of the labels.")
@click.option(
    "--split",
    type=click.Choice(["hash", "train"]),
    default="hash",
    show_default=True,
    help="hash: a quarter of the ids (by sha256 of the id) test, the rest train; train: all train.",
)
@click.option("--shapes-per-shard", default=256, show_default=True, type=int)
@click.option("--feature-dtype", type=click.Choice(["float32", "float16"]), default="float32", show_default=True)
@quiet_option
def import_dsgnet_command(input_dir, out_dir, category, split, shapes_per_shard, feature_dtype, quiet):
    """Convert the DSG-Net authors' processed data into shards.

    INPUT holds per shape `<id>.json` (hierarchy with node ids) and `<id>.npz` (LOGR,
    S, partsV, box; one row per node id). Leaves become parts; features are LOGR then S
    (our channel order). A shape that cannot be converted is reported on stderr and
    skipped (exit code 1); the others are written. Each shape is decoded once to record
    how well its features reproduce partsV: about 3 ms per part.
    """
    from acapkit.shards.authors import find_shapes, import_dsgnet

    try:
        progress = Progress(len(find_shapes(input_dir)), quiet, label="shapes")
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    try:
        manifest, skipped = import_dsgnet(input_dir, out_dir, category, split, shapes_per_shard, feature_dtype,
                                          lambda shape_id, error: progress.advance())  # fmt: skip
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    finally:
        progress.done()
    for sid, reason in skipped:
        click.echo(f"skipped {sid}: {reason}", err=True)
    if not quiet:
        counts = ", ".join(f"{k} {v}" for k, v in manifest["split_counts"].items() if v)
        click.echo(f"wrote {out_dir}: {manifest['shapes']} shapes, {manifest['parts']} parts in "
                   f"{len(manifest['shards'])} shards ({counts}); {len(skipped)} skipped")  # fmt: skip
    if skipped:
        sys.exit(1)

