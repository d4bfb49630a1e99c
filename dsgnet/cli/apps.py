"""``dsgnet`` application commands: reconstruct, generate, interpolate, grid, mix, explore, evaluate.

Added to :data:`dsgnet.cli.main` by :mod:`dsgnet.cli`. Each command
parses, calls :mod:`dsgnet.apps` or :mod:`dsgnet.evaluate`, and prints a short table.
"""

import functools
import json
import os
import time

import click

from dsgnet.cli.settings import apply_retain_freed_memory, retain_freed_memory_option

COMMON_HELP = """
Writes into OUT one folder per shape (part meshes part<k>_<label>.ply|obj coloured by
label, shape.glb with all parts, tree.json in StructureNet's format), the captioned
picture <command>.png and summary.json. A, B are shape ids of the shards the run was
trained on (their manifest.json lists them). A few seconds per shape on a CPU.
"""


def app_options(fn):
    """The options every application takes."""
    options = [
        click.option("--out", "-o", required=True, type=click.Path(file_okay=False), help="Output folder (created)."),
        click.option("--format", "fmt", type=click.Choice(["ply", "obj"]), default="ply", show_default=True,
                     help="Per-part mesh format (both with per-vertex label colours)."),
        click.option("--postprocess", is_flag=True,
                     help="Move the decoded leaves to close gaps between adjacent parts and restore symmetries "
                          "(the paper's section 3.5); prints the gaps before and after."),
        click.option("--identity-weight", default=100.0, show_default=True,
                     help="Post-processing: weight of the identity loss (the structure loss has weight 1)."),
        click.option("--max-parts", default=64, show_default=True,
                     help="Stop growing a decoded tree at this many leaves."),
        click.option("--max-depth", default=6, show_default=True, help="Decoded nodes at this depth are leaves."),
        click.option("--shards", type=click.Path(), default=None,
                     help="The run's shards, if they moved (default: the path in RUN/config.json)."),
        click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:1 ..."),
        click.option("--threads", default=0, help="Torch CPU threads (0: torch's default)."),
        retain_freed_memory_option("decode"),
        click.option("--quiet", "-q", is_flag=True, help="Print nothing."),
    ]  # fmt: skip
    for option in reversed(options):
        fn = option(fn)
    return fn


#: --prior: where generated codes come from (dsgnet.apps.prior.PRIORS, which imports torch).
prior_option = click.option(
    "--prior",
    type=click.Choice(["standard", "fitted"]),
    default="fitted",
    show_default=True,
    help="fitted: the Gaussian with the mean and covariance of the training shapes' codes (the first "
    "time after each checkpoint it encodes up to 1000 of them, 7 s for 324 on 2 cores, and keeps the fit "
    "in RUN/prior.npz), whose draws stay near the few directions the codes "
    "span; standard: z ~ N(0, I), the paper's, which after hours rather than days of training gives "
    "fewer, more averaged structures (docs/train-and-apply.md).",
)


