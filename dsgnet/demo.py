"""The main job, end to end, on a small built-in default (the README's quick start).

A SynChair subset -> shards (``pipelines.quickstart``: also the geometry core's demo part
and the shapes decoded back from the shards) -> a short DSG-Net training run -> shapes
reconstructed, generated, mixed (structure of one, geometry of another) and
interpolated, with pictures.
"""

import logging
import os

from dsgnet.apps import execute, plan_generate, plan_interpolate, plan_mix, plan_reconstruct
from dsgnet.model import Config
from dsgnet.runs import load_run
from dsgnet.train.trainer import Options, Run
from pipelines.quickstart import run_quickstart

logger = logging.getLogger(__name__)


def run_demo(out_dir, steps=240, workers=2, log=None, deterministic=False, retain_freed_memory=False):
    """Run the chain into ``out_dir``; returns the paths of the pictures (a dict).

    ``log``: one line of text per stage (None: this module's logger, at INFO);
    ``deterministic``, ``retain_freed_memory``: the training run's process-wide settings
    (:class:`~dsgnet.train.trainer.Options`).

    The run learns the demo's training shapes, with the cycle for its last third (it
    doubles the cost of a step, and it is what teaches a geometry code to decode along
    another shape's structure): reconstructions and the mix use training shapes, so they
    show what the model learned, not how it generalises from a handful of shapes.
    """
    log = logger.info if log is None else log
    made = run_quickstart(out_dir, workers=workers, log=log)
    shard_dir = os.path.join(out_dir, "shards")
    run_dir = os.path.join(out_dir, "run")
    options = Options(steps=steps, batch_size=16, eval_every=max(1, steps // 4), checkpoint_every=steps, split="train",
                      cycle_after=2 * steps // 3, deterministic=deterministic,
                      retain_freed_memory=retain_freed_memory)  # fmt: skip
    run = Run(shard_dir, run_dir, options, Config(), resume=True, log=lambda *_: None)
    records = run.train()
    ev = [r for r in records if "eval_vertex_rms" in r]
    log(f"training: {run.step} steps on {len(run.data)} shapes -> {run_dir} (loss {records[0]['loss']:.0f} -> "
        f"{records[-1]['loss']:.0f}; held-out RMS vertex error {ev[0]['eval_vertex_rms']:.3f} -> "
        f"{ev[-1]['eval_vertex_rms']:.3f}; curve {os.path.join(run_dir, 'loss.png')})")  # fmt: skip

    loaded = load_run(run_dir)
    trained = sorted(loaded.shards.split("train"))
    a, b = mix_pair(loaded, trained)
    plans = {
        "reconstruct": plan_reconstruct(loaded, trained[:4]),
        "generate": plan_generate(loaded, 6, seed=0),
        "mix": plan_mix(loaded, a, b),
        "interpolate": plan_interpolate(loaded, a, b, mode="joint", steps=4),
    }
    pictures = {}
    for name, plan in plans.items():
        folder = os.path.join(out_dir, name)
        execute(loaded, plan, folder)
        pictures[name] = os.path.join(folder, f"{plan.command}.png")
        log(f"{name}: {len(plan.items)} shapes -> {folder} ({pictures[name]})")
    return {"quickstart": made, "run": run_dir, "pictures": pictures}


def mix_pair(run, ids):
    """Two shapes of ``ids`` with other structures and other geometries (SynChair metadata), else the first and last."""
    meta = {sid: run.shards.get(sid, features=False, vertices=False).meta for sid in ids}
    for a in ids:
        for b in ids:
            if all(meta[a].get(key) != meta[b].get(key) for key in ("structure", "geometry")):
                return a, b
    return ids[0], ids[-1]
