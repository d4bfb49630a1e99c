"""``dsgnet info``, ``dsgnet train`` and ``dsgnet demo``."""

import os
import time

import click

from acapkit.version import __version__
from dsgnet.cli.settings import apply_retain_freed_memory, deterministic_option, retain_freed_memory_option


@click.command()
@click.option("--device", default="cpu", show_default=True, help="Torch device to check (cpu, cuda, cuda:1 ...).")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing; the exit code tells.")
def info(device, quiet):
    """Check the torch setup: versions, the device, and the differentiable ACAP decode.

    Decodes a built-in part with the torch port and with acapkit's numpy decode and
    fails (exit 1) if they differ by more than 1e-5. A few seconds.
    """
    import numpy as np
    import torch

    from acapkit.demo import demo_part
    from acapkit.geometry import acap
    from acapkit.geometry.template import get_template
    from dsgnet.nn.acap_decode import ACAPDecoder

    try:
        dev = torch.device(device)
        torch.zeros(1, device=dev)
    except (RuntimeError, AssertionError) as exc:
        raise click.ClickException(f"device {device}: not available ({exc})") from None
    template = get_template()
    features = acap.encode(demo_part(), template, encoding="reference")
    expected = acap.decode(features)
    decoder = ACAPDecoder().to(dev)
    x = torch.tensor(features[None], dtype=torch.float32, device=dev)
    decoder(x)  # builds the device-side solver once
    t = time.perf_counter()
    got = decoder(x)[0].cpu().double().numpy()
    elapsed = time.perf_counter() - t
    error = float(np.abs(got - expected).max())
    if not quiet:
        click.echo(f"dsgnet {__version__}, torch {torch.__version__}, device {dev}")
        click.echo(f"torch ACAP decode vs numpy: max |diff| {error:.2e} (float32), {elapsed * 1e3:.1f} ms")
    if error > 1e-5:
        raise click.ClickException(f"torch decode differs from numpy by {error:.2e} (> 1e-5)")


@click.command()
@click.argument("shards", type=click.Path())
@click.option("--out", "-o", required=True, type=click.Path(file_okay=False),
              help="Run folder: checkpoint, metrics.jsonl, loss.png.")
@click.option("--steps", default=1000, show_default=True, type=click.IntRange(min=1),
              help="Total optimiser steps (a resumed run stops here too).")
@click.option("--batch-size", default=16, show_default=True, type=click.IntRange(min=1),
              help="Shapes per step (over all processes).")
@click.option("--lr", default=1e-3, show_default=True, help="Adam learning rate at the start.")
@click.option("--lr-decay-epochs", default=5.0, show_default=True, type=click.FloatRange(min=0, min_open=True),
              help="Multiply the learning rate by 0.9 every this many epochs (at least every 100 steps), "
                   "down to 1e-5.")
@click.option("--weight-decay", default=1e-5, show_default=True, type=click.FloatRange(min=0),
              help="Adam's L2 weight decay (the authors').")
@click.option("--seed", default=0, show_default=True, help="Seeds the weights, the batches and the noise.")
@click.option("--device", default="cpu", show_default=True, help="cpu, cuda, cuda:1 ...")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its last checkpoint.")
@click.option("--no-cycle", is_flag=True, help="Ablation: no cycled disentanglement.")
@click.option("--no-edges", is_flag=True, help="Ablation: no relations (no message passing, no edge terms).")
@click.option("--cycle-after", default=200, show_default=True, type=click.IntRange(min=0),
              help="Steps before the cycle's terms join the loss.")
@click.option("--part-vae-first", default=0, show_default=True, type=click.IntRange(min=0),
              help="Cascaded training: this many steps of the part VAE alone before the whole model.")
@click.option("--vertex-parts", default=16, show_default=True,
              help="Leaves per batch whose decoded vertices enter the vertex loss.")
@click.option("--checkpoint-every", default=100, show_default=True, type=click.IntRange(min=1),
              help="Steps between checkpoints.")
@click.option("--eval-every", default=50, show_default=True,
              help="Steps between held-out reconstruction checks (0: never).")
@click.option("--time-limit", default=0.0, help="Stop (with a checkpoint) after this many minutes; 0: no limit.")
@click.option("--cpu-time-limit", default=0.0,
              help="Stop (with a checkpoint) after this many minutes of the process's CPU time, all threads "
                   "together (a fair budget when runs share a machine); 0: no limit.")
