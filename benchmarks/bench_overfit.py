"""Overfit: does DSG-Net decode each training shape to its own tree?

    python benchmarks/bench_overfit.py [--structures 0-3] [--steps 400] [--batch-size 12] \
        [--no-cycle] [--every 100] [--seed 0] [--lr 1e-3] [--acap-encoding bounded] [--precision float32] [--out DIR] \
        [--results DIR | --no-results]   (writes benchmarks/results/overfit[-nocycle].json)

Builds SynChair shards of four structures x four geometries (12 train shapes), trains
``--steps`` steps on them, and every ``--every`` steps decodes every training shape from
its codes' means *without teacher forcing* (``DSGNet.decode_trees``): the tree score HIS
(0 = the shape's own tree) and the Chamfer distance (CD, x1e-3) to its registered parts,
the number of shapes with HIS exactly 0 and each shape's decoded part count, and the same
for 24 mixes of two training shapes (the structure of A, the geometry of B; scored against
the generator's shape of that structure and geometry). The
issue's target: HIS 0 for at least 11 of 12 and mean CD <= 1.5e-3, with and without the
cycle, for any four structures.
"""

import argparse
import os
import tempfile
import time

import torch
from results import add_options, description_of, figure, write_result

from acapkit.datasets import synchair
from dsgnet.evaluate import evaluate_mix, evaluate_reconstruction
from dsgnet.model import Config
from dsgnet.runs import load_run
from dsgnet.train.trainer import PRECISIONS, Options, Run, resolve_precision
from pipelines.preprocess import preprocess
from pipelines.stages import ACAP_ENCODINGS, Params


def parse_range(text):
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def build_shards(folder, structures, variations=4, acap_encoding=Params.acap_encoding):
    shapes = os.path.join(folder, "shapes")
    synchair.generate(shapes, structures=structures, variations=variations, workers=2)
    params = Params(acap_encoding=acap_encoding)
    preprocess(shapes, os.path.join(folder, "shards"), params, workers=2, log=lambda *_: None)
    return os.path.join(folder, "shards")


def decode_report(run_dir):
    """Free decoding of every training shape: HIS == 0 count, n, mean CD, mean HIS, parts per shape."""
    run = load_run(run_dir)
    result = evaluate_reconstruction(run, split="train", with_emd=False, workers=1)
    rows = result.shapes
    exact = sum(r["his"] == 0 for r in rows)
    cds = [r["cd"] for r in rows if r["cd"] is not None]
    return {"exact": exact, "n": len(rows), "cd": sum(cds) / max(1, len(cds)) if cds else None,
            "his": sum(r["his"] for r in rows) / len(rows), "parts": [r["parts"] for r in rows]}  # fmt: skip


def mix_report(run_dir, pairs=24):
    """Disentanglement on the training shapes: ``(S_A, G_B)`` for pairs of other structure and
    other geometry, decoded against the generator's (structure A, geometry B)."""
    result = evaluate_mix(load_run(run_dir), pairs=pairs, split="train", with_emd=False, workers=1)
    rows = result.shapes
    return {"exact": sum(r["his"] == 0 for r in rows), "n": len(rows),
            "cd": sum(r["cd"] for r in rows) / len(rows)}  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--structures", default="0-3", help="SynChair structures, e.g. 0-3 or 10-13")
    ap.add_argument("--shards", help="existing shards (default: build them)")
    ap.add_argument("--acap-encoding", default=Params.acap_encoding, choices=ACAP_ENCODINGS, help="of the shards built")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=12)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-cycle", action="store_true")
    ap.add_argument("--precision", default=Options.precision, choices=PRECISIONS, help="of training")
    ap.add_argument("--out", help="folder for the shards and the run (default: a temporary one)")
    ap.add_argument("--weight", action="append", default=[], metavar="TERM=W", help="override a loss weight")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a Config field")
    add_options(ap)
    args = ap.parse_args()
    folder = args.out or tempfile.mkdtemp(prefix="bench_overfit_")
    os.makedirs(folder, exist_ok=True)
    shards = args.shards or build_shards(folder, parse_range(args.structures), acap_encoding=args.acap_encoding)
    run_dir = os.path.join(folder, "run_nocycle" if args.no_cycle else "run_cycle")
    options = Options(steps=0, batch_size=args.batch_size, lr=args.lr, seed=args.seed, eval_every=0,
                      checkpoint_every=args.every, precision=args.precision,
                      deterministic=True, retain_freed_memory=True)  # as its recorded figures were measured
    config = Config(cycle=not args.no_cycle)
    for item in args.weight:
        name, _, value = item.partition("=")
        config.weights[name] = float(value)
    for item in args.set:
        name, _, value = item.partition("=")
        setattr(config, name, type(getattr(config, name))(float(value)))
    print(f"shards {shards}; run {run_dir}; cycle {'off' if args.no_cycle else 'on'}; "
          f"precision {resolve_precision(args.precision, 'cpu')}")
    print(f"{'step':>5} {'s':>6} {'loss':>9} {'HIS=0':>6} {'HIS':>6} {'CD x1e-3':>9} {'mix HIS=0':>9} "
          f"{'mix CD':>7}  parts per shape")  # fmt: skip
    t0, resume = time.perf_counter(), False
    for stop in range(args.every, args.steps + 1, args.every):
        options.steps = stop
        run = Run(shards, run_dir, options, config, resume=resume, log=lambda *_: None)
        records = run.train()
        resume = True
        seconds = time.perf_counter() - t0
        rep = decode_report(run_dir)
        mix = mix_report(run_dir)
        cd = "-" if rep["cd"] is None else f"{rep['cd'] * 1e3:.3f}"
        print(f"{stop:>5} {seconds:>6.0f} {records[-1]['loss']:>9.3f} {rep['exact']:>3}/{rep['n']:<2} "
              f"{rep['his']:>6.3f} {cd:>9} {mix['exact']:>6}/{mix['n']:<2} {mix['cd'] * 1e3:>7.3f}  {rep['parts']}",
              flush=True)  # fmt: skip
    print("target: HIS = 0 for >= 11 of 12, mean CD <= 1.5 x1e-3 (mix: the structure of A with the geometry of B)")
    rows = [
        figure(f"shapes decoded to their own tree (HIS 0) of {rep['n']}, step {stop}", rep["exact"], "shapes",
               target=rep["n"] - 1, better="higher"),
        figure(f"mean CD of the decoded training shapes, step {stop}",
               None if rep["cd"] is None else rep["cd"] * 1e3, "x1e-3", target=1.5),
        figure(f"mixes with HIS 0 of {mix['n']}, step {stop}", mix["exact"], "mixes", better="higher"),
        figure(f"mean CD of the mixes, step {stop}", mix["cd"] * 1e3, "x1e-3"),
        figure(f"training time, {stop} steps", seconds, "s"),
    ]  # fmt: skip
    name = "overfit-nocycle" if args.no_cycle else "overfit"
    path = write_result(name, rows, args.results, enabled=not args.no_results, gpu=False,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


if __name__ == "__main__":
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    main()
