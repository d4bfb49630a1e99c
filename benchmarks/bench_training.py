"""Training throughput: the batched, level-by-level path against the per-shape reference.

    python benchmarks/bench_training.py [--shards SHARDS] [--batch-size 16] [--steps 5] [--results DIR | --no-results]

Measures optimiser steps (forward, backward, Adam) on the train split at the default
network size: shapes/s of the batched path with and without the cycle, of the per-shape
recursion (the authors' way; no cycle, which it does not implement), their ratio, and
the process's peak memory, and the floating-point work of a step (torch's flop counter:
matrix products, forward and backward) with the rate it ran at, against the rate of the
network's largest layer alone. The batched rows run four times, each adding one change:
glibc's default allocation (large blocks unmapped when freed, so each step faults in
fresh pages) and scipy's sparse products; ``dsgnet.train.allocator.retain_freed_memory`` as training
uses it; the sparse products in ``dsgnet.nn.sparse_matmul``'s compiled kernel (numba); the widest
layers in bfloat16 (``dsgnet.nn.WideLinear``) where the CPU has bfloat16 arithmetic,
as ``dsgnet train --precision auto`` runs there (the third row is the default, float32).
Without --shards it
first builds shards of 48 SynChair shapes (every 9th structure, 8 geometries) in a
temporary folder (a few minutes).
"""

import argparse
import contextlib
import os
import resource
import tempfile
import time

import torch
from results import add_options, description_of, figure, write_result
from torch.utils.flop_counter import FlopCounterMode

from acapkit.datasets import synchair
from dsgnet import recursive as reference
from dsgnet.data import TreeDataset, collate
from dsgnet.model import Config, DSGNet
from dsgnet.nn import sparse_matmul as csr
from dsgnet.train import allocator as memory
from dsgnet.train.trainer import batch_indices, pair_items, resolve_precision
from pipelines.preprocess import preprocess
from pipelines.stages import Params


def build_shards(folder):
    synchair.generate(os.path.join(folder, "shapes"), structures=list(range(0, 54, 9)), variations=8, workers=2)
    preprocess(os.path.join(folder, "shapes"), os.path.join(folder, "shards"), Params(), workers=2, log=lambda *_: None)
    return os.path.join(folder, "shards")