@click.option("--threads", default=0, help="Torch CPU threads (0: torch's default, all cores).")
@click.option("--precision", default="float32", show_default=True, type=click.Choice(["auto", "float32", "bfloat16"]),
              help="Products of the part VAE's widest layers while training: bfloat16 (mixed precision, "
                   "float32 weights; 1.1-1.2x a step, a looser fit) or float32; auto: bfloat16 on CPUs with "
                   "bfloat16 arithmetic (AVX-512 BF16, AMX), float32 elsewhere. Evaluation is always float32.")
@click.option("--max-children", type=click.IntRange(min=1), default=None,
              help="Child slots per parent [default: the shards' max_children, 10 for sets written without "
                   "it]; may raise it, not lower it. Each slot widens the child decoders (docs/dsgnet.md).")
@deterministic_option
@retain_freed_memory_option("train")
@click.option("--quiet", "-q", is_flag=True, help="No progress and no summary.")
def train(shards, out, steps, batch_size, lr, lr_decay_epochs, weight_decay, seed, device, resume, no_cycle, no_edges,
          cycle_after, part_vae_first, vertex_parts, checkpoint_every, eval_every, time_limit, cpu_time_limit, threads,
          precision, max_children, deterministic, retain_freed_memory, quiet):
    """Train DSG-Net on the train split of SHARDS (from `acapkit preprocess`).

    Writes into OUT a checkpoint (every --checkpoint-every steps and at the end),
    config.json, metrics.jsonl (one JSON line per step with `loss` and every term) and
    loss.png. The same seed gives the same run; a run stopped and restarted with
    --resume logs every step as an uninterrupted one. Several processes:
    `torchrun --nproc-per-node N dsgnet train ...` (gloo on CPU, NCCL on CUDA).

    The label head and the child slots follow the shards: the label set their manifest
    stores (`acapkit preprocess --semantics`) and its max_children (--max-children);
    the checkpoint records both. A resumed run keeps its own.

    Checked before the first step: the shards' template and format version, a
    non-empty split, no parent with more children than the child slots, labels inside
    the semantics. One run per OUT: while a run holds OUT/.lock, another stops with one
    line and exit code 1, as for any of these checks.
    """
    import torch

    from acapkit.errors import InputError
    from dsgnet.model import Config
    from dsgnet.train.trainer import Options, Run, init_distributed

    if threads:
        torch.set_num_threads(threads)
    options = Options(steps=steps, batch_size=batch_size, lr=lr, lr_decay_epochs=lr_decay_epochs,
                      weight_decay=weight_decay, part_vae_first=part_vae_first, cycle_after=cycle_after, seed=seed,
                      device=device,
                      vertex_parts=vertex_parts, checkpoint_every=checkpoint_every, eval_every=eval_every,
                      time_limit=60.0 * time_limit, cpu_time_limit=60.0 * cpu_time_limit, precision=precision,
                      deterministic=deterministic, retain_freed_memory=retain_freed_memory)
    config = Config(cycle=not no_cycle, edges=not no_edges, max_children=_child_slots(shards, max_children))
    init_distributed(device)
    try:  # holds OUT's lock until the end of run.train() (FolderLocked, an InputError, when another run does)
        run = Run(shards, out, options, config, resume=resume, log=(lambda _m: None) if quiet else click.echo)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    rank0 = run.rank == 0
    show = not quiet and rank0
    first_step = run.step
    todo = max(0, steps - run.step)
    if show:
        n_params = sum(p.numel() for p in run.model.parameters())
        click.echo(f"training on {len(run.data)} shapes of {shards} ({run.data.shards.category}), "
                   f"{len(run.data.vocab)} labels, {run.model.config.max_children} child slots, "
                   f"{n_params / 1e6:.1f}M parameters, {run.world} process(es), device {device} "
                   f"({run.precision}); "
                   f"steps {run.step + 1}..{steps}")
    from acapkit.cli.progress import Progress

    progress = Progress(todo, quiet=not show, label="steps")

    def report(record):
        progress.advance()
        if progress.live:
            progress.label = f"steps  loss {record['loss']:.3f}"

    t0 = time.perf_counter()
    try:
        records = run.train(report)
    except FloatingPointError as exc:
        raise click.ClickException(f"{out}: {exc}") from None
    progress.done()
    if show and records:
        _train_summary(records, out, time.perf_counter() - t0, run.step - first_step)