def _fail_cleanly(fn):
    """Turn InputError into one line and exit 1."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from acapkit.errors import InputError

        try:
            return fn(*args, **kwargs)
        except InputError as exc:
            raise click.ClickException(str(exc)) from None

    return wrapper


def _load(run_dir, shards, device, threads, retain_freed_memory):
    import torch

    from dsgnet.runs import load_run

    apply_retain_freed_memory(retain_freed_memory)
    if threads:
        torch.set_num_threads(threads)
    return load_run(run_dir, shards=shards, device=device)


def _run_plan(make_plan, run_dir, out, fmt, postprocess, identity_weight, max_parts, max_depth, shards, device, threads,
              retain_freed_memory, quiet):  # fmt: skip
    from acapkit.cli.progress import Progress
    from dsgnet import apps

    t0 = time.perf_counter()
    run = _load(run_dir, shards, device, threads, retain_freed_memory)
    plan = make_plan(run)
    progress = Progress(len(plan.items), quiet=quiet, label="shapes")
    written = apps.execute(run, plan, out, fmt=fmt, postprocess=postprocess, pp_weights=(1.0, identity_weight),
                           max_parts=max_parts, max_depth=max_depth, progress=progress.advance)  # fmt: skip
    progress.done()
    if not quiet:
        _print_written(written, postprocess)
        click.echo(f"{len(written)} shapes in {time.perf_counter() - t0:.1f} s -> {out} "
                   f"({plan.command}.png, summary.json)")  # fmt: skip


def _print_written(written, postprocess):
    header = f"{'shape':<22}{'kind':<9}{'parts':>6}"
    if postprocess:
        header += f"{'ADJ':>6}{'gap before':>12}{'gap after':>11}{'sym before':>12}{'sym after':>11}"
    click.echo(header)
    for w in written:
        line = f"{w.item.name:<22}{w.item.kind:<9}{w.geometry.n_parts:>6}"
        if w.postprocess:
            p = w.postprocess
            line += (f"{p['adjacent_pairs']:>6}{p['gap_before']['mean']:>12.4f}{p['gap_after']['mean']:>11.4f}"
                     f"{p['symmetry_before']['mean']:>12.4f}{p['symmetry_after']['mean']:>11.4f}")  # fmt: skip
        click.echo(line)
    if postprocess:
        click.echo("gaps: mean closest-point distance over ADJ pairs; sym: mean |reflect(c_a) - c_b| over "
                   "REF_SYM pairs (shape units)")  # fmt: skip


@click.command(help="Reconstruct stored shapes from their codes' means, beside the inputs.\n" + COMMON_HELP)
@click.argument("run", type=click.Path())
@click.argument("shape_ids", nargs=-1, required=True)
@app_options
@_fail_cleanly
def reconstruct(run, shape_ids, **opts):
    from dsgnet import apps

    _run_plan(lambda r: apps.plan_reconstruct(r, list(shape_ids)), run, **opts)


@click.command(help="Generate new shapes, their codes z_s, z_g drawn from --prior.\n" + COMMON_HELP)
@click.argument("run", type=click.Path())
@click.option("--n", "n", default=8, show_default=True, help="Number of shapes.")
@click.option("--seed", default=0, show_default=True, help="Seeds the codes (the same seed, the same shapes).")
@prior_option
@app_options
@_fail_cleanly
def generate(run, n, seed, prior, **opts):
    from dsgnet import apps

    if n < 1:
        raise click.ClickException(f"--n: need at least 1 shape, got {n}")
    _run_plan(lambda r: apps.plan_generate(r, n, seed, prior), run, **opts)


@click.command(help="Interpolate from A to B: both codes (joint), or one code with the other kept at A's.\n"
              + COMMON_HELP)  # fmt: skip
@click.argument("run", type=click.Path())
@click.argument("a")
@click.argument("b")
@click.option(
    "--mode",
    type=click.Choice(["joint", "structure", "geometry"]),
    default="joint",
    show_default=True,
    help="joint: z_s and z_g together; structure: z_s only (A's geometry); geometry: z_g only.",
)
@click.option("--steps", default=5, show_default=True, help="Decoded shapes, both ends included.")
@app_options
@_fail_cleanly
def interpolate(run, a, b, mode, steps, **opts):
    from dsgnet import apps

    _run_plan(lambda r: apps.plan_interpolate(r, a, b, mode, steps), run, **opts)


@click.command(help="The paper's K x K disentangled grid: rows interpolate the structure code, columns the "
                   "geometry code; A top left, B bottom right.\n" + COMMON_HELP)  # fmt: skip
@click.argument("run", type=click.Path())
@click.argument("a")
@click.argument("b")
@click.option("--size", default=4, show_default=True, help="K: rows and columns.")
@app_options
@_fail_cleanly
def grid(run, a, b, size, **opts):
    from dsgnet import apps

    _run_plan(lambda r: apps.plan_grid(r, a, b, size), run, **opts)


@click.command(help="Disentangled reconstruction: the structure of A with the geometry of B. On SynChair "
                   "shards the generator's ground truth is drawn beside it.\n" + COMMON_HELP)  # fmt: skip
@click.argument("run", type=click.Path())
@click.option("--structure", "a", required=True, help="A: the shape whose structure code is used.")
@click.option("--geometry", "b", required=True, help="B: the shape whose geometry code is used.")
@app_options
@_fail_cleanly
def mix(run, a, b, **opts):
    from dsgnet import apps

    _run_plan(lambda r: apps.plan_mix(r, a, b), run, **opts)


@click.command(help="Keep one of A's codes and sample the other from --prior.\n" + COMMON_HELP)
@click.argument("run", type=click.Path())
@click.argument("a")
@click.option(
    "--fix",
    type=click.Choice(["structure", "geometry"]),
    default="structure",
    show_default=True,
    help="Which code of A to keep.",
)
@click.option("--n", "n", default=6, show_default=True, help="Samples of the other code.")
@click.option("--seed", default=0, show_default=True)
@prior_option
@app_options
@_fail_cleanly
def explore(run, a, fix, n, seed, prior, **opts):
    from dsgnet import apps

    _run_plan(lambda r: apps.plan_explore(r, a, fix, n, seed, prior), run, **opts)


@click.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path())
@click.option(
    "--benchmark",
    "-b",
    required=True,
    type=click.Choice(["synchair-mix", "reconstruction", "generation"]),
    help="synchair-mix: paper Table 2; reconstruction: Table 1 layout; generation: coverage / quality.",
)
@click.option("--pairs", default=100, show_default=True, help="synchair-mix: test pairs (A, B).")
@click.option(
    "--n",
    "n",
    default=None,
    type=int,
    help="generation: samples (default 1000); reconstruction: N test shapes drawn at random with --seed (default all).",
)
@click.option("--points", default=2048, show_default=True, help="Points sampled per shape for CD / EMD.")
@click.option("--no-emd", is_flag=True, help="Skip EMD (exact EMD costs 1-7 s per shape at 2048 points).")
@click.option(
    "--split",
    type=click.Choice(["test", "train", "val", "all"]),
    default="test",
    show_default=True,
    help="The shapes: pairs, shapes to reconstruct, or generation's references.",
)
@click.option(
    "--seed",
    default=0,
    show_default=True,
    help="Seeds the pairs, reconstruction's draw of --n shapes, generation's samples and test-set halves.",
)
@prior_option
@click.option("--synchair-seed", default=0, show_default=True, help="The seed the SynChair set was generated with.")
@click.option("--max-parts", default=64, show_default=True, help="Stop growing a decoded tree at this many leaves.")
@click.option("--max-depth", default=6, show_default=True, help="Decoded nodes at this depth are leaves.")
@click.option("--workers", default=2, show_default=True, help="Processes for EMD, threads for coverage / quality.")
@click.option(
    "--out",
    "-o",
    type=click.Path(dir_okay=False),
    default=None,
    help="JSON file for the table (default evaluate-<benchmark>.json here).",
)
@click.option("--shards", type=click.Path(), default=None, help="The runs' shards, if they moved.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--threads", default=0, help="Torch CPU threads (0: torch's default).")
@retain_freed_memory_option("decode")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing; still writes the JSON.")
@_fail_cleanly
def evaluate(runs, benchmark, pairs, n, points, no_emd, split, seed, prior, synchair_seed, max_parts, max_depth,
             workers, out, shards, device, threads, retain_freed_memory, quiet):  # fmt: skip
    """Benchmark one or more runs (one table row each: the ablations side by side).

    Shapes are compared on --points points sampled uniformly by area on their part
    meshes. CD: squared distances, mean of the two directions, printed x1e-3 (as the
    paper). EMD: exact optimal matching, mean Euclidean distance, printed x1e-2. HIS:
    tree distance of the decoded tree to the ground truth's over its size.

    \b
    synchair-mix    decode (S_A, G_B) for --pairs test pairs against SynChair's
                    generator (A's structure, B's geometry); 1-7 s a pair with EMD.
    reconstruction  each test shape from its own codes vs its registered parts.
    generation      --n samples (default 1000) vs the test shapes: coverage and
                    quality (lower is better) under CD and HIS; 1000 in a few minutes.

    Below the runs, baselines on the same shapes, points and seeds (no model; EMD
    on them too unless --no-emd): synchair-mix: the sampling floor (the truth against
    a second point sample of itself), copy A and copy B (a source returned unchanged);
    reconstruction: the sampling floor, the stored features decoded and, on SynChair,
    the registered parts against the generator's surface; generation: one random half
    of the test set against the other. CD/floor: CD over the sampling floor's.
    """
    from acapkit.io.atomic import write_atomic
    from dsgnet import evaluate as ev

    results = []
    limits = (max_parts, max_depth)
    scored = {}  # shards folder -> baselines: runs on the same shards share them
    for run_dir in runs:
        run = _load(run_dir, shards, device, threads, retain_freed_memory)
        baselines = scored.get(run.shards.folder, True)
        if benchmark == "synchair-mix":
            res = ev.evaluate_mix(run, pairs, points, seed, synchair_seed, not no_emd, limits, split, workers,
                                  baselines=baselines)  # fmt: skip
        elif benchmark == "reconstruction":
            res = ev.evaluate_reconstruction(run, n, points, not no_emd, limits, split, workers, seed=seed,
                                             synchair_seed=synchair_seed, baselines=baselines)  # fmt: skip
        else:
            res = ev.evaluate_generation(run, n or 1000, points, seed, limits, workers, split, prior=prior,
                                         baselines=baselines)  # fmt: skip
        scored.setdefault(run.shards.folder, res.baselines)
        results.append(res)
    out = out or f"evaluate-{benchmark}.json"
    settings = {"split": split, "pairs": pairs, "n": n, "seed": seed, "prior": prior, "synchair_seed": synchair_seed,
                "emd": not no_emd, "max_parts": max_parts, "max_depth": max_depth}  # fmt: skip
    text = json.dumps(ev.report(benchmark, results, points, settings), indent=1) + "\n"
    write_atomic(out, lambda fh: fh.write(text))
    if not quiet:
        click.echo(f"{benchmark}: {points} points per shape, CD on squared distances")
        click.echo(ev.format_table(*ev.table_rows(benchmark, results, results[0].baselines)))
        click.echo(f"-> {os.path.abspath(out)}")