def time_steps(step, steps):
    """Seconds a step, and page faults and kernel seconds a step, of steps ``1..steps``
    after a warm-up pass over the same steps.

    The warm-up fills caches and compiles, and grows the heap to the largest of these
    batches, as the first hundred steps of a run do: untimed, a step whose batch is the
    largest so far faults in fresh pages (half a second on a cycle step).
    """
    for s in range(1, steps + 1):
        step(s)
    r, t = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for s in range(1, steps + 1):
        step(s)
    elapsed, r2 = time.perf_counter() - t, resource.getrusage(resource.RUSAGE_SELF)
    return elapsed / steps, (r2.ru_minflt - r.ru_minflt) / steps, (r2.ru_stime - r.ru_stime) / steps


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shards")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--reference-steps", type=int, default=2)
    add_options(ap)
    args = ap.parse_args()
    shards = args.shards or build_shards(tempfile.mkdtemp(prefix="bench_training_"))
    data = TreeDataset(shards)
    mean, std = data.feature_stats()
    B = args.batch_size
    torch.manual_seed(0)
    model = DSGNet(len(data.vocab), data.vocab.allowed, Config(), mean, std)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    n_params = sum(p.numel() for p in model.parameters())
    items_of = lambda s: [data[i] for i in batch_indices(len(data), B, s, seed=0)]  # noqa: E731
    for s in range(args.steps + 1):  # read every batch once, so no timing includes the disk
        items_of(s)
    parts = sum(len(it.centers) for s in range(args.steps + 1) for it in items_of(s)) / (args.steps + 1) / B

    def batched(cycle):
        def step(s):
            items = items_of(s)
            noise = torch.randn(len(items), 2, model.config.latent)
            pair = collate(pair_items(items), 16, seed=s, features=False) if cycle else None
            out = model(collate(items, 16, seed=s), pair, noise=noise)
            opt.zero_grad()
            out["loss"].backward()
            opt.step()
        return step

    def per_shape(s):
        items = items_of(s)
        out = reference.shape_losses(model, items, vertex_masks=[it.centers[:, 0] * 0 > 1 for it in items])
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    print(f"{len(data)} training shapes, {parts:.1f} parts per shape, batch {B}, {n_params / 1e6:.1f}M parameters, "
          f"{torch.get_num_threads()} threads")  # fmt: skip
    # each row adds one change to the one before; the third is how `dsgnet train` runs by default
    low = resolve_precision("auto", "cpu") == "bfloat16"
    settings = ["glibc default", "retained", "compiled sparse", "bfloat16" if low else "no bfloat16"]
    rows = {}
    for k, name in enumerate(settings):
        if name == "retained":
            memory.retain_freed_memory()  # cannot be undone: the glibc rows come first
        model.set_low_precision(k == 3 and low)
        with csr.scipy_only() if k < 2 else contextlib.nullcontext():
            for cycle in (False, True):
                model.config.cycle = cycle
                rows[name, cycle] = time_steps(batched(cycle), args.steps)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
        print(f"peak memory (process RSS) after the rows '{name}': {peak:.2f} GB")
    flops = {}
    for cycle in (False, True):
        model.config.cycle = cycle
        with FlopCounterMode(display=False) as counter:
            batched(cycle)(1)
        flops[cycle] = counter.get_total_flops() / 1e9
    gemm = gemm_rate(int(parts * B), model.part_decoder.flat)
    # the reference path gets no vertex loss here (an empty mask) and no cycle: a lower bound on its cost
    model.config.cycle = False
    t_ref = time_steps(per_shape, args.reference_steps)[0]
    t_plain_novertex = time_steps(lambda s: _novertex_step(model, opt, items_of(s)), args.steps)[0]
    header = f"{'path':<34}{'setting':>16}{'s/step':>8}{'shapes/s':>10}{'faults/step':>13}{'kernel s':>10}"
    print(header + f"{'GFLOP/s':>9}")
    for cycle in (True, False):
        for name in settings:
            t, faults, kernel = rows[name, cycle]
            path = "batched, cycle on (the default)" if cycle else "batched, no cycle"
            print(f"{path:<34}{name:>16}{t:>8.2f}{B / t:>10.1f}{faults:>13.0f}{kernel:>10.2f}{flops[cycle] / t:>9.1f}")
    for cycle in (True, False):
        t = [rows[name, cycle][0] for name in settings]
        print(f"cycle {'on ' if cycle else 'off'}: retained vs glibc default {t[0] / t[1]:.2f}x faster, compiled "
              f"sparse products vs scipy's {t[1] / t[2]:.2f}x (numba: {csr.compiled()}), {settings[3]} vs float32 "
              f"{t[2] / t[3]:.2f}x; all {t[0] / t[3]:.2f}x; "
              f"{flops[cycle]:.1f} GFLOP a step (matrix products, forward and backward)")  # fmt: skip
    floors = [f"{flops[c] / gemm:.2f} s ({B * gemm / flops[c]:.1f} shapes/s) with the cycle {'on' if c else 'off'}"
              for c in (True, False)]  # fmt: skip
    print(f"matrix-product rate of the network's largest layer ({model.part_decoder.flat}, {int(parts * B)} rows, "
          f"forward and both backward products): {gemm:.1f} GFLOP/s; at that rate a step would take "
          + ", ".join(floors))  # fmt: skip
    if low:
        rate = gemm_rate(int(parts * B), model.part_decoder.flat, dtype=torch.bfloat16)
        print(f"the same three products in bfloat16: {rate:.1f} GFLOP/s")
    t = t_plain_novertex
    print(f"{'batched, no cycle, no vertex loss':<34}{settings[-1]:>16}{t:>8.2f}{B / t:>10.1f}")
    print(f"{'per shape (reference), no cycle':<34}{settings[-1]:>16}{t_ref:>8.2f}{B / t_ref:>10.1f}")
    print(f"batched vs per shape, both without cycle and vertex loss: {t_ref / t_plain_novertex:.1f}x faster")
    figures = [figure("batched step, no cycle, no vertex loss", B / t_plain_novertex, "shapes/s", baseline=B / t_ref,
                      baseline_name="per shape (reference)", better="higher")]  # fmt: skip
    for cycle in (True, False):
        t = [rows[name, cycle][0] for name in settings]
        which = f"batched step, cycle {'on' if cycle else 'off'}"
        figures.append(figure(f"{which}, {settings[2]} (the default)", B / t[2], "shapes/s", baseline=B / t[0],
                              baseline_name=settings[0], better="higher"))  # fmt: skip
        if low:
            figures.append(figure(f"{which}, bfloat16", B / t[3], "shapes/s", baseline=B / t[2],
                                  baseline_name="float32", better="higher"))  # fmt: skip
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2
    figures.append(figure("peak memory (process RSS)", peak, "GB"))
    path = write_result("training", figures, args.results, enabled=not args.no_results, gpu=False,
                        description=description_of(__doc__))  # fmt: skip
    if path:
        print(f"results: {path}")


def gemm_rate(rows, layer, repeats=5, dtype=torch.float32):
    """GFLOP/s of ``layer``'s three products (forward, input and weight gradients) on ``rows`` rows."""
    x = torch.randn(rows, layer.in_features, dtype=dtype)
    w = layer.weight.detach().to(dtype)
    y = x @ w.t()
    products = (lambda: x @ w.t(), lambda: y @ w, lambda: y.t() @ x)
    for p in products:
        p()
    t = time.perf_counter()
    for _ in range(repeats):
        for p in products:
            p()
    return 3 * 2 * rows * layer.in_features * layer.out_features * repeats / (time.perf_counter() - t) / 1e9


def _novertex_step(model, opt, items):
    out = model(collate(items, 0), noise=torch.randn(len(items), 2, model.config.latent))
    opt.zero_grad()
    out["loss"].backward()
    opt.step()


if __name__ == "__main__":
    main()