def _child_slots(shards, asked):
    """The model's child slots: the shards' ``max_children``, or ``asked`` when that is more."""
    from acapkit.errors import InputError
    from acapkit.parts.tree import MAX_CHILDREN
    from acapkit.shards import open_shards

    try:
        needed = open_shards(shards, verify=False).max_children  # the manifest only
    except InputError:  # the run says why, as for any other shards it cannot read
        return MAX_CHILDREN if asked is None else asked
    if asked is not None and asked < needed:
        raise click.UsageError(f"--max-children {asked} is below the {needed} children a parent may have in {shards}")
    return needed if asked is None else asked


def _train_summary(records, out, seconds, steps_run):
    last = records[-1]
    window = records[-min(20, len(records)):]
    rate = sum(r["shapes_per_s"] for r in window) / len(window)
    click.echo(f"{steps_run} steps in {seconds:.0f} s, {rate:.1f} shapes/s (last {len(window)} steps)")
    click.echo(f"{'term':<14}{'first':>12}{'last':>12}")
    for key in ("loss", "geometry", "vertex", "part_recon", "box", "exists", "label", "edges", "cycle_code",
                "cycle_recon"):
        if key in last:  # the cycle's terms start at --cycle-after: "first" is their first step
            first = next(r for r in records if key in r)
            click.echo(f"{key:<14}{first[key]:>12.4g}{last[key]:>12.4g}")
    ev = [r for r in records if "eval_vertex_rms" in r]
    if ev:
        click.echo(f"held-out RMS vertex error: {ev[0]['eval_vertex_rms']:.4g} (step {ev[0]['step']}) -> "
                   f"{ev[-1]['eval_vertex_rms']:.4g} (step {ev[-1]['step']})")
    click.echo(f"run folder: {out} (checkpoint.pt, metrics.jsonl, {os.path.join(out, 'loss.png')})")


@click.command()
@click.option("--out", "out_dir", default="demo", show_default=True, type=click.Path(file_okay=False),
              help="Folder for everything the demo makes.")
@click.option("--steps", default=240, show_default=True, type=click.IntRange(min=1),
              help="Training steps (about half a second each on 2 cores, twice that once the cycle joins).")
@click.option("--workers", default=2, show_default=True, help="Processes for SynChair and preprocessing.")
@deterministic_option
@retain_freed_memory_option("train")
@click.option("--quiet", "-q", is_flag=True, help="Print nothing.")
def demo(out_dir, steps, workers, deterministic, retain_freed_memory, quiet):
    """The main job end to end on a small built-in default (a few minutes on 2 cores).

    \b
    1. the geometry core on a demo part, OUT/part/;
    2. six SynChair shapes, three structures in two geometries (OUT/synchair/),
       preprocessed into shards (OUT/shards/), one decoded back (OUT/decoded/) and all six
       drawn from their features (OUT/shapes.png);
    3. a short DSG-Net training run on the training split (OUT/run/: checkpoint,
       metrics.jsonl, loss.png; the cycle joins for the last third of the steps);
    4. training shapes reconstructed from their codes (each with its own tree), a mix
       (the structure of one, the geometry of another), generated and interpolated
       shapes: meshes, GLB, tree JSON and a picture each in OUT/reconstruct/, OUT/mix/,
       OUT/generate/, OUT/interpolate/.

    A few shapes learned for a few minutes: the run reproduces what it saw, it does not
    generalise. Train on more shapes (`acapkit synchair`, `acapkit preprocess`,
    `dsgnet train`) for that.
    """
    from acapkit.errors import InputError
    from dsgnet.demo import run_demo

    apply_retain_freed_memory(retain_freed_memory)  # for the preprocessing too, not only the training run

    try:
        run_demo(out_dir, steps=steps, workers=workers, log=(lambda _m: None) if quiet else click.echo,
                 deterministic=deterministic, retain_freed_memory=retain_freed_memory)
    except InputError as exc:
        raise click.ClickException(str(exc)) from None
    except OSError as exc:
        raise click.ClickException(f"{exc.filename or out_dir}: cannot write ({exc.strerror})") from None

